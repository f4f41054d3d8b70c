"""Fault isolation through the CLIs: `isolate --bank` per bag with figures, `evaluate
--modes` (isolation table and confusion matrix), `report --modes` (the figures), run as
the installed executables."""

import subprocess

import pytest
from conftest import BAGS, executable
from offline_data import train_tie_bank
from str_dl_estimator import modes


@pytest.fixture(scope="module")
def bank(tmp_path_factory, model):
    """A bank of healthy (the model's weights) and tie (learned from tie_trial1)."""
    weights, _ = model
    d = tmp_path_factory.mktemp("bank")
    train_tie_bank(d, weights)
    modes.add_mode(d / "bank.json", "healthy", weights)
    return d, weights


def test_isolate_cli_per_bag_and_plot(bank, model, tmp_path):
    d, weights = bank
    _, thresholds = model
    p = subprocess.run([str(executable("str_fault_monitor", "isolate")), "--weights",
                        str(weights), "--thresholds", str(thresholds), "--bank",
                        str(d / "bank.json"), str(BAGS / "tie_trial3"), "--plot",
                        str(tmp_path / "fig")], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert "-> tie at step" in p.stdout and ", final)" in p.stdout
    png = tmp_path / "fig" / "tie_trial3_isolation.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_evaluate_modes_reports_isolation_and_confusion(bank, model):
    d, weights = bank
    _, thresholds = model
    ev = str(executable("str_fault_monitor", "evaluate"))
    p = subprocess.run([ev, "--weights", str(weights), "--thresholds", str(thresholds),
                        "--modes", str(d / "bank.json"), str(BAGS / "tie_trial2")],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    row = next(x for x in p.stdout.splitlines() if x.startswith("| tie_trial2 |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1] == "tie" and cells[3] == "tie" and cells[7] == "yes", row
    assert "Confusion matrix" in p.stdout
    p = subprocess.run([ev, "--weights", str(weights), "--thresholds", str(thresholds),
                        "--modes", str(d / "missing.json"), str(BAGS / "tie_trial2")],
                       capture_output=True, text=True)
    assert p.returncode == 2 and p.stdout == ""
    assert p.stderr.strip() == f"evaluate: error: {d / 'missing.json'}: no such mode bank"


def test_report_draws_the_modes_residuals_around_the_decision(bank, model, tmp_path):
    d, weights = bank
    _, thresholds = model
    p = subprocess.run([str(executable("str_fault_monitor", "report")), "--weights",
                        str(weights), "--thresholds", str(thresholds), "--modes",
                        str(d / "bank.json"), str(BAGS / "tie_trial2"), "-o",
                        str(tmp_path / "fig")], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    png = tmp_path / "fig" / "tie_trial2_isolation.png"
    assert str(png) in p.stdout and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_two_modes_of_one_kind_decide_the_kind_over_bags(bank, model, tmp_path):
    """A bank with tie (tie_trial1) and tie__b (tie_trial3, `train --mode tie__b`): the
    decision on tie_trial2 is the kind tie, the JSON names the mode behind it, and the
    confusion matrix has one column per kind."""
    import json
    import shutil
    d, weights = bank
    _, thresholds = model
    for f in d.iterdir():
        shutil.copy(f, tmp_path / f.name)
    p = subprocess.run([str(executable("str_dl_estimator", "train")), str(BAGS / "tie_trial3"),
                        "--mode", "tie__b", "--lattice-from", str(weights), "--bank",
                        str(tmp_path / "bank.json"), "-o", str(tmp_path / "tie__b.npz")],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert modes.load_bank(tmp_path / "bank.json").names == ("healthy", "tie", "tie__b")
    args = ["--weights", str(weights), "--thresholds", str(thresholds)]
    p = subprocess.run([str(executable("str_fault_monitor", "isolate")), *args, "--bank",
                        str(tmp_path / "bank.json"), str(BAGS / "tie_trial2"), "--json"],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    row = json.loads(p.stdout)[0]
    assert row["decision"] == "tie" and row["mode"] in ("tie", "tie__b") and row["lasting"]
    p = subprocess.run([str(executable("str_fault_monitor", "evaluate")), *args, "--modes",
                        str(tmp_path / "bank.json"), str(BAGS / "tie_trial2")],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert "| truth \\ decision | healthy | tie | unknown | none |" in p.stdout
