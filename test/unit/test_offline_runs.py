"""Bag -> run (str_fault_monitor.offline.runs): one read of the bag, the estimator over its
segments, the onset, and the checks of the inputs."""

import numpy as np
import pytest

from offline_data import bag, write_rows
from str_dl_estimator import weights
from str_dl_estimator.estimator import estimate_series
from str_driver import bagio
from str_fault_monitor.offline import runs

pytest_plugins = ["offline_fixtures"]     # wfile, bad_inputs (session)


def test_several_bags_give_the_runs_of_each_alone(wfile):
    w = weights.load_weights(wfile)
    bags = [bag("healthy_val_11"), bag("tie_trial1")]
    both = runs.run_estimators(bags, w)
    for b, r in zip(bags, both):
        alone = runs.run_estimator(b, w)
        for f in ("steps", "X", "estimate", "error", "in_domain", "mass", "one_step",
                  "one_step_valid", "domain_mass"):
            np.testing.assert_array_equal(getattr(r, f), getattr(alone, f), err_msg=f)
    h, t = both
    assert h.onset_step is None and h.onset_index is None and h.fault_kind == 0
    assert t.onset_step == 360 and t.onset_index == 360 and runs.fault_name(t.fault_kind) == "tie"
    assert t.tip_cols == [2, 3, 4] and t.tip.shape == (720, 3) and t.u.shape == (720, 2)


def test_the_estimator_restarts_at_every_segment(wfile, tmp_path):
    w = weights.load_weights(wfile)
    s = bagio.read_states(bag("healthy_val_05"))
    gap = write_rows(tmp_path / "gap", s, np.r_[0:300, 350:s.n])
    r = runs.run_estimator(gap, w)
    assert runs.run_segments(r) == [(0, 300), (300, s.n - 50)]
    assert not r.one_step_valid[0] and not r.one_step_valid[300] and r.one_step_valid[1:300].all()
    second = estimate_series(w, s.X[350:])             # the second segment from a fresh start
    np.testing.assert_allclose(r.error[300:], second.error, rtol=0, atol=1e-12)
    assert r.index_of(349) == 300 and r.index_of(10 ** 6) is None


def test_inputs_are_checked(wfile, bad_inputs, tmp_path):
    with pytest.raises(runs.OfflineError, match="the STR state is 5-D"):
        runs.load_checked_weights(bad_inputs["lattice3"])
    w = weights.load_weights(wfile)
    with pytest.raises(runs.OfflineError, match="not a rosbag2 bag"):
        f = tmp_path / "x.txt"
        f.write_text("")
        runs.run_estimator(f, w)
    with pytest.raises(runs.OfflineError, match="--B"):
        runs.gain_matrix(w, [1.0, 2.0])
