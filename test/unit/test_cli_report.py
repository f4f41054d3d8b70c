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
