"""`evaluate` (str_fault_monitor.cli.evaluate), called in-process through main(argv) on
the committed dataset."""

import dataclasses
import hashlib
import json
import pathlib

import numpy as np
import pytest

from offline_data import (REQUIRED, ROOT, bag, independent_norm, json_lines, one_error_line,
                          write_rows, write_thresholds)
from str_dl_estimator import weights
from str_dl_estimator.estimator import estimate_series
from str_driver import bagio
from str_fault_monitor.cli import evaluate as evaluate_cli
from str_fault_monitor.core.calibration import detection_time
from str_fault_monitor.core.thresholds import load_thresholds

pytest_plugins = ["offline_fixtures"]     # wfile, thfile, bad_inputs (session)


def test_evaluate_json_keys_onset_and_fd_times(wfile, thfile, capsys):
    bags = [bag("healthy_val_11"), bag("weight_trial1"), bag("motor_trial2")]
    assert evaluate_cli.main(["--weights", wfile, "--thresholds", thfile, *bags, "--json"]) == 0
    recs = json_lines(capsys)
    assert len(recs) == 3
    for r, b in zip(recs, bags):
        assert REQUIRED <= set(r) and r["bag"] == b and r["samples"] == 720
    h, wt, mo = recs
    assert h["onset_step"] is None and h["fd_time_all_s"] is None and h["fd_time_any_s"] is None
    assert not h["false_alarm"] and not h["detected"] and h["profile"] is None
    th = load_thresholds(thfile)
    w = weights.load_weights(wfile)
    for r in (wt, mo):
        assert r["onset_step"] == 360 and r["detected"] and not r["false_alarm"]
        assert r["first_detection_step"] >= 360 and r["profile"] is not None
        n = independent_norm(estimate_series(w, bagio.read_states(r["bag"]).X).error[:, 2:5])
        for rule in ("any", "all"):
            want = detection_time(n, th.default.threshold, 360, 0.12, rule)
            assert r[f"fd_time_{rule}_s"] == pytest.approx(want, abs=1e-6)
        assert r["fd_time_any_s"] <= r["fd_time_all_s"]


def test_evaluate_false_alarm_tiny_and_huge_thresholds(wfile, tmp_path, capsys):
    bags = [bag("healthy_val_12"), bag("tie_trial1")]
    tiny = write_thresholds(tmp_path / "tiny.yaml", 1e-9)
    assert evaluate_cli.main(["--weights", wfile, "--thresholds", tiny, *bags, "--json"]) == 0
    h, f = json_lines(capsys)
    assert h["false_alarm"] and h["detected"] and h["profile"] == "default"
    assert h["first_detection_step"] <= 2
    assert f["false_alarm"] and f["false_alarm_step"] < 360       # fired before the onset
    # huge thresholds, out-of-domain effectively off -> nothing anywhere
    huge = write_thresholds(tmp_path / "huge.yaml", 1.0, ood=10 ** 5)
    assert evaluate_cli.main(["--weights", wfile, "--thresholds", huge, *bags, "--json"]) == 0
    for r in json_lines(capsys):
        assert not r["detected"] and not r["false_alarm"]
        assert r["first_detection_step"] is None and r["profile"] is None
        assert r["fd_time_any_s"] is None and r["fd_time_all_s"] is None
    # huge thresholds but out-of-domain on: the fault is found by the out_of_domain profile
    ood = write_thresholds(tmp_path / "ood.yaml", 1.0, ood=5)
    assert evaluate_cli.main(["--weights", wfile, "--thresholds", ood, bag("tie_trial1"),
                              "--json"]) == 0
    (r,) = json_lines(capsys)
    assert r["detected"] and r["profile"] == "out_of_domain" and not r["false_alarm"]
    assert r["fd_time_all_s"] is None                     # the thresholds are never reached


