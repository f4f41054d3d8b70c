"""scripts/fd_bounds.py: the lower bounds on the FD time that docs/detection.md quotes."""

import json
import pathlib
import shutil
import sys

import pytest

from str_driver import simulate_cli
from str_fault_monitor.offline import runs as offline

ROOT = pathlib.Path(__file__).resolve().parents[2]
BAGS = ROOT / 'bags'
sys.path.insert(0, str(ROOT / 'scripts'))
import fd_bounds  # noqa: E402


def test_twin_divergence_of_the_committed_trials():
    # A weight acts from the period that starts at the onset: the next sample differs.
    assert fd_bounds.twin_divergence(BAGS / 'weight_trial1') == 1
    # Motor 3 is slack at step 360: the data stay identical beyond Table I's 1.08 s (9 samples).
    for t in (1, 2, 3):
        assert fd_bounds.twin_divergence(BAGS / f'motor_trial{t}') > 9
    assert fd_bounds.twin_divergence(BAGS / 'healthy_val_01') is None     # never differs


def test_twin_divergence_unknown_and_foreign_bags(tmp_path):
    shutil.copytree(BAGS / 'tie_trial1', tmp_path / 'my_tie')
    assert fd_bounds.twin_divergence(tmp_path / 'my_tie') is None        # no known seed
    fake = tmp_path / 'weight_trial1'                                    # right name, other seed
    assert simulate_cli.main(['-o', str(fake), '--seed', '7', '--fault', 'weight']) == 0
    with pytest.raises(offline.OfflineError, match='not the committed bag'):
        fd_bounds.twin_divergence(fake)


def test_cli_json_bounds_are_consistent(model, capsys):
    weights, _ = model
    assert fd_bounds.main(['--weights', str(weights), '--B', '0.5', '--json']) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r['fault'] for r in rows] == ['weight', 'tie', 'band', 'motor']
    for r in rows:
        assert len(r['trials']) == 3 and r['paper_fd_s'] > 0
        # No fixed-threshold rule can fire before the data differ from the healthy twin.
        assert r['data_s'] is not None and r['bound_s']['0.5'] >= r['data_s']
        assert len(r['threshold_mm']['0.5']) == 3


def test_cli_errors(model, tmp_path, capsys):
    weights, _ = model
    assert fd_bounds.main(['--weights', str(weights), '--bags', str(tmp_path)]) == 2
    assert 'no weight/tie/band/motor trials' in capsys.readouterr().err
    assert fd_bounds.main(['--weights', str(tmp_path / 'none.npz')]) == 2
    assert 'none.npz' in capsys.readouterr().err
    assert fd_bounds.main(['--weights', str(weights), '--margin', 'nan']) == 2
    assert '--margin must be a finite number' in capsys.readouterr().err


def test_margin_only_slows_the_bound(model, capsys):
    weights, _ = model
    out = {}
    for m in ('0', '0.3'):
        assert fd_bounds.main(['--weights', str(weights), '--B', '0.5', '--margin', m,
                               '--json']) == 0
        out[m] = {r['fault']: r['bound_s']['0.5']
                  for r in map(json.loads, capsys.readouterr().out.splitlines())}
    assert all(out['0.3'][f] >= out['0'][f] for f in out['0'])
    assert any(out['0.3'][f] > out['0'][f] for f in out['0'])        # the margin acts
