"""Calibration from bags as a library (str_fault_monitor.offline.calibrate): the functions
return the thresholds `calibrate` writes, and say through ``note`` what the CLI prints."""

import numpy as np
import pytest

from offline_data import bag, write_rows
from str_driver import bagio
from str_dl_estimator import weights
from str_fault_monitor.cli import calibrate as calibrate_cli
from str_fault_monitor.core.thresholds import (load_thresholds, save_thresholds,
                                               thresholds_to_dict)
from str_fault_monitor.offline import calibrate as cal
from str_fault_monitor.offline.runs import OfflineError, gain_matrix

pytest_plugins = ["offline_fixtures"]     # wfile (session)

HEALTHY = [bag("healthy_train"), bag("healthy_val_01"), bag("healthy_val_02")]


def _held_out(wfile, healthy, trials=(), **kw):
    w = weights.load_weights(wfile)
    opts = dict(weights_path=wfile, window=120, margin=0.3, skip=None, default_rule="any",
                rule="all", rise_fraction=None, sequential=["fast"], rate=0.01,
                loop_length=None, ood_samples=5, ood_factor=0.5, ood_events="warning")
    opts.update(kw)
    return cal.calibrate_held_out(healthy, list(trials), w, gain_matrix(w), **opts)


def _without_time(th):
    d = thresholds_to_dict(th)
    d["provenance"].pop("created_utc")
    return d


def test_held_out_returns_what_the_cli_writes(wfile, tmp_path, capsys):
    out = tmp_path / "th.yaml"
    assert calibrate_cli.main(["--weights", wfile, *HEALTHY, "-o", str(out),
                               "--fault-trials", bag("motor_trial1"),
                               "--sequential", "fast"]) == 0
    res = _held_out(wfile, HEALTHY, [bag("motor_trial1")], note=lambda s: None)
    save_thresholds(res.thresholds, tmp_path / "lib.yaml")
    assert _without_time(load_thresholds(tmp_path / "lib.yaml")) == \
        _without_time(load_thresholds(out))
    assert [r.bag for r in res.default.runs] == HEALTHY
    assert set(res.faults) == {"motor"} and res.alarms == []
    assert res.hours == pytest.approx(sum(r.samples * r.ts for r in res.default.runs) / 3600)


def test_segment_notes_go_to_the_callback(wfile, tmp_path):
    s = bagio.read_states(bag("healthy_val_05"))
    gap = write_rows(tmp_path / "gap", s, np.r_[0:300, 350:400, 450:s.n])
    notes = []
    res = _held_out(wfile, [bag("healthy_train"), gap], sequential=[], note=notes.append)
    assert any("shorter than the window; not used" in n for n in notes)
    assert any("3 run segments" in n for n in notes)
    # the 50-sample segment gives no norm-error series: 1 + 2 series, owners say whose
    assert [o[0] for o in res.default.owners] == [0, 1, 1]


def test_refuses_a_faulty_bag_as_healthy(wfile):
    with pytest.raises(OfflineError, match="not a healthy bag"):
        _held_out(wfile, [bag("weight_trial1")], note=lambda s: None)


def test_paper_protocol_default_is_the_lowest_fault_threshold(wfile):
    w = weights.load_weights(wfile)
    th, reports = cal.calibrate_paper_protocol(
        [bag("motor_trial1"), bag("tie_trial1")], w, gain_matrix(w), weights_path=wfile,
        window=120, rise_fraction=None, rule="all", ood_samples=5)
    assert set(reports) == {"motor", "tie"}
    np.testing.assert_array_equal(th.default.threshold, np.minimum(
        th.profiles["motor"].threshold, th.profiles["tie"].threshold))
    assert th.provenance["rise_fraction"] == cal.PAPER_RISE_FRACTION


def test_parse_sequential():
    assert cal.parse_sequential("fast, baseline") == ["fast", "baseline"]
    assert cal.parse_sequential("None") == []
    with pytest.raises(OfflineError, match="unknown profile 'slow'"):
        cal.parse_sequential("fast,slow")
