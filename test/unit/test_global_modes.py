"""Global modes (docs/isolation.md): the isolator's second evidence, each mode's global
(ARX, generic features) one-step error -- on synthetic errors the isolator names a kind
only where the DL and the global evidence agree and the named mode's global model explains
the data; the bank's ``global`` entries written by ``train --model arx --arx-features
generic --mode NAME --bank`` and checked by the loader; ``global_evidence`` over a run with
a gap equals the per-sample face the node runs."""

import json
import subprocess

import numpy as np
import pytest
from conftest import BAGS, executable
from offline_data import train_tie_bank
from str_dl_estimator import arx, modes
from str_driver import bagio
from str_fault_monitor.core import isolation as I
from str_fault_monitor.offline.isolation import global_evidence

from test_isolation import NAMES, _series

GDELTA = {"a": np.array([3.0, 0.0, 0.0]), "b": np.array([0.0, 3.0, 0.0])}   # noise sd 1
# the rule before magnitudes, the offset rival and the global path (core.isolation Eq. 4,
# 5): the tests of the DL-led rule's parts run with it, on constant deviations (which a
# constant offset explains as well as any mode: the new rule leaves those unknown)
PREVIOUS = dict(global_magnitude_max=0.0, global_kind_ratio=0.0, global_offset_ratio=0.0,
                global_path_offset_ratio=0.0, global_unexplained=0.3)


def _global_series(truth, detect=240, K=300, seed=1, scale=1.0):
    """Global one-step errors: noise of sd 1 for the mode that predicts the data; after
    `detect` the data move by scale x GDELTA[truth] (mode m predicts GDELTA[m])."""
    rng = np.random.default_rng(seed)
    G = np.empty((K, len(NAMES), 3))
    for k in range(K):
        x = rng.normal(0, 1, 3) + (scale * GDELTA[truth] if k > detect and truth in GDELTA
                                   else 0.0)
        for j, m in enumerate(NAMES):
            G[k, j] = x - GDELTA.get(m, 0.0)
    return G


def _run(dl_truth, global_truth, detect=240, K=300, gscale=1.0, **kw):
    R, D = _series(dl_truth, NAMES, detect, K)
    G = _global_series(global_truth, detect, K, scale=gscale)
    M = len(NAMES)
    iso = I.Isolator(NAMES, np.zeros(3), np.eye(3), global_mean=np.zeros((M, 3)),
                     global_whitening=np.tile(np.eye(3), (M, 1, 1)),
                     global_logdet=np.zeros(M), **{**PREVIOUS, **kw})
    return [s for s in I.isolate_series(iso, np.arange(K), R, detect, D, G) if s is not None]


@pytest.mark.parametrize("truth", ["a", "b"])
def test_agreeing_evidence_names_the_kind(truth):
    states = _run(truth, truth)
    assert states[-1].decision == truth and states[-1].final


def test_disagreeing_evidence_is_unknown_not_a_name():
    assert _run("a", "b")[-1].decision == I.UNKNOWN


def test_a_global_model_that_does_not_explain_the_data_is_unknown():
    # the global data move 4 x as far as mode a predicts: a leads every other mode but
    # leaves (9/12)² = 56 % of the healthy global model's error energy unexplained (the
    # previous rule's test allows 30 %), and misses each sample by more than its own residual
    # model allows (the chi2 window test, global_unexplained 0)
    assert _run("a", "a", gscale=4.0)[-1].decision == I.UNKNOWN
    assert _run("a", "a", gscale=4.0, global_unexplained=0.6)[-1].decision == "a"
    assert _run("a", "a", gscale=4.0, global_unexplained=0.0)[-1].decision == I.UNKNOWN
    assert _run("a", "a", gscale=4.0, global_unexplained=0.0,
                global_scale=20.0)[-1].decision == "a"
    # moving 1.5 x as far: a leaves (1.5/4.5)² = 11 %, named by default
    assert _run("a", "a", gscale=1.5)[-1].decision == "a"


