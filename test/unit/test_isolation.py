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
DELTA = {"a": np.array([4.0, 0.0, 0.0]), "b": np.array([0.0, 4.0, 0.0])}   # noise sd 1


def _run(truth, names=NAMES, detect=240, K=300, seed=0, **kw):
    """Healthy one-step errors = a per-phase offset (cancels in the loop reference) +
    noise; after `detect` the data move by DELTA[truth]; mode m predicts DELTA[m]."""
    rng = np.random.default_rng(seed)
    offset = rng.normal(0, 5, (120, 3))
    steps = np.arange(K)
    R = np.empty((K, len(names), 3))
    for k in steps:
        x = offset[k % 120] + rng.normal(0, 1 / np.sqrt(2), 3)
        if k > detect and truth in DELTA:
            x = x + DELTA[truth]
        for j, m in enumerate(names):
            R[k, j] = x - DELTA.get(m, 0.0)
    iso = I.Isolator(names, np.zeros(3), np.eye(3), **kw)
    return [s for s in I.isolate_series(iso, steps, R, detect) if s is not None]


@pytest.mark.parametrize("truth", ["a", "b"])
def test_isolator_names_the_mode_that_explains_the_deviation(truth):
    s = _run(truth)
    final = next(x for x in s if x.final)
    assert final.decision == truth
    assert final.confidence > 0.99
    assert final.decided_step <= 240 + 16


def test_fault_outside_the_bank_is_unknown_not_a_wrong_name():
    s = _run("b", names=("healthy", "a"))
    final = next(x for x in s if x.final)
    assert final.decision == I.UNKNOWN


def test_alarm_without_lasting_change_is_healthy():
    final = next(x for x in _run("none") if x.final)
    assert final.decision == "healthy"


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
                                     ({"explained_fraction": 1.5}, "explained_fraction"),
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


@pytest.mark.parametrize("lag", [0, 1, 7, 25, 99])
def test_late_detection_event_gives_the_offline_result(lag):
    """Live, str/fault arrives after `lag` more samples: same decision at the same step."""
    rng = np.random.default_rng(3)
    offset = rng.normal(0, 5, (120, 3))
    K, d = 400, 250
    R = np.empty((K, 3, 3))
    for k in range(K):
        x = offset[k % 120] + rng.normal(0, 0.7, 3) + (DELTA["a"] if k > d - 3 else 0)
        R[k] = [x, x - DELTA["a"], x - DELTA["b"]]
    off = I.isolate_series(I.Isolator(NAMES, np.zeros(3), np.eye(3)), range(K), R, d)
    iso = I.Isolator(NAMES, np.zeros(3), np.eye(3))
    live = []
    for k in range(K):
        live.append(iso.update(k, R[k]))
        if k == d + lag:
            iso.detect(d)
            live[-1] = iso.state()
    a, b = off[-1], live[-1]
    assert (a.decision, a.decided_step, a.samples) == (b.decision, b.decided_step, b.samples)
    np.testing.assert_allclose(a.scores, b.scores, rtol=0, atol=1e-9)


def test_scale_range_fits_another_magnitude_of_the_learned_fault():
    """Data move by 2.5 x DELTA['a']: the fixed mode explains too little of it in the
    first samples, the scaled one (a in [0.2, 5]) explains it all."""
    rng = np.random.default_rng(5)
    offset = rng.normal(0, 5, (120, 3))
    K, d = 300, 240
    R = np.empty((K, 3, 3))
    for k in range(K):
        x = offset[k % 120] + rng.normal(0, 0.7, 3) + (2.5 * DELTA["a"] if k > d else 0)
        R[k] = [x, x - DELTA["a"], x - DELTA["b"]]
    fixed = I.isolate_series(I.Isolator(NAMES, np.zeros(3), np.eye(3)), range(K), R, d)[-1]
    fit = I.isolate_series(I.Isolator(NAMES, np.zeros(3), np.eye(3), scale_range=(0.2, 5)),
                           range(K), R, d)[-1]
    assert fit.decision == "a"
    assert fit.normalised[1] < fixed.normalised[1]
    with pytest.raises(ValueError, match="scale_range"):
        I.Isolator(NAMES, np.zeros(3), np.eye(3), scale_range=(2, 1))
