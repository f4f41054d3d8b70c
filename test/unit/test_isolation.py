"""Fault isolation (str_fault_monitor.core.isolation): the pure isolator on synthetic
residuals; and the mode bank it isolates with (the bank file, the train --mode hook).
Over bags: test_offline_isolation.py; through the CLIs: test_cli_isolate.py."""

import json
import subprocess

import numpy as np
import pytest
from conftest import BAGS, executable
from offline_data import train_tie_bank
from str_dl_estimator import modes
from str_fault_monitor.core import isolation as I

NAMES = ("healthy", "a", "b")
DELTA = {"a": np.array([4.0, 0.0, 0.0]), "b": np.array([0.0, 4.0, 0.0]),
         "a__big": np.array([8.0, 0.0, 0.0])}   # noise sd 1


def _series(truth, names=NAMES, detect=240, K=300, seed=0, scale=1.0):
    """One-step errors: a small per-phase offset + noise; after `detect` the data move by
    scale x DELTA[truth] and the arm is on the fault's trajectory: the truth's modes in
    their domain (level 1), every other mode out of it (0.2, healthy too).  Mode m
    predicts DELTA[m]."""
    rng = np.random.default_rng(seed)
    offset = rng.normal(0, 0.3, (120, 3))
    R = np.empty((K, len(names), 3))
    D = np.empty((K, len(names)))
    for k in range(K):
        x = offset[k % 120] + rng.normal(0, 1 / np.sqrt(2), 3)
        on = k > detect and truth in DELTA
        if on:
            x = x + scale * DELTA[truth]
        for j, m in enumerate(names):
            R[k, j] = x - DELTA.get(m, 0.0)
            mine = I.mode_kind(m) == I.mode_kind(truth) if on else m == "healthy"
            D[k, j] = 1.0 if mine else 0.2
    return R, D


def _run(truth, names=NAMES, detect=240, K=300, seed=0, scale=1.0, with_domain=True, **kw):
    R, D = _series(truth, names, detect, K, seed, scale)
    iso = I.Isolator(names, np.zeros(3), np.eye(3), **kw)
    return [s for s in I.isolate_series(iso, np.arange(K), R, detect,
                                        D if with_domain else None) if s is not None]


@pytest.mark.parametrize("truth", ["a", "b"])
@pytest.mark.parametrize("with_domain", [True, False])
def test_isolator_names_the_mode_that_explains_the_deviation(truth, with_domain):
    s = _run(truth, with_domain=with_domain)
    final = next(x for x in s if x.final)
    assert final.decision == truth and final.mode == truth and final.lasting
    assert final.confidence > 0.95
    assert final.decided_step <= 240 + 16


def test_fault_outside_the_bank_is_unknown_not_a_wrong_name():
    s = _run("b", names=("healthy", "a"))
    final = next(x for x in s if x.final)
    assert final.decision == I.UNKNOWN


def test_alarm_without_lasting_change_is_healthy():
    final = next(x for x in _run("none") if x.final)
    assert final.decision == "healthy" and not final.lasting


def test_lasting_change_is_never_healthy():
    """The healthy mode fits the moved data best (the only fault mode fits worse) and the
    arm stays in the healthy domain, but the change lasts: unknown, not healthy."""
    R, D = _series("b", names=("healthy", "a"))
    D[:] = [1.0, 0.2]
    final = I.isolate_series(I.Isolator(("healthy", "a"), np.zeros(3), np.eye(3)),
                             np.arange(300), R, 240, D)[-1]
    assert final.final and final.lasting and final.decision == I.UNKNOWN


def test_a_mode_out_of_its_domain_is_not_decided():
    """The data fit mode a, but the states are outside a's domain: not 'a'."""
    R, D = _series("a")
    D[241:, 1] = 0.0
    final = I.isolate_series(I.Isolator(NAMES, np.zeros(3), np.eye(3)), np.arange(300),
                             R, 240, D)[-1]
    assert final.decision == I.UNKNOWN


def test_two_modes_of_one_kind_decide_the_kind():
    """Data at twice the learned magnitude: the mode a__big fits, the decision is kind a
    (a and a__big do not compete against each other)."""
    names = ("healthy", "a", "a__big", "b")
    final = next(x for x in _run("a", names=names, scale=2.0) if x.final)
    assert (final.decision, final.mode) == ("a", "a__big")
    assert I.mode_kind("weight__light") == "weight" and I.mode_kind("band") == "band"