def test_the_lead_weighs_the_global_evidence_by_global_weight():
    # the DL lead of a over b at the final sample, without the global evidence
    base = _run("a", "a", global_weight=0.0, global_dl_margin=1e-3)[-1]
    dl_lead = base.scores[NAMES.index("b")] - base.scores[NAMES.index("a")]
    assert base.decision == "a" and dl_lead > 0
    # a margin above the DL lead alone: unknown without the global evidence, named with it
    # (the global evidence leads with a by hundreds; 0.05 of it is more than the gap)
    tight = dict(global_dl_margin=dl_lead + 1.0)
    assert _run("a", "a", global_weight=0.0, **tight)[-1].decision == I.UNKNOWN
    assert _run("a", "a", global_weight=0.05, **tight)[-1].decision == "a"
    M = len(NAMES)
    kw = dict(global_mean=np.zeros((M, 3)), global_whitening=np.tile(np.eye(3), (M, 1, 1)),
              global_logdet=np.zeros(M))
    for name in ("global_weight", "global_unexplained"):
        for bad in (-0.1, float("nan"), float("inf")):
            with pytest.raises(ValueError, match=name):
                I.Isolator(NAMES, np.zeros(3), np.eye(3), **{name: bad}, **kw)


def test_the_kind_is_tested_with_its_best_fitting_global_model():
    # two modes of kind a (magnitudes): the DL evidence leads with a, the data move 5 x as
    # far as mode a's global model predicts, as far as a__big's: a__big's global model is
    # the one tested, so the kind is named (with a alone it would be unknown)
    names, K, detect = ("healthy", "a", "a__big", "b"), 300, 240
    pred = {"a": np.array([3.0, 0.0, 0.0]), "a__big": np.array([15.0, 0.0, 0.0]),
            "b": np.array([0.0, 3.0, 0.0])}
    R, D = _series("a", names, detect, K)
    rng = np.random.default_rng(2)
    G = np.empty((K, len(names), 3))
    for k in range(K):
        x = rng.normal(0, 1, 3) + (pred["a__big"] if k > detect else 0.0)
        for j, m in enumerate(names):
            G[k, j] = x - pred.get(m, 0.0)
    M = len(names)

    def final(cols):
        iso = I.Isolator(tuple(names[j] for j in cols), np.zeros(3), np.eye(3),
                         global_mean=np.zeros((len(cols), 3)),
                         global_whitening=np.tile(np.eye(3), (len(cols), 1, 1)),
                         global_logdet=np.zeros(len(cols)), **PREVIOUS)
        return [s for s in I.isolate_series(iso, np.arange(K), R[:, cols], detect,
                                             D[:, cols], G[:, cols]) if s is not None][-1]

    assert final(list(range(M))).decision == "a"
    assert final([0, 1, 3]).decision == I.UNKNOWN


def test_alarm_without_change_is_healthy_with_global_models():
    assert _run("healthy", "healthy")[-1].decision == "healthy"


def test_global_models_need_their_errors_and_sane_parameters():
    M = len(NAMES)
    kw = dict(global_mean=np.zeros((M, 3)), global_whitening=np.tile(np.eye(3), (M, 1, 1)),
              global_logdet=np.zeros(M))
    iso = I.Isolator(NAMES, np.zeros(3), np.eye(3), **kw)
    with pytest.raises(ValueError, match="update needs g"):
        iso.update(0, np.zeros((M, 3)))
    with pytest.raises(ValueError, match="go together"):
        I.Isolator(NAMES, np.zeros(3), np.eye(3), global_mean=np.zeros((M, 3)))
    with pytest.raises(ValueError, match="global_margin"):
        I.Isolator(NAMES, np.zeros(3), np.eye(3), global_margin=0.0, **kw)


def _train(*args):
    return subprocess.run([str(executable("str_dl_estimator", "train")), *map(str, args)],
                          capture_output=True, text=True)


