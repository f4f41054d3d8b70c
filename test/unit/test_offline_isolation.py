"""Fault isolation over bags (str_fault_monitor.offline.isolation): the leave-one-trial-out
acceptance numbers on the committed bags, and the bank's lattice check."""

import pytest
from conftest import BAGS
from str_dl_estimator.weights import load_weights
from str_fault_monitor.core.thresholds import load_thresholds
from str_fault_monitor.offline.isolation import leave_one_out, load_bank_on


def test_leave_one_trial_out_on_the_committed_bags(model):
    weights, thresholds = model
    res = leave_one_out(str(BAGS), load_weights(weights), load_thresholds(thresholds))
    ok = [r for r in res["in_bank"] if r["decision"] == r["truth"]
          and r["from_detection_s"] <= 2.0]
    assert len(ok) == 12, [(r["bag"], r["decision"]) for r in res["in_bank"]]
    # a fault whose kind was never recorded: mostly unknown, never another fault's name,
    # never healthy (the change lasts)
    for f in ("weight", "band", "tie", "motor"):
        rs = [r for r in res["left_out"] if r["truth"] == f]
        assert sum(r["decision"] == "unknown" for r in rs) >= 2, (f, rs)
        assert not any(r["decision"] not in ("unknown", "healthy") for r in rs), (f, rs)
    for r in res["left_out"]:
        assert r["decision"] != "healthy" and r["lasting"], (r["bag"], r["decision"])
    for h in res["healthy"]:
        assert h["decision"] in ("", "healthy", "unknown")
        assert h["forced_decision"] in ("healthy", "unknown")


def test_a_bank_on_another_lattice_is_refused(model, tmp_path):
    from offline_data import train_tie_bank
    from str_dl_estimator import learning, weights
    from str_driver import bagio

    w, _ = model
    train_tie_bank(tmp_path, w)
    assert load_bank_on(tmp_path / "bank.json", load_weights(w)).names == ("tie",)
    X = bagio.read_states(BAGS / "healthy_train").X[:200]
    other = weights.weights_from_result(learning.train(X, 0.12, m=5))
    with pytest.raises(ValueError, match="bank.json: its modes are on another lattice than "
                                         "W.npz"):
        load_bank_on(tmp_path / "bank.json", other, "W.npz")
