"""Offline CLIs calibrate / evaluate / report and their shared helpers (offline.py).

In-process calls of main(argv) on the committed dataset; the weights are trained once per
session with the pure core on healthy_train.
"""

import dataclasses
import hashlib
import json
import pathlib

import numpy as np
import pytest

from str_dl_estimator import learning, weights
from str_dl_estimator.estimator import estimate_series
from str_dl_estimator.lattice import Lattice
from str_driver import bagio
from str_fault_monitor.cli import calibrate as calibrate_cli
from str_fault_monitor.cli import evaluate as evaluate_cli
from str_fault_monitor.cli import report as report_cli
from str_fault_monitor.offline import evaluation
from str_fault_monitor.offline import runs as offline
from str_fault_monitor.core.calibration import detection_time
from str_fault_monitor.core.thresholds import Profile, Thresholds, load_thresholds, save_thresholds

ROOT = pathlib.Path(__file__).resolve().parents[2]
BAGS = ROOT / "bags"
REQUIRED = {"bag", "samples", "onset_step", "detected", "first_detection_step",
            "fd_time_any_s", "fd_time_all_s", "profile", "false_alarm"}


def bag(name) -> str:
    return str(BAGS / name)


@pytest.fixture(scope="session")
def wfile(tmp_path_factory):
    s = bagio.read_states(bag("healthy_train"))
    res = learning.train(s.X, s.sample_period())
    w = weights.weights_from_result(res, [bag("healthy_train")])
    path = tmp_path_factory.mktemp("w") / "w.npz"
    weights.save_weights(path, w)
    return str(path)


@pytest.fixture(scope="session")
def thfile(wfile, tmp_path_factory):
    out = tmp_path_factory.mktemp("th") / "th.yaml"
    # the dataset's calibration split: healthy_train + healthy_val_01..10
    healthy = [bag("healthy_train")] + [bag(f"healthy_val_{i:02d}") for i in range(1, 11)]
    rc = calibrate_cli.main(["--weights", wfile, *healthy, "-o", str(out)])
    assert rc == 0
    return str(out)


def write_thresholds(path, t, ood=5, window=120):
    th = Thresholds({"default": Profile("default", [t] * 3)}, window=window,
                    out_of_domain_samples=ood)
    save_thresholds(th, path)
    return str(path)


def json_lines(capsys):
    out = capsys.readouterr().out.strip().splitlines()
    return [json.loads(line) for line in out]


def independent_norm(err, W=120):
    """Mean |e| over the last W samples, always / W (explicit loop)."""
    a = np.abs(err)
    return np.array([a[max(0, k - W + 1):k + 1].sum(axis=0) / W for k in range(len(a))])


# ----------------------------------------------------------------------------- calibrate
def test_calibrate_default_is_margin_times_healthy_max(wfile, tmp_path, capsys):
    out = tmp_path / "th.yaml"
    healthy = [bag("healthy_train"), bag("healthy_val_01"), bag("healthy_val_02")]
    rc = calibrate_cli.main(["--weights", wfile, *healthy, "-o", str(out), "--margin", "0.3"])
    assert rc == 0
    printed = capsys.readouterr().out
    th = load_thresholds(out)
    w = weights.load_weights(wfile)
    H = np.zeros(3)
    for b in healthy:
        X = bagio.read_states(b).X
        n = independent_norm(estimate_series(w, X).error[:, 2:5])
        H = np.maximum(H, n[119:].max(axis=0))
    np.testing.assert_allclose(th.default.threshold, 1.3 * H, rtol=1e-9)
    assert th.window == 120 and th.out_of_domain_samples == 5 and th.default.rule == "any"
    prov = th.provenance
    assert prov["weights_sha256"] == hashlib.sha256(pathlib.Path(wfile).read_bytes()).hexdigest()
    assert [h["path"] for h in prov["healthy_bags"]] == healthy
    assert prov["margin"] == 0.3 and prov["B"] == {"diag": [0.5] * 5}
    assert f"{H[0] * 1e3:.4f}" in printed and f"{1.3 * H[1] * 1e3:.4f}" in printed
    assert "+30.0%" in printed


