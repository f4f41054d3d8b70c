"""`calibrate` (str_fault_monitor.cli.calibrate), called in-process through main(argv) on
the committed dataset."""

import hashlib
import json
import pathlib

import numpy as np

from offline_data import BAGS, bag, independent_norm, one_error_line, write_rows
from str_dl_estimator import weights
from str_dl_estimator.estimator import estimate_series
from str_driver import bagio
from str_fault_monitor.cli import calibrate as calibrate_cli
from str_fault_monitor.cli import evaluate as evaluate_cli
from str_fault_monitor.core.thresholds import load_thresholds
from str_fault_monitor.offline import evaluation
from str_fault_monitor.offline import runs as offline

pytest_plugins = ["offline_fixtures"]     # wfile, thfile, bad_inputs (session)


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


def test_calibrate_rejects_wrong_kind_of_bag(wfile, tmp_path, capsys):
    out = str(tmp_path / "th.yaml")
    assert calibrate_cli.main(["--weights", wfile, bag("weight_trial1"), "-o", out]) == 2
    assert "not a healthy bag" in one_error_line(capsys, "calibrate")
    assert calibrate_cli.main(["--weights", wfile, bag("healthy_val_01"), "-o", out,
                               "--fault-trials", bag("healthy_val_02")]) == 2
    assert "not a fault" in one_error_line(capsys, "calibrate")
    assert calibrate_cli.main(["--weights", wfile, str(BAGS / "nothing_*"), "-o", out]) == 2
    assert "no bag matches" in one_error_line(capsys, "calibrate")
    assert calibrate_cli.main(["--weights", wfile, bag("healthy_val_01"), "-o",
                               str(tmp_path / "nodir" / "th.yaml")]) == 2
    assert "does not exist" in one_error_line(capsys, "calibrate")


def test_calibrate_output_never_written_through_a_symlink(wfile, tmp_path, capsys):
    """`calibrate -o X` over a symlink X (and a symlink at the temporary name X.tmp)
    replaces the link by the new file; the link's target is never written."""
    target = tmp_path / "precious.txt"
    target.write_text("do not overwrite\n")
    link = tmp_path / "th.yaml"
    link.symlink_to(target)
    (tmp_path / "th.yaml.tmp").symlink_to(target)          # the temporary name, too
    assert calibrate_cli.main(["--weights", wfile, bag("healthy_train"), "-o", str(link),
                               "--sequential", "none"]) == 0
    assert target.read_text() == "do not overwrite\n"
    assert not link.is_symlink() and load_thresholds(link).window == 120


def test_gap_bag_equals_its_pieces(wfile, tmp_path, capsys):
    """Steps 300-349 removed from a healthy run -> calibrate writes the thresholds it
    writes for the run's two segments given as runs of their own (every profile, bit for
    bit), and evaluate gives the same events as on the segments; both say so."""
    s = bagio.read_states(bag("healthy_val_05"))
    rows = np.r_[0:300, 350:s.n]
    gap = write_rows(tmp_path / "gap", s, rows)
    a = write_rows(tmp_path / "a", s, np.r_[0:300])
    b = write_rows(tmp_path / "b", s, np.r_[350:s.n])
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
    # the estimator fed across the gap would raise the thresholds far above the healthy
    # ones (mm: 14.9 / 9.3 / 2.7); segment by segment they are the healthy ones
    assert np.all(g.default.threshold < 6e-3)
    # evaluate: the gap bag's events are those of its pieces (a fault in the second piece)
    fs = bagio.read_states(bag("tie_trial1"))
    fgap = write_rows(tmp_path / "fgap", fs, np.r_[0:300, 350:fs.n], fault=(3, 360))
    fb = write_rows(tmp_path / "fb", fs, np.r_[350:fs.n], fault=(3, 360))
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