def test_decision_is_kept_once_final():
    s = _run("a")
    k = next(i for i, x in enumerate(s) if x.final)
    assert {x.decision for x in s[k:]} == {"a"}
    assert {x.decided_step for x in s[k:]} == {s[k].decided_step}


def test_plain_bank_takes_the_smallest_residual():
    pb = I.PlainBank(("h", "f"))
    pb.detect(0)
    assert pb.update(1, [[1, 1, 1], [0.1, 0, 0]]) == "f"


def test_chi2_bound_close_to_the_exact_quantile():
    # chi2(48) upper 0.999 quantile = 84.037 (tables); chi2(9): 27.877
    assert I.chi2_mean_bound(48, 1e-3) * 48 == pytest.approx(84.037, rel=0.01)
    assert I.chi2_mean_bound(9, 1e-3) * 9 == pytest.approx(27.877, rel=0.01)


@pytest.mark.parametrize("kw, msg", [({"margin": 0}, "margin"),
                                     ({"domain_share": 1.5}, "domain_share"),
                                     ({"residual_scale": 0}, "residual_scale"),
                                     ({"domain_penalty": -1}, "domain_penalty"),
                                     ({"healthy_index": 7}, "healthy_index")])
def test_isolator_rejects_bad_parameters(kw, msg):
    with pytest.raises(ValueError, match=msg):
        I.Isolator(NAMES, np.zeros(3), np.eye(3), **kw)


# --------------------------------------------------------------------------- mode bank
@pytest.fixture(scope="module")
def bank(tmp_path_factory, model):
    weights, _ = model
    d = tmp_path_factory.mktemp("bank")
    train_tie_bank(d, weights)
    return d, weights


def test_train_mode_writes_a_bank_on_the_healthy_lattice(bank):
    d, weights = bank
    modes.add_mode(d / "bank.json", "healthy", weights)
    b = modes.load_bank(d / "bank.json")
    assert b.names == ("healthy", "tie")
    assert b.weights[1].lattice.same_as(b.weights[0].lattice)
    assert b.weights[1].provenance.n_samples == 360     # steps 360..719 only


def test_bank_loader_names_the_problem(bank, tmp_path):
    d, _ = bank
    data = json.loads((d / "bank.json").read_text())
    bad = tmp_path / "bank.json"
    data["modes"][0]["sha256"] = "0" * 64
    for m in data["modes"]:
        m["weights"] = str(d / m["weights"])
    bad.write_text(json.dumps(data))
    with pytest.raises(modes.ModeBankError, match="SHA-256 differs"):
        modes.load_bank(bad)
    data["modes"][0].pop("sha256")
    data["modes"][1]["name"] = data["modes"][0]["name"]
    bad.write_text(json.dumps(data))
    with pytest.raises(modes.ModeBankError, match="appears twice"):
        modes.load_bank(bad)
    bad.write_text('{"format": "other"}')
    with pytest.raises(modes.ModeBankError, match="format"):
        modes.load_bank(bad)
    with pytest.raises(modes.ModeBankError, match="reserved"):
        modes.check_name("unknown")


def test_train_mode_without_onset_is_one_line_error(model, tmp_path):
    weights, _ = model
    p = subprocess.run([str(executable("str_dl_estimator", "train")),
                        str(BAGS / "healthy_val_01"), "--mode", "band", "--lattice-from",
                        str(weights), "-o", str(tmp_path / "x.npz")],
                       capture_output=True, text=True)
    assert p.returncode == 2
    assert p.stderr.strip().count("\n") == 0 and "--from-step" in p.stderr


@pytest.mark.parametrize("lag", [0, 1, 7, 15, 16, 25, 99])
def test_late_detection_event_gives_the_offline_result(lag):
    """Live, str/fault arrives after `lag` more samples: same decision at the same step."""
    K, d = 400, 250
    R, D = _series("a", detect=d - 3, K=K, seed=3)
    off = I.isolate_series(I.Isolator(NAMES, np.zeros(3), np.eye(3)), range(K), R, d, D)
    iso = I.Isolator(NAMES, np.zeros(3), np.eye(3))
    live = []
    for k in range(K):
        live.append(iso.update(k, R[k], D[k]))
        if k == d + lag:
            iso.detect(d)
            live[-1] = iso.state()
    a, b = off[-1], live[-1]
    first = next(x for x in off if x is not None and x.final)
    assert a.decision == "a"
    # final: nothing changes after it, however late the event came (lag > final_samples)
    np.testing.assert_array_equal(first.scores, a.scores)
    assert (a.decision, a.decided_step, a.samples) == (b.decision, b.decided_step, b.samples)
    np.testing.assert_allclose(a.scores, b.scores, rtol=0, atol=1e-9)