def test_calibrate_fault_profiles_and_glob(wfile, tmp_path, capsys):
    out = tmp_path / "th.yaml"
    # an unexpanded pattern (quoted in a shell) is expanded by the tool itself
    rc = calibrate_cli.main(["--weights", wfile, str(BAGS / "healthy_val_0[12]"), "-o", str(out),
                             "--fault-trials", bag("weight_trial1"), bag("weight_trial2"),
                             bag("motor_trial1"), "--margin", "0.5", "--window", "60",
                             "--sequential", "none"])
    assert rc == 0
    th = load_thresholds(out)
    assert th.window == 60 and th.names() == ["default", "weight", "motor"]
    assert len(th.provenance["healthy_bags"]) == 2
    for name in ("weight", "motor"):
        p = th.profiles[name]
        assert p.rule == "all" and np.all(p.threshold >= th.default.threshold)
        assert p.detection_time_s is not None and p.detection_time_s >= 0
    assert {f["fault"] for f in th.provenance["fault_bags"]} == {"weight", "motor"}
    assert "profile weight" in capsys.readouterr().out


# ----------------------------------------------------------------------------- evaluate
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


def test_false_alarm_logic_hand_made():
    # window 10, onset at step 200: a burst at steps 50-59 (false alarm), the fault after 200
    n = 300
    steps = np.arange(n)
    err = np.zeros((n, 5))
    err[50:60, 2:5] = 1.0
    err[210:, 2:5] = 1.0

    def run(e, onset):
        return offline.BagRun("synthetic", 0.12, steps, steps * 0.12, np.zeros((n, 5)),
                              np.zeros((n, 5)), e, np.ones(n, bool), np.ones(n), [2, 3, 4],
                              onset, 4 if onset is not None else 0, "")
    th = Thresholds({"default": Profile("default", [0.5] * 3, rule="all")}, window=10)
    ev = evaluation.evaluate_run(run(err, 200), th)
    assert ev.false_alarm and ev.false_alarms[0].step == 55     # 6/10 > 0.5 (strict)
    assert ev.detected and ev.first_detection_step == 215 and ev.profile == "default"
    assert ev.fd_time_all_s == pytest.approx(15 * 0.12) and ev.fault == "motor"
    clean = err.copy()
    clean[50:60] = 0.0
    ev = evaluation.evaluate_run(run(clean, 200), th)
    assert not ev.false_alarm and ev.detected
    ev = evaluation.evaluate_run(run(clean, None), th)            # no fault: any detection = FA
    assert ev.false_alarm and ev.detected and ev.fd_time_all_s is None
    ev = evaluation.evaluate_run(run(np.zeros((n, 5)), None), th)
    assert not ev.false_alarm and not ev.detected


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


# ----------------------------------------------------------------------------- report
def test_report_writes_pngs(wfile, thfile, tmp_path, capsys):
    outdir = tmp_path / "fig"
    assert report_cli.main(["--weights", wfile, "--thresholds", thfile, bag("healthy_val_15"),
                            bag("motor_trial1"), "-o", str(outdir)]) == 0
    paths = capsys.readouterr().out.split()
    names = sorted(pathlib.Path(p).name for p in paths)
    assert names == ["fig89_motor.png", "healthy_val_15_estimation.png",
                     "motor_trial1_estimation.png", "norm_errors.png"]
    for p in paths:
        data = pathlib.Path(p).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    # without thresholds: figures still come out
    assert report_cli.main(["--weights", wfile, bag("healthy_val_15"), "-o",
                            str(tmp_path / "fig2")]) == 0
    assert (tmp_path / "fig2" / "norm_errors.png").stat().st_size > 10_000


# ----------------------------------------------------------------------------- bad input
@pytest.fixture(scope="session")
def bad_inputs(tmp_path_factory, wfile):
    d = tmp_path_factory.mktemp("bad")
    nostate = d / "no_state_bag"
    with bagio.BagWriter(nostate) as w:
        w.add_topic(bagio.TOPIC_FAULT_INJECTION, bagio.T_FAULT_INJECTION)
        w.write(bagio.TOPIC_FAULT_INJECTION, 0, bagio.make_fault_injection(0, 0, 0))
    corrupt = d / "corrupt.npz"
    corrupt.write_bytes(pathlib.Path(wfile).read_bytes()[:500])
    X = bagio.read_states(bag("healthy_train")).X[:200]
    w3 = weights.weights_from_result(learning.train(X[:, 2:5], 0.12, m=5))
    lat3 = d / "w3.npz"
    weights.save_weights(lat3, w3)
    Xs = X + np.array([0, 0, 1.0, 1.0, 1.0])                  # a trajectory 1 m away
    wf = weights.weights_from_result(learning.train(Xs, 0.12, lattice=Lattice.from_data(Xs, m=5)))
    far = d / "wfar.npz"
    weights.save_weights(far, wf)
    return {"nostate": str(nostate), "corrupt": str(corrupt), "lattice3": str(lat3),
            "far": str(far)}


def _one_error_line(capsys, prog):
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"{prog}: error: ") and "\n" not in err, err
    return err


