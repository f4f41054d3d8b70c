"""The input-driven (output-error) model (str_dl_estimator.oe): the fit recovers a known
FIR system from its inputs alone, ``update`` and ``series`` give the same residuals, a
gain change of the plant shows as a lasting residual (the one-step re-anchoring of ARX
hides it), the file round trips and bad files are refused in one line, ``train --model
oe`` feeds the offline pipeline the per-sample face's numbers, and ``refit`` gives the
same model on the same data."""

import pathlib

import numpy as np
import pytest

from str_dl_estimator import arx, oe, train_cli
from str_dl_estimator.models import (is_oe, load_model, make_estimator, model_digest,
                                     model_kind, refit)
from str_dl_estimator.weights import WeightsError, load_weights
from str_fault_monitor.offline.runs import load_checked_weights, run_estimator

ROOT = pathlib.Path(__file__).resolve().parents[2]
TRAIN_BAG = ROOT / 'bags' / 'healthy_train'


def fir_run(K=600, seed=0, gain=1.0, sag=0.0):
    """The tip as a known FIR of the inputs (delays 0, 3, 6 samples) plus a bias; gain and
    sag change the plant the way a heavier payload does."""
    rng = np.random.default_rng(seed)
    u = np.cumsum(rng.normal(0, 0.05, (K, 2)), axis=0)
    X = np.zeros((K, 5))
    X[:, :2] = u
    up = np.concatenate([np.repeat(u[:1], 6, axis=0), u])      # held before the run
    g = [np.array([[0.02, 0.0, 0.01], [0.0, 0.03, 0.0]]),
         np.array([[0.01, 0.005, 0.0], [0.0, 0.01, 0.002]]),
         np.array([[0.004, 0.0, 0.0], [0.002, 0.004, 0.001]])]
    for i, G in enumerate(g):
        X[:, 2:] += up[6 - 3 * i: 6 - 3 * i + K] @ G
    X[:, 2:] = gain * X[:, 2:] + np.array([0.1, 0.1, 0.3]) + np.array([0.0, 0.0, sag])
    return X


def test_fit_recovers_a_known_fir_system():
    X = fir_run()
    m = oe.fit_oe([X], ts=0.01, delays=3, spacing=3, ridge=0.0)
    r = oe.OEEstimator(m).series(X)
    assert np.abs(r.error[:, 2:]).max() < 1e-9                # exact from the inputs alone
    assert np.abs(r.error[:, :2]).max() == 0.0                # the inputs are not predicted
    short = oe.fit_oe([X], ts=0.01, delays=1, ridge=0.0)      # no input history: cannot
    assert np.abs(oe.OEEstimator(short).series(X).error[:, 2:]).max() > 1e-3


def test_a_gain_change_is_a_lasting_residual_that_one_step_hides():
    X = fir_run(seed=3)
    m = oe.fit_oe([X], ts=0.01, delays=3, spacing=3, ridge=0.0)
    heavy = fir_run(seed=4, gain=0.8, sag=0.004)               # new inputs, other plant
    same = fir_run(seed=4)
    e_heavy = oe.OEEstimator(m).series(heavy).error[:, 2:]
    e_same = oe.OEEstimator(m).series(same).error[:, 2:]
    assert np.abs(e_same).max() < 1e-9
    sag = abs(e_heavy[:, 2].mean())
    assert sag > 0.003 and (np.abs(e_heavy[:, 2]) > 0.003).mean() > 0.8   # all along
    a = arx.fit_arx([X], ts=0.01, delays=7, spacing=1)
    r1 = arx.ARXEstimator(a).series(heavy).one_step_error[1:, 2:]
    assert abs(r1[:, 2].mean()) < 0.25 * sag         # re-anchored every sample


@pytest.mark.parametrize('delays,spacing,quadratic,K', [(3, 3, False, 200),
                                                        (4, 5, True, 120), (5, 10, False, 30)])