# ------------------------------------------------------- the named mode explains the data
def _own_residuals(names):
    """Each mode's training residual model as the bank stores it: noise sd ~1 per axis."""
    M = len(names)
    return {"residual_mean": np.zeros((M, 3)), "residual_whitening": np.tile(np.eye(3), (M, 1, 1))}


@pytest.mark.parametrize("scale, expected", [(1.0, "a"), (4.0, I.UNKNOWN)])
def test_the_named_mode_must_explain_the_data(scale, expected):
    """Mode a leads every other kind and is in its domain in both runs; at 4 x its learned
    deviation it still misses every sample by ~12 noise units, beyond its own training
    residual model: unknown (without that model it would be named)."""
    final = next(x for x in _run("a", scale=scale, **_own_residuals(NAMES)) if x.final)
    assert final.decision == expected and final.lasting
    assert next(x for x in _run("a", scale=scale) if x.final).decision == "a"


def test_consistency_parameters_are_checked():
    for kw in ({"consistency_alpha": 0.0}, {"consistency_share": 1.5},
               {"consistency_scale": -1.0}, {"consistency_window": -1},
               {"residual_mean": np.zeros((3, 3))}):
        with pytest.raises(ValueError, match="consistency_|go together"):
            I.Isolator(NAMES, np.zeros(3), np.eye(3), **kw)
    assert I.chi2_3_quantile(0.05) == pytest.approx(7.8147, abs=1e-3)
    assert I.chi2_3_quantile(1e-3) == pytest.approx(16.266, abs=1e-3)


def test_a_repeated_detection_step_after_a_restart_is_not_a_second_detection():
    """Steps 0..299, then a restart at 200..299 (the detection step 250 comes again): the
    live isolator got str/fault once, so the run after the restart has no detection; the
    offline series gives the same states."""
    R, D = _series("a", detect=250, K=300, seed=4)
    steps = list(range(300)) + list(range(200, 300))
    R2, D2 = np.concatenate([R, R[200:]]), np.concatenate([D, D[200:]])
    off = I.isolate_series(I.Isolator(NAMES, np.zeros(3), np.eye(3)), steps, R2, 250, D2)
    iso = I.Isolator(NAMES, np.zeros(3), np.eye(3))
    live, told = [], False
    for k, st in enumerate(steps):
        if st == 250 and not told:
            iso.detect(st)
            told = True
        live.append(iso.update(st, R2[k], D2[k]))
    assert off[299].decision == "a"
    assert all(s is None for s in off[300:]) and all(s is None for s in live[300:])
    assert [s is None for s in off] == [s is None for s in live]


def test_train_mode_stores_its_residual_statistics(bank, tmp_path):
    """train --mode --bank stores the mode's training residual model; the loader checks it
    and the isolator's consumers refuse a fault mode without one, in one line."""
    d, weights = bank
    data = json.loads((d / "bank.json").read_text())
    res = next(m for m in data["modes"] if m["name"] == "tie")["residual"]
    assert res["samples"] >= 300 and np.all(np.isfinite(res["mean"]))
    assert np.all(np.linalg.eigvalsh(np.array(res["cov"])) > 0)
    b = modes.load_bank(d / "bank.json")
    mean, white = b.residual_model(["tie"])
    j = b.index("tie")
    cov = np.array(res["cov"])
    np.testing.assert_allclose(white[j] @ cov @ white[j].T, np.eye(3), atol=1e-9)
    bad = tmp_path / "bank.json"
    for m in data["modes"]:
        m["weights"] = str(d / m["weights"])
    t = next(m for m in data["modes"] if m["name"] == "tie")
    t["residual"] = {"mean": [0, 0, 0], "cov": [[1, 0, 0], [0, -1, 0], [0, 0, 1]],
                     "samples": 100}
    bad.write_text(json.dumps(data))
    with pytest.raises(modes.ModeBankError, match="mode 'tie': field 'residual': 'cov' is "
                                                  "not symmetric positive definite"):
        modes.load_bank(bad)
    t.pop("residual")
    bad.write_text(json.dumps(data))
    with pytest.raises(modes.ModeBankError, match="mode 'tie': no field 'residual'"):
        modes.load_bank(bad).residual_model(["tie"])