CASES = ["missing_bag", "no_state", "corrupt_weights", "lattice3", "missing_weights",
         "no_weights_arg"]


# far_lattice (weights of a trajectory the healthy bags never visit) is an error for
# calibrate only; evaluate / report show such a run as out of domain (a result).
@pytest.mark.parametrize("tool,case", [(t, c) for t in ("calibrate", "evaluate", "report")
                                       for c in CASES] + [("calibrate", "far_lattice")])
def test_bad_input_exit_2_one_line(tool, case, wfile, thfile, bad_inputs, tmp_path, capsys):
    w, b = wfile, bag("healthy_val_01")
    if case == "missing_bag":
        b = str(tmp_path / "no_such_bag")
    elif case == "no_state":
        b = bad_inputs["nostate"]
    elif case == "corrupt_weights":
        w = bad_inputs["corrupt"]
    elif case == "lattice3":
        w = bad_inputs["lattice3"]
    elif case == "far_lattice":
        w = bad_inputs["far"]
    elif case == "missing_weights":
        w = str(tmp_path / "none.npz")
    argv = [b] + ([] if case == "no_weights_arg" else ["--weights", w])
    if tool == "calibrate":
        argv += ["-o", str(tmp_path / "th.yaml")]
    elif tool == "evaluate":
        argv += ["--thresholds", thfile]
    else:
        argv += ["-o", str(tmp_path / "fig")]
    main = {"calibrate": calibrate_cli, "evaluate": evaluate_cli, "report": report_cli}[tool].main
    assert main(argv) == 2
    err = _one_error_line(capsys, tool)
    hint = {"missing_bag": "no_such_bag", "no_state": "str/state", "corrupt_weights": "corrupt",
            "lattice3": "another lattice", "far_lattice": "outside the trained domain",
            "missing_weights": "cannot open", "no_weights_arg": "--weights"}[case]
    assert hint in err
    if tool == "calibrate":
        assert not (tmp_path / "th.yaml").exists()


def test_calibrate_rejects_wrong_kind_of_bag(wfile, tmp_path, capsys):
    out = str(tmp_path / "th.yaml")
    assert calibrate_cli.main(["--weights", wfile, bag("weight_trial1"), "-o", out]) == 2
    assert "not a healthy bag" in _one_error_line(capsys, "calibrate")
    assert calibrate_cli.main(["--weights", wfile, bag("healthy_val_01"), "-o", out,
                               "--fault-trials", bag("healthy_val_02")]) == 2
    assert "not a fault" in _one_error_line(capsys, "calibrate")
    assert calibrate_cli.main(["--weights", wfile, str(BAGS / "nothing_*"), "-o", out]) == 2
    assert "no bag matches" in _one_error_line(capsys, "calibrate")
    assert calibrate_cli.main(["--weights", wfile, bag("healthy_val_01"), "-o",
                               str(tmp_path / "nodir" / "th.yaml")]) == 2
    assert "does not exist" in _one_error_line(capsys, "calibrate")