def test_evaluate_table(wfile, thfile, capsys):
    bags = [bag("healthy_val_13"), bag("healthy_val_14"), bag("band_trial1"), bag("tie_trial2")]
    assert evaluate_cli.main(["--weights", wfile, "--thresholds", thfile, *bags]) == 0
    out = capsys.readouterr().out
    rows = ["Weight hanging", "Cable tie", "Elastic band", "Motor shutdown"]
    pos = [out.index(r) for r in rows]
    assert pos == sorted(pos)                                 # the paper's order
    assert "Healthy runs: 2 runs, false alarms: 0" in out
    assert "1.19" in out and "0.84" in out                    # the paper's values beside
    t = load_thresholds(thfile).default.threshold * 1e3
    assert f"{t[0]:5.2f}" in out
    # the per-profile table: every row's column bars where the header has them
    # (out_of_domain is longer than the other names)
    lines = out.split("Per profile")[1].splitlines()
    head = next(line for line in lines if line.startswith("profile"))
    bars = [i for i, c in enumerate(head) if c == "|"]
    rows = [line for line in lines if line.split(" ")[0] in
            load_thresholds(thfile).names() + ["out_of_domain"]]
    assert len(rows) == len(load_thresholds(thfile).names()) + 1
    for row in rows:
        assert [i for i, c in enumerate(row) if c == "|"] == bars, row