def test_train_adds_global_models_to_the_bank_and_the_loader_checks_them(model, tmp_path):
    weights, _ = model
    train_tie_bank(tmp_path, weights)
    bank = tmp_path / "bank.json"
    modes.add_mode(bank, "healthy", weights)
    p = _train(BAGS / "tie_trial1", "--model", "arx", "--mode", "tie", "--bank", bank,
               "-o", tmp_path / "g.npz")
    assert p.returncode == 2 and "--arx-features generic" in p.stderr.strip().splitlines()[-1]
    p = _train(BAGS / "tie_trial1", "--model", "arx", "--arx-features", "generic", "--mode",
               "tie", "--bank", bank, "-o", tmp_path / "tie_global.npz")
    assert p.returncode == 0, p.stderr
    b = modes.load_bank(bank)
    g = b.globals[b.index("tie")]
    assert g[0].features == "generic" and g[0].provenance.n_samples == 360   # post-onset
    with pytest.raises(modes.ModeBankError, match="mode 'healthy': no field 'global'"):
        b.global_models()
    p = _train(BAGS / "healthy_train", "--model", "arx", "--arx-features", "generic",
               "--mode", "healthy", "--from-step", "0", "--bank", bank, "-o",
               tmp_path / "healthy_global.npz")
    assert p.returncode == 0, p.stderr
    models, mean, white, logdet = modes.load_bank(bank).global_models()
    assert len(models) == 2 and white.shape == (2, 3, 3) and np.all(np.isfinite(logdet))
    res = json.loads(bank.read_text())["modes"][1]["global"]["residual"]
    np.testing.assert_allclose(white[1] @ np.array(res["cov"]) @ white[1].T, np.eye(3),
                               atol=1e-9)
    # a changed global model file, a global model of the wrong features: one line each
    data = json.loads(bank.read_text())
    for m in data["modes"]:
        m["weights"] = str(tmp_path / m["weights"])
        m["global"]["model"] = str(tmp_path / m["global"]["model"])
    bad = tmp_path / "bad" / "bank.json"
    bad.parent.mkdir()
    data["modes"][1]["global"]["sha256"] = "0" * 64
    bad.write_text(json.dumps(data))
    with pytest.raises(modes.ModeBankError, match="mode 'tie': field 'global': .* changed"):
        modes.load_bank(bad)
    plain = tmp_path / "plain.npz"
    arx.save_arx(plain, arx.fit_arx([bagio.read_states(BAGS / "tie_trial1").X], 0.12))
    data["modes"][1]["global"].update(model=str(plain), sha256=None)
    data["modes"][1]["global"].pop("sha256")
    bad.write_text(json.dumps(data))
    with pytest.raises(modes.ModeBankError, match="features 'delays'"):
        modes.load_bank(bad)
    with pytest.raises(modes.ModeBankError, match="no mode 'band'"):
        modes.add_global(bank, "band", tmp_path / "tie_global.npz", res)


def test_global_evidence_over_a_gap_equals_the_per_sample_face():
    s = bagio.read_states(BAGS / "tie_trial1")
    X = s.X[300:420]
    steps = np.concatenate([np.arange(300, 360), np.arange(370, 430)])   # a gap
    m = arx.fit_arx([s.X[360:]], 0.12, delays=3, ridge=1e-6, features="generic")
    G = global_evidence(X, steps, [m, m])
    est = arx.ARXEstimator(m)
    for k in range(len(X)):
        if k == 60:
            est.reset()                            # the node resets at the gap
        o = est.update(X[k])
        want = o.one_step_error[2:5] if o.one_step_valid else np.full(3, np.nan)
        np.testing.assert_allclose(G[k, 0], want, rtol=1e-10, atol=1e-15)
        np.testing.assert_array_equal(G[k, 0], G[k, 1])
    assert np.isnan(G[0]).all() and np.isnan(G[60]).all() and np.isfinite(G[61]).all()


