"""`report` (str_fault_monitor.cli.report), called in-process through main(argv)."""

import pathlib

from offline_data import bag
from str_fault_monitor.cli import report as report_cli

pytest_plugins = ["offline_fixtures"]     # wfile, thfile, bad_inputs (session)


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


def test_window_in_samples_or_seconds(wfile, thfile, tmp_path, capsys):
    """--window or --window-s (the weights' ts, 0.12 s), never both; with --thresholds it
    must be the file's window (120 samples = 14.4 s)."""
    base = ["--weights", wfile, bag("healthy_val_15"), "-o", str(tmp_path / "fig")]
    assert report_cli.main(base + ["--window", "120", "--window-s", "14.4"]) == 2
    assert "--window and --window-s: give one of them" in capsys.readouterr().err
    assert report_cli.main(base + ["--thresholds", thfile, "--window-s", "12"]) == 2
    err = capsys.readouterr().err
    assert "--window-s 12 (100 samples) differs from the window 120 of" in err, err
    assert report_cli.main(base + ["--window-s", "0.01"]) == 2
    assert "--window-s = 0.01 s at ts 0.12 s is 0 sample(s)" in capsys.readouterr().err
    assert not (tmp_path / "fig").exists()
    assert report_cli.main(base + ["--thresholds", thfile, "--window-s", "14.4"]) == 0
    assert (tmp_path / "fig" / "norm_errors.png").stat().st_size > 10_000