def test_evaluate_bad_thresholds_and_B(wfile, tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("format_version: 1\nwindow: 120\nprofiles: {default: {treshold: 1}}\n")
    for th in (str(bad), str(tmp_path / "missing.yaml")):
        assert evaluate_cli.main(["--weights", wfile, "--thresholds", th,
                                  bag("healthy_val_01")]) == 2
        one_error_line(capsys, "evaluate")
    good = write_thresholds(tmp_path / "g.yaml", 1.0)
    assert evaluate_cli.main(["--weights", wfile, "--thresholds", good, "--B", "abc",
                              bag("healthy_val_01")]) == 2
    assert "--B" in one_error_line(capsys, "evaluate")
    assert evaluate_cli.main(["--weights", wfile, "--thresholds", good, "--B", "-100",
                              bag("healthy_val_01")]) == 2
    assert "unstable" in one_error_line(capsys, "evaluate")


def test_no_warning_for_identical_retrained_weights(wfile, thfile, tmp_path, capsys):
    w = weights.load_weights(wfile)
    again = tmp_path / "retrained.npz"                       # same model, new creation time
    weights.save_weights(again, dataclasses.replace(
        w, provenance=dataclasses.replace(w.provenance, created_utc="2030-01-01T00:00:00")))
    assert hashlib.sha256(again.read_bytes()).hexdigest() != \
        hashlib.sha256(pathlib.Path(wfile).read_bytes()).hexdigest()
    assert evaluate_cli.main(["--weights", str(again), "--thresholds", thfile,
                              bag("healthy_val_01"), "--json"]) == 0
    assert "warning" not in capsys.readouterr().err
    assert load_thresholds(thfile).provenance["weights_model_sha256"] == weights.model_sha256(w)


def test_evaluate_warns_when_thresholds_belong_to_other_weights(thfile, bad_inputs, capsys):
    assert evaluate_cli.main(["--weights", bad_inputs["far"], "--thresholds", thfile,
                              bag("healthy_val_01"), "--json"]) == 0
    cap = capsys.readouterr()
    assert "evaluate: warning:" in cap.err and "calibrated with weights" in cap.err
    (r,) = [json.loads(x) for x in cap.out.splitlines()]
    # all out of domain: out_of_domain is a warning by default (no event), the paper
    # profile fires on the meaningless errors
    assert r["false_alarm"] and r["out_of_domain_fraction"] > 0.9
    assert r["profiles"]["out_of_domain"]["false_alarms"] == 0


def test_short_bag_warns(wfile, thfile, tmp_path, capsys):
    s = bagio.read_states(bag("healthy_val_05"))
    short = write_rows(tmp_path / "short", s, np.r_[0:50])
    assert evaluate_cli.main(["--weights", wfile, "--thresholds", thfile, short]) == 0
    err = capsys.readouterr().err
    assert "50 samples, fewer than 120" in err and "too short" in err


def test_unknown_fault_kind_and_onset_after_the_end_warn(wfile, thfile, tmp_path, capsys):
    s = bagio.read_states(bag("healthy_val_05"))
    n = s.n
    odd = np.zeros(n, dtype=int)
    odd[400:] = 200                                # a kind the project does not know
    bagio.write_run(tmp_path / "odd", s.step, s.stamp, s.X[:, :2], s.X[:, 2:5], odd)
    late = tmp_path / "late"                      # the onset announced after the last step
    with bagio.BagWriter(late) as w:
        w.add_topic(bagio.TOPIC_STATE, bagio.T_TRUNK_STATE)
        w.add_topic(bagio.TOPIC_FAULT_INJECTION, bagio.T_FAULT_INJECTION)
        for k in range(n):
            t = int(round(float(s.stamp[k]) * 1e9))
            w.write(bagio.TOPIC_STATE, t, bagio.make_trunk_state(
                t, int(s.step[k]), s.X[k, 0], s.X[k, 1], s.X[k, 2:5], "base"))
        t = int(round(float(s.stamp[-1]) * 1e9)) + 1
        w.write(bagio.TOPIC_FAULT_INJECTION, t,
                bagio.make_fault_injection(t, int(s.step[-1]) + 500, 1, ""))
    assert evaluate_cli.main(["--weights", wfile, "--thresholds", thfile, str(tmp_path / "odd"),
                              str(late), "--json"]) == 0
    err = capsys.readouterr().err
    assert "fault kind 200 is none of 1 (weight), 2 (band), 3 (tie), 4 (motor)" in err, err
    assert f"fault onset at step {int(s.step[-1]) + 500}, after its last step" in err, err


@pytest.mark.parametrize("name", ["tie_trial1", "motor_trial2", "band_trial3", "weight_trial2",
                                  "healthy_val_12"])
def test_detections_match_an_independent_implementation(wfile, thfile, name, capsys):
    """`evaluate` fires where test/tools/independent.py does: the bag read with mcap, the
    weights with numpy, every learned node evaluated (no truncated box), Eq. 6, the norm
    error and the fast profile's loop residual + GLR written out again -- nothing of the
    project's code, so the tools are not compared with themselves."""
    import sys
    sys.path.insert(0, str(ROOT / "test" / "tools"))
    import independent

    want = independent.first_detections(wfile, thfile, bag(name))
    assert evaluate_cli.main(["--weights", wfile, "--thresholds", thfile, bag(name),
                              "--json"]) == 0
    rec = json.loads(capsys.readouterr().out)
    got = {p: rec["profiles"][p]["detection_step"] for p in ("default", "fast")}
    assert got == want
    if name.startswith("healthy"):
        assert want == {"default": None, "fast": None}
    else:
        assert want["fast"] is not None and want["fast"] > rec["onset_step"]


def test_clear_hysteresis_in_samples_or_seconds(wfile, thfile, capsys, monkeypatch):
    """--clear-samples or --clear-s (round(s / the weights' ts), 0.12 s here), never both;
    neither: 10 samples (1.2 s) at Ts 0.12 s, as the monitor node's clear_samples / clear_s."""
    from str_fault_monitor.offline import parallel
    seen = []
    real = parallel.evaluate_bags

    def spy(*a, **kw):
        seen.append(kw["clear_samples"])
        return real(*a, **kw)

    monkeypatch.setattr(parallel, "evaluate_bags", spy)
    base = ["--weights", wfile, "--thresholds", thfile, bag("healthy_val_11"), "--json",
            "--jobs", "1"]
    for opts in ([], ["--clear-s", "1.2"], ["--clear-s", "3.6"], ["--clear-samples", "7"]):
        assert evaluate_cli.main(base + opts) == 0
        capsys.readouterr()
    assert seen == [10, 10, 30, 7]
    assert evaluate_cli.main(base + ["--clear-samples", "10", "--clear-s", "1.2"]) == 2
    assert "--clear-samples and --clear-s: give one of them" in one_error_line(capsys,
                                                                               "evaluate")
    assert evaluate_cli.main(base + ["--clear-s", "0.01"]) == 2
    assert "--clear-s = 0.01 s at ts 0.12 s is 0 sample(s)" in one_error_line(capsys,
                                                                             "evaluate")
    assert evaluate_cli.main(base + ["--clear-samples", "0"]) == 2
    assert "--clear-samples must be >= 1, got 0" in one_error_line(capsys, "evaluate")
    assert seen == [10, 10, 30, 7]              # nothing evaluated on a bad option