def test_update_and_series_agree(delays, spacing, quadratic, K):
    X = fir_run(K, seed=1) + np.random.default_rng(2).normal(0, 1e-3, (K, 5))
    m = oe.fit_oe([X], ts=0.12, delays=delays, spacing=spacing, quadratic=quadratic)
    est = make_estimator(m, B=0.5)                  # B does not apply to OE
    outs = [est.update(x) for x in X]
    after_updates = est.update(X[1])                # what a next sample sees
    r = est.series(X)
    after_series = est.update(X[1])
    for k, o in enumerate(outs):
        np.testing.assert_allclose(o.estimate, r.estimate[k], rtol=1e-12, atol=1e-13)
        np.testing.assert_allclose(o.error, r.error[k], rtol=1e-12, atol=1e-13)
        np.testing.assert_allclose(o.one_step_error, r.one_step_error[k], rtol=1e-12,
                                   atol=1e-13)
        assert o.one_step_valid == (k > 0) and o.in_domain
    for a, b in zip(after_updates[:2], after_series[:2]):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-13)
    assert r.in_domain.all() and (r.mass == 1.0).all()


def test_file_round_trip_kind_and_bad_files(tmp_path):
    X = fir_run()
    m = oe.fit_oe([X], ts=0.01, delays=3, spacing=2, quadratic=True)
    p = tmp_path / 'm.npz'
    oe.save_oe(p, m)
    assert model_kind(p) == 'oe'
    back = load_model(p)
    assert is_oe(back) and back.delays == 3 and back.spacing == 2 and back.quadratic
    np.testing.assert_array_equal(back.theta, m.theta)
    assert model_digest(back) == model_digest(m)
    with pytest.raises(WeightsError, match='OE model'):
        load_weights(p)                    # a DL-only tool says what the file is

    def tampered(name, **change):
        d = dict(np.load(p))
        for k, v in change.items():
            if v is None:
                d.pop(k)
            else:
                d[k] = v
        np.savez(tmp_path / name, **d)
        return tmp_path / name
    cases = [('theta', dict(theta=m.theta[:-1])), ('wrong type', dict(theta=m.theta.astype(str))),
             ('ridge', dict(ridge=None)), ('delays', dict(delays=np.int64(0))),
             ('outputs', dict(outputs=np.array([2, 3], np.int64))),
             ('finite', dict(theta=np.full_like(m.theta, np.nan))),
             ('model_kind', dict(model_kind=np.array('koopman')))]
    for i, (match, change) in enumerate(cases):
        with pytest.raises(WeightsError, match=match) as exc:
            load_model(tampered(f'bad{i}.npz', **change))
        assert str(tmp_path) in str(exc.value) and '\n' not in str(exc.value)


def test_fit_refuses_bad_parameters():
    X = fir_run(30)
    with pytest.raises(ValueError, match='delays'):
        oe.fit_oe([X], 0.01, delays=0)
    with pytest.raises(ValueError, match='spacing'):
        oe.fit_oe([X], 0.01, spacing=0)
    with pytest.raises(ValueError, match='samples to fit'):
        oe.fit_oe([X[:5]], 0.01, delays=3)


def test_refit_on_the_same_data_is_the_same_model():
    X = fir_run()
    m = oe.fit_oe([X[:300], X[300:]], 0.01, delays=4, spacing=2, quadratic=True)
    np.testing.assert_allclose(refit(m, [X[:300], X[300:]]).theta, m.theta, rtol=1e-10,
                               atol=1e-12)


def test_train_model_oe_feeds_the_offline_pipeline(tmp_path, capsys):
    out = tmp_path / 'oe.npz'
    code = train_cli.main([str(TRAIN_BAG), '-o', str(out), '--model', 'oe',
                           '--oe-delays', '12', '--oe-spacing', '2'])
    text, err = capsys.readouterr()
    assert code == 0, err
    assert 'OE model:       12 input delays' in text
    m = load_checked_weights(out)
    run = run_estimator(TRAIN_BAG, m)               # the offline (series) face
    est = make_estimator(m)
    for k in range(run.samples):                    # the node's (update) face
        o = est.update(run.X[k])
        np.testing.assert_allclose(o.error, run.error[k], rtol=1e-12, atol=1e-13)
        np.testing.assert_allclose(o.one_step_error, run.one_step[k], rtol=1e-12, atol=1e-13)
    # the inputs explain the simulator's tip better than its mean does
    tip = run.tip
    assert np.sqrt(np.mean(run.tip_error ** 2)) < 0.5 * np.sqrt(np.mean((tip - tip.mean(0))
                                                                        ** 2))
    code = train_cli.main([str(TRAIN_BAG), '-o', str(tmp_path / 'x.npz'), '--model', 'oe',
                           '--oe-spacing', '0'])
    _, err = capsys.readouterr()
    assert code == 2 and 'spacing 0' in err and not (tmp_path / 'x.npz').exists()
