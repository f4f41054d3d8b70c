"""Helpers of the tests of the offline CLIs: the committed bags, hand-made thresholds and
bags, JSON lines, the one-line error check, an independent norm error.  The session
fixtures they work with are in offline_fixtures.py."""

import json
import pathlib
import subprocess

import numpy as np
from conftest import executable
from str_driver import bagio
from str_fault_monitor.core.thresholds import Profile, Thresholds, save_thresholds

ROOT = pathlib.Path(__file__).resolve().parents[2]
BAGS = ROOT / "bags"
REQUIRED = {"bag", "samples", "onset_step", "detected", "first_detection_step",
            "fd_time_any_s", "fd_time_all_s", "profile", "false_alarm"}


def bag(name) -> str:
    return str(BAGS / name)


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


def one_error_line(capsys, prog):
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"{prog}: error: ") and "\n" not in err, err
    return err


def write_rows(path, s, rows, fault=None):
    """A bag of the given rows of StateSeries s (steps kept), healthy unless fault=(k, step)."""
    kind = np.zeros(len(rows), dtype=np.uint8)
    if fault is not None:
        kind[s.step[rows] >= fault[1]] = fault[0]
    bagio.write_run(path, s.step[rows], s.stamp[rows], s.X[rows, :2], s.X[rows, 2:5], kind)
    return str(path)


def train_tie_bank(d, weights):
    """``train --mode tie`` on tie_trial1 on the lattice of ``weights``: d/tie.npz and the
    bank index d/bank.json (mode tie only)."""
    p = subprocess.run([str(executable("str_dl_estimator", "train")), str(BAGS / "tie_trial1"),
                        "--mode", "tie", "--lattice-from", str(weights), "--bank",
                        str(d / "bank.json"), "-o", str(d / "tie.npz")],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