def test_committed_trials_with_global_modes_loo_and_each_kind_left_out(model):
    """The committed protocol with global modes (``bench/isolate_grid.committed_cases``):
    each trial isolated with its kind's DL and global mode learned from the OTHER two trials
    (the global one plus the bench's 3 extra simulated trials per fault), then with its kind
    left out of the bank; decided by the product's offline path."""
    import sys
    from conftest import ROOT
    from str_dl_estimator.weights import load_weights
    from str_fault_monitor.core.isolation import healthy_whitening
    from str_fault_monitor.core.thresholds import load_thresholds
    from str_fault_monitor.offline import isolation as OI
    sys.path.insert(0, str(ROOT / "bench"))
    import isolate_grid

    weights, thresholds = model
    hw, th = load_weights(weights), load_thresholds(thresholds)
    mean, A = healthy_whitening(th)
    in_bank, left_out = {}, {}
    for c in isolate_grid.committed_cases(weights, thresholds):
        d = OI.isolate_run(c["names"], c["R"], c["steps"], c["det"], mean, A, hw.ts, None,
                           c["D"], c["G"], **c["kw"])["decision"]
        (in_bank if c["tag"] == "in" else left_out)[c["bag"]] = d
    assert len(in_bank) == len(left_out) == 12
    assert all(d == n.split("_")[0] for n, d in in_bank.items()), in_bank      # 12/12
    assert set(left_out.values()) == {"unknown"}, left_out                      # 12/12


def test_with_global_models_the_dl_lead_is_global_dl_margin_and_the_window_global_window():
    # the DL margin of the DL-only isolator does not apply with global models, its own does
    assert _run("a", "a", margin=1e6)[-1].decision == "a"
    assert _run("a", "a", global_dl_margin=1e6)[-1].decision == I.UNKNOWN
    # the chi2 window test (global_unexplained 0): the first 10 samples after the
    # detection off every global model alike (the leads stay): over all samples (window 0)
    # the named mode never explains 70 % within 30 samples; over the last 5 it does once
    # the transient is past
    R, D = _series("a", NAMES, 240, 300)
    G = _global_series("a", 240, 300)
    G[241:251, :, 2] += 20.0
    M = len(NAMES)
    got = {}
    for window in (0, 5):
        iso = I.Isolator(NAMES, np.zeros(3), np.eye(3), global_mean=np.zeros((M, 3)),
                         global_whitening=np.tile(np.eye(3), (M, 1, 1)),
                         global_logdet=np.zeros(M), global_window=window, final_samples=30,
                         **{**PREVIOUS, "global_unexplained": 0.0})
        got[window] = [s for s in I.isolate_series(iso, np.arange(300), R, 240, D, G)
                       if s is not None][-1]
    assert got[0].decision == I.UNKNOWN
    assert got[5].decision == "a" and got[5].decided_step > 250
    M = len(NAMES)
    kw = dict(global_mean=np.zeros((M, 3)), global_whitening=np.tile(np.eye(3), (M, 1, 1)),
              global_logdet=np.zeros(M))
    with pytest.raises(ValueError, match="global_window"):
        I.Isolator(NAMES, np.zeros(3), np.eye(3), global_window=-1, **kw)
    with pytest.raises(ValueError, match="global_dl_margin"):
        I.Isolator(NAMES, np.zeros(3), np.eye(3), global_dl_margin=0.0, **kw)


def test_conditions_are_the_tests_the_decision_needs():
    """conditions() names every test of a fault decision; the decision is taken at the
    first sample (from min_samples on) where all of them hold, for the DL's best mode."""
    R, D = _series("a", NAMES, 240, 300)
    G = _global_series("a", 240, 300)
    M = len(NAMES)
    iso = I.Isolator(NAMES, np.zeros(3), np.eye(3), global_mean=np.zeros((M, 3)),
                     global_whitening=np.tile(np.eye(3), (M, 1, 1)),
                     global_logdet=np.zeros(M), **PREVIOUS)
    assert iso.conditions() == (-1, {})
    first = None
    for k in range(300):
        if k == 240:
            iso.detect(k)
        s = iso.update(k, R[k], D[k], G[k])
        if s is None or s.final or s.samples == 0:
            continue
        b, tests = iso.conditions()
        assert set(tests) == {"margin", "below_healthy", "global_lead", "global_healthy_lead",
                              "global_explains", "global_lasting"}
        if first is None and s.samples >= iso.min_samples and all(tests.values()):
            first = (s.samples, NAMES[b])
        if s.decision and s.decided_step == k:
            assert first == (s.samples, "a")
    assert first is not None


