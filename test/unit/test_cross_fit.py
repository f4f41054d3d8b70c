"""Cross-fitted calibration (offline.runs.cross_fitted_runs, calibrate --cross-fit): when
the healthy bags are the model's own training data, each block's residuals come from the
model refitted on the other blocks -- equal to a refit done by hand, larger than the
in-sample residuals, and refused in one line for DL weights or a bad fold count."""

import pathlib

import numpy as np
import pytest

from str_dl_estimator import oe
from str_dl_estimator.models import make_estimator
from str_driver import bagio
from str_fault_monitor.cli import calibrate as calibrate_cli
from str_fault_monitor.core.norm_error import norm_error_series
from str_fault_monitor.core.thresholds import load_thresholds
from str_fault_monitor.offline.runs import (OfflineError, cross_fitted_runs,
                                            load_checked_weights, run_estimator)

ROOT = pathlib.Path(__file__).resolve().parents[2]
BAG = str(ROOT / 'bags' / 'healthy_train')
VAL = str(ROOT / 'bags' / 'healthy_val_01')
pytest_plugins = ["offline_fixtures"]     # wfile (DL weights, session)


@pytest.fixture(scope='module')
def oe_file(tmp_path_factory):
    X = bagio.read_states(BAG).X
    m = oe.fit_oe([X], ts=0.12, delays=8, spacing=2)
    p = tmp_path_factory.mktemp('oe') / 'oe.npz'
    oe.save_oe(p, m)
    return str(p)


def test_each_block_is_scored_by_a_model_that_did_not_fit_it(oe_file):
    m = load_checked_weights(oe_file)
    X = bagio.read_states(BAG).X
    K = len(X)
    runs = cross_fitted_runs([BAG], m, 3)
    edges = np.linspace(0, K, 4).round().astype(int)
    for i in range(3):
        a, b = edges[i], edges[i + 1]
        rest = [p for p in (X[:a], X[b:]) if len(p) >= 2]
        mi = oe.fit_oe(rest, m.ts, m.delays, m.spacing, m.quadratic, m.ridge)
        want = make_estimator(mi).series(X).error[a:b]
        np.testing.assert_allclose(runs[0].error[a:b], want, rtol=1e-9, atol=1e-12)
    inside = run_estimator(BAG, m).tip_error
    assert np.sqrt(np.mean(runs[0].tip_error ** 2)) > np.sqrt(np.mean(inside ** 2))


def test_calibrate_cross_fit_through_the_cli(oe_file, wfile, tmp_path, capsys):
    out, plain = tmp_path / 'cv.yaml', tmp_path / 'plain.yaml'
    assert calibrate_cli.main(['--weights', oe_file, BAG, '-o', str(out), '--margin', '0.3',
                               '--cross-fit', '4', '--sequential', 'one_step']) == 0
    assert 'residuals cross-fitted: 4 blocks' in capsys.readouterr().out
    assert calibrate_cli.main(['--weights', oe_file, BAG, '-o', str(plain), '--margin', '0.3',
                               '--sequential', 'one_step']) == 0
    capsys.readouterr()
    cv, th = load_thresholds(out), load_thresholds(plain)
    assert 'cross-fitted, 4 folds' in cv.provenance['protocol']
    # the default profile is (1 + margin) x the max norm error of the cross-fitted residuals
    e = cross_fitted_runs([BAG], load_checked_weights(oe_file), 4)[0].tip_error
    want = 1.3 * norm_error_series(e, 120)[119:].max(axis=0)
    np.testing.assert_allclose(cv.default.threshold, want, rtol=1e-9)
    assert not np.allclose(cv.default.threshold, th.default.threshold)
    assert calibrate_cli.main(['--weights', oe_file, BAG, VAL, '-o', str(tmp_path / 'v.yaml'),
                               '--cross-fit', '3', '--sequential', 'one_step']) == 0
    capsys.readouterr()
    for argv, msg in ((['--weights', wfile, BAG, '--cross-fit', '3'], 'ARX or OE model'),
                      (['--weights', oe_file, BAG, '--cross-fit', '1'], '--cross-fit must')):
        assert calibrate_cli.main([*argv, '-o', str(tmp_path / 'x.yaml')]) == 2
        err = capsys.readouterr().err.strip()
        assert msg in err and '\n' not in err, err
        assert not (tmp_path / 'x.yaml').exists()
    with pytest.raises(OfflineError, match=r'expected 2\.\.100'):
        cross_fitted_runs([BAG], load_checked_weights(oe_file), 101)