def test_evaluate_bad_thresholds_and_B(wfile, tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("format_version: 1\nwindow: 120\nprofiles: {default: {treshold: 1}}\n")
    for th in (str(bad), str(tmp_path / "missing.yaml")):
        assert evaluate_cli.main(["--weights", wfile, "--thresholds", th,
                                  bag("healthy_val_01")]) == 2
        _one_error_line(capsys, "evaluate")
    good = write_thresholds(tmp_path / "g.yaml", 1.0)
    assert evaluate_cli.main(["--weights", wfile, "--thresholds", good, "--B", "abc",
                              bag("healthy_val_01")]) == 2
    assert "--B" in _one_error_line(capsys, "evaluate")
    assert evaluate_cli.main(["--weights", wfile, "--thresholds", good, "--B", "-100",
                              bag("healthy_val_01")]) == 2
    assert "unstable" in _one_error_line(capsys, "evaluate")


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


def _write_rows(path, s, rows, fault=None):
    """A bag of the given rows of StateSeries s (steps kept), healthy unless fault=(k, step)."""
    kind = np.zeros(len(rows), dtype=np.uint8)
    if fault is not None:
        kind[s.step[rows] >= fault[1]] = fault[0]
    bagio.write_run(path, s.step[rows], s.stamp[rows], s.X[rows, :2], s.X[rows, 2:5], kind)
    return str(path)


def test_gap_bag_equals_its_pieces(wfile, tmp_path, capsys):
    """Issue 14: steps 300-349 removed from a healthy run -> calibrate writes the thresholds
    it writes for the two gap-free pieces given as runs of their own (every profile, bit
    for bit), and evaluate gives the same events as on the pieces; both say so."""
    s = bagio.read_states(bag("healthy_val_05"))
    rows = np.r_[0:300, 350:s.n]
    gap = _write_rows(tmp_path / "gap", s, rows)
    a = _write_rows(tmp_path / "a", s, np.r_[0:300])
    b = _write_rows(tmp_path / "b", s, np.r_[350:s.n])
    base = [bag("healthy_train"), bag("healthy_val_01"), bag("healthy_val_02")]
    t_gap, t_parts = tmp_path / "t_gap.yaml", tmp_path / "t_parts.yaml"
    assert calibrate_cli.main(["--weights", wfile, *base, gap, "-o", str(t_gap)]) == 0
    assert "2 run segments" in capsys.readouterr().err
    assert calibrate_cli.main(["--weights", wfile, *base, a, b, "-o", str(t_parts)]) == 0
    g, p = load_thresholds(t_gap), load_thresholds(t_parts)
    np.testing.assert_array_equal(g.default.threshold, p.default.threshold)
    assert g.profiles["fast"].threshold == p.profiles["fast"].threshold
    assert g.profiles["fast"].statistic == p.profiles["fast"].statistic
    assert g.out_of_domain_level == p.out_of_domain_level
    # without the segment rule the gap's jump ran through the estimator: thresholds blew up
    # (issue 14: 14.9 / 9.3 / 2.7 mm); here they are the healthy ones
    assert np.all(g.default.threshold < 6e-3)
    # evaluate: the gap bag's events are those of its pieces (a fault in the second piece)
    fs = bagio.read_states(bag("tie_trial1"))
    fgap = _write_rows(tmp_path / "fgap", fs, np.r_[0:300, 350:fs.n], fault=(3, 360))
    fb = _write_rows(tmp_path / "fb", fs, np.r_[350:fs.n], fault=(3, 360))
    capsys.readouterr()
    assert evaluate_cli.main(["--weights", wfile, "--thresholds", str(t_gap), fgap, fb,
                              "--json"]) == 0
    out = capsys.readouterr()
    rec = [json.loads(line) for line in out.out.splitlines()]
    assert "2 run segments" in out.err
    eg = evaluation.evaluate_run(offline.run_estimator(fgap, weights.load_weights(wfile)), g)
    eb = evaluation.evaluate_run(offline.run_estimator(fb, weights.load_weights(wfile)), g)
    after = [(e.kind, e.profile, e.step) for e in eg.events if e.step >= 350]
    assert after == [(e.kind, e.profile, e.step) for e in eb.events]
    assert rec[0]["profiles"]["fast"] == rec[1]["profiles"]["fast"]
    # the piece is a new run: the loop residual has its first reference one loop after
    # its warm-up (from step 370 + 120), so the tie at 360 is seen from step 490 on
    assert 490 <= rec[0]["profiles"]["fast"]["detection_step"] <= 495


def test_short_bag_warns(wfile, thfile, tmp_path, capsys):
    s = bagio.read_states(bag("healthy_val_05"))
    short = _write_rows(tmp_path / "short", s, np.r_[0:50])
    assert evaluate_cli.main(["--weights", wfile, "--thresholds", thfile, short]) == 0
    err = capsys.readouterr().err
    assert "50 samples, fewer than 120" in err and "too short" in err


@pytest.mark.parametrize("name", ["tie_trial1", "motor_trial2", "band_trial3", "weight_trial2",
                                  "healthy_val_12"])
def test_detections_match_an_independent_implementation(wfile, thfile, name, capsys):
    """`evaluate` fires where test/tools/independent.py does: the bag read with mcap, the
    weights with numpy, every learned node evaluated (no truncated box), Eq. 6, the norm
    error and the fast profile's loop residual + GLR written out again -- nothing of the
    project's code (issue 14: tests that do not compare the tools with themselves)."""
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


def test_calibrate_output_never_written_through_a_symlink(wfile, tmp_path, capsys):
    """Issue 14: `calibrate -o X` wrote X.tmp through a pre-existing symlink. Now the link
    itself is replaced by the new file and its target is untouched."""
    target = tmp_path / "precious.txt"
    target.write_text("do not overwrite\n")
    link = tmp_path / "th.yaml"
    link.symlink_to(target)
    (tmp_path / "th.yaml.tmp").symlink_to(target)          # the old temporary name, too
    assert calibrate_cli.main(["--weights", wfile, bag("healthy_train"), "-o", str(link),
                               "--sequential", "none"]) == 0
    assert target.read_text() == "do not overwrite\n"
    assert not link.is_symlink() and load_thresholds(link).window == 120