# ---------------------------------------------------- magnitudes, offset rival, global path
SDELTA = {"a": np.array([10.0, 0.0, 0.0]), "b": np.array([0.0, 10.0, 0.0])}   # noise sd 1


def _shaped(dl_truth, global_truth, gscale=1.0, constant=False, detect=240, K=300, seed=3,
            **kw):
    """States of the isolator over a run whose global errors after `detect` move by
    gscale x s[k] SDELTA[global_truth], s[k] = 1 + sin(0.9 k) (a deviation with a shape, as
    a fault's depends on the arm's state; 1 with `constant`); mode m predicts s[k]
    SDELTA[m]; the DL evidence as ``_series(dl_truth)``."""
    R, D = _series(dl_truth, NAMES, detect, K)
    rng = np.random.default_rng(seed)
    G = np.empty((K, len(NAMES), 3))
    for k in range(K):
        sk = 1.0 if constant else 1.0 + np.sin(0.9 * k)
        x = rng.normal(0, 1, 3) + (gscale * sk * SDELTA[global_truth]
                                   if k > detect and global_truth in SDELTA else 0.0)
        for j, m in enumerate(NAMES):
            G[k, j] = x - sk * SDELTA.get(m, 0.0)
    M = len(NAMES)
    iso = I.Isolator(NAMES, np.zeros(3), np.eye(3), global_mean=np.zeros((M, 3)),
                     global_whitening=np.tile(np.eye(3), (M, 1, 1)),
                     global_logdet=np.zeros(M), **kw)
    return iso, [s for s in I.isolate_series(iso, np.arange(K), R, detect, D, G)
                 if s is not None]


@pytest.mark.parametrize("gscale", [0.3, 3.0])
def test_a_mode_explains_its_fault_at_another_magnitude(gscale):
    # the data move 0.3 x or 3 x as far as mode a predicts (with the shape a predicts):
    # at its trained magnitude a leaves (0.7/0.3)² or (2/3)² of the deviation, unknown
    # before; fitted (θ = 0.3, 3) it leaves the noise, named
    iso, states = _shaped("a", "a", gscale)
    assert states[-1].decision == "a"
    rho, theta = iso.unexplained()
    assert rho[NAMES.index("a")] < 0.3 and theta[NAMES.index("a")] == pytest.approx(gscale,
                                                                                   rel=0.1)
    assert _shaped("a", "a", gscale, **PREVIOUS)[1][-1].decision == I.UNKNOWN
    # the magnitude is bounded: 3 x fits with θ_max 3, not with θ_max 1.5
    if gscale > 1:
        assert _shaped("a", "a", gscale, global_magnitude_max=1.0)[1][-1].decision == \
            I.UNKNOWN


def test_a_constant_offset_is_not_named_a_fault():
    # a mode predicting a constant deviation explains no more than a constant offset of
    # the healthy model's error does (ρ_b ≈ ρ_0): unknown, named without the offset tests
    assert _shaped("a", "a", constant=True)[1][-1].decision == I.UNKNOWN
    off = dict(global_offset_ratio=0.0, global_path_offset_ratio=0.0)
    assert _shaped("a", "a", constant=True, **off)[1][-1].decision == "a"


def test_the_global_path_names_what_the_dl_evidence_does_not_see():
    # the DL evidence sees no fault (every DL mode alike), the global models see b: named
    # on the global path, from global_path_min_samples on; without the path unknown
    iso, states = _shaped("healthy", "b", global_path_min_samples=5)
    s = states[-1]
    assert s.decision == "b" and s.final
    assert s.decided_step - s.detection_step >= 5
    b, tests = iso.conditions()
    assert NAMES[b] == "b" and set(tests) == {"global_path_samples", "global_explains",
                                             "global_lasting", "kind_ratio", "offset"}
    assert _shaped("healthy", "b", global_path_offset_ratio=0.0)[1][-1].decision == \
        I.UNKNOWN
    # nothing lasting: healthy, with or without the path
    assert _shaped("healthy", "healthy")[1][-1].decision == "healthy"


def test_kind_ratio_refuses_a_mode_no_better_than_another_kind():
    # the data move along a + b: each of a, b at its best magnitude leaves half the
    # deviation (ρ ≈ 0.5 > 0.4 anyway); with global_unexplained 0.6 the lead test decides:
    # a is not 0.7 x better than b, unknown; without kind_ratio a name (the DL evidence
    # leads with a)
    R, D = _series("a", NAMES, 240, 300)
    rng = np.random.default_rng(4)
    G = np.empty((300, len(NAMES), 3))
    for k in range(300):
        sk = 1.0 + np.sin(0.9 * k)
        x = rng.normal(0, 1, 3) + (sk * (SDELTA["a"] + SDELTA["b"]) if k > 240 else 0.0)
        for j, m in enumerate(NAMES):
            G[k, j] = x - sk * SDELTA.get(m, 0.0)
    M = len(NAMES)

    def decide(**kw):
        iso = I.Isolator(NAMES, np.zeros(3), np.eye(3), global_mean=np.zeros((M, 3)),
                         global_whitening=np.tile(np.eye(3), (M, 1, 1)),
                         global_logdet=np.zeros(M), global_unexplained=0.6, **kw)
        return [s for s in I.isolate_series(iso, np.arange(300), R, 240, D, G)
                if s is not None][-1].decision

    assert decide() == I.UNKNOWN
    assert decide(global_kind_ratio=0.0, global_offset_ratio=0.0,
                  global_path_offset_ratio=0.0) == "a"


def test_unexplained_share_is_the_minimum_over_the_magnitude_and_offset_the_mean():
    iso, _ = _shaped("a", "a", 2.0, final_samples=40)
    n = iso._g_n
    assert n == 40
    rho, theta = iso.unexplained()
    # brute force over θ on the same samples (the healthy global model predicts 0, mode m
    # s[k] SDELTA[m]: a = x, a + θ d_m = x - θ s[k] SDELTA[m])
    rng = np.random.default_rng(3)
    A = []
    for k in range(300):
        sk = 1.0 + np.sin(0.9 * k)
        x = rng.normal(0, 1, 3) + (2.0 * sk * SDELTA["a"] if k > 240 else 0.0)
        if 240 < k <= 280:
            A.append((x, [sk * SDELTA.get(m, np.zeros(3)) for m in NAMES]))
    a = np.array([x for x, _ in A])
    for j, m in enumerate(NAMES):
        P = np.array([p[j] for _, p in A])
        grid = np.linspace(0, iso.global_magnitude_max, 3001)
        share = [((a - t * P) ** 2).sum() / (a ** 2).sum() for t in grid]
        assert rho[j] == pytest.approx(min(share), abs=1e-5)
    assert iso.offset_share() == pytest.approx(((a - a.mean(0)) ** 2).sum() / (a ** 2).sum())
    M = len(NAMES)
    kw = dict(global_mean=np.zeros((M, 3)), global_whitening=np.tile(np.eye(3), (M, 1, 1)),
              global_logdet=np.zeros(M))
    for name, bad in (("global_magnitude_max", -1.0), ("global_magnitude_max", float("nan")),
                      ("global_kind_ratio", 1.5), ("global_offset_ratio", -0.1),
                      ("global_path_offset_ratio", float("inf")),
                      ("global_path_min_samples", 0), ("global_path_min_samples", 2.5)):
        with pytest.raises(ValueError, match=name):
            I.Isolator(NAMES, np.zeros(3), np.eye(3), **{name: bad}, **kw)


def test_modes_sharing_a_dl_part_run_one_estimator(model, tmp_path):
    """A KIND__pN mode added with its kind's weights file (a global model of its own, the
    DL part shared) is loaded once and run once; its evidence columns equal its kind's."""
    from str_dl_estimator.estimator import EstimatorBank, distinct_weights
    from str_fault_monitor.offline.isolation import bank_evidence
    weights, _ = model
    train_tie_bank(tmp_path, weights)
    bank = tmp_path / "bank.json"
    modes.add_mode(bank, "healthy", weights)
    modes.add_mode(bank, "tie__p2", tmp_path / "tie.npz")
    b = modes.load_bank(bank)
    t, p2, h = (b.index(n) for n in ("tie", "tie__p2", "healthy"))
    assert b.weights[t] is b.weights[p2] and b.weights[h] is not b.weights[t]
    unique, col = distinct_weights(b.weights)
    assert len(unique) == 2 and col[t] == col[p2] != col[h]
    s = bagio.read_states(BAGS / "tie_trial1")
    X, steps = s.X[300:420], s.step[300:420]
    R, D = bank_evidence(X, steps, b.weights)
    # the same numbers as a bank running every mode's estimator of its own
    est = EstimatorBank(list(b.weights))
    for k in range(len(X)):
        out = est.update(X[k])
        np.testing.assert_array_equal(D[k], est.domain_level())
        if out.one_step_valid:
            np.testing.assert_array_equal(R[k], out.one_step_error[:, I.TIP])
    np.testing.assert_array_equal(R[:, t], R[:, p2])


def test_train_dl_of_adds_a_mode_sharing_a_dl_part(model, tmp_path):
    """``train --model arx --mode tie__p2 --dl-of tie --bank`` adds tie__p2 with tie's
    weights and residual model and its own global model; misuse is one line, exit 2."""
    weights, _ = model
    train_tie_bank(tmp_path, weights)
    bank = tmp_path / "bank.json"
    modes.add_mode(bank, "healthy", weights)
    arx_args = ("--model", "arx", "--arx-features", "generic")
    p = _train(BAGS / "tie_trial2", *arx_args, "--mode", "tie__p2", "--dl-of", "tie",
               "--bank", bank, "-o", tmp_path / "tie_p2_global.npz")
    assert p.returncode == 0, p.stderr
    entries = {m["name"]: m for m in json.loads(bank.read_text())["modes"]}
    assert entries["tie__p2"]["weights"] == entries["tie"]["weights"]
    assert entries["tie__p2"]["residual"] == entries["tie"]["residual"]
    assert "global" in entries["tie__p2"] and "global" not in entries["tie"]
    b = modes.load_bank(bank)
    assert b.weights[b.index("tie__p2")] is b.weights[b.index("tie")]
    for args, msg in (
            (("--mode", "tie__p4", "--dl-of", "band", "--bank", bank, *arx_args),
             "has no mode 'band'"),
            (("--mode", "tie__p4", "--dl-of", "tie", *arx_args), "--dl-of needs --bank"),
            (("--dl-of", "tie", *arx_args), "--dl-of needs --mode"),
            (("--mode", "tie__p4", "--dl-of", "tie", "--bank", bank, "--lattice-from",
              weights), "goes with --model arx"),
            (("--mode", "tie", "--dl-of", "tie", "--bank", bank, *arx_args), "the mode itself")):
        p = _train(BAGS / "tie_trial2", *args, "-o", tmp_path / "x.npz")
        assert p.returncode == 2 and msg in p.stderr.strip().splitlines()[-1], (args, p.stderr)
    assert json.loads(bank.read_text())["modes"] == list(entries.values())   # untouched
