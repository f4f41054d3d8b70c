"""The ARX residual model on delay coordinates (str_dl_estimator.arx): the fit recovers a
known linear system, ``update`` and ``series`` give the same residuals, the file round
trips and is told apart from DL weights by its kind, and `train --model arx` feeds the
offline pipeline (calibrate's runs) the same numbers as the per-sample face."""

import pathlib

import numpy as np
import pytest

from str_dl_estimator import arx, train_cli
from str_dl_estimator.models import is_arx, load_model, make_estimator, model_digest
from str_dl_estimator.weights import WeightsError, load_weights
from str_fault_monitor.offline.runs import load_checked_weights, run_estimator

ROOT = pathlib.Path(__file__).resolve().parents[2]
TRAIN_BAG = ROOT / 'bags' / 'healthy_train'


def second_order_run(K=400, seed=0):
    """A damped oscillator per tip axis driven by u: position only (no velocity), so a
    map from x[k] alone cannot predict x[k+1]; two delays can, exactly."""
    rng = np.random.default_rng(seed)
    u = np.cumsum(rng.normal(0, 0.1, (K, 2)), axis=0)
    u -= u[0]                  # from rest: x[1] = 0 follows the same law as every sample
    X = np.zeros((K, 5))
    X[:, :2] = u
    a1, a2 = 1.6, -0.7
    for k in range(2, K):
        drive = np.array([0.01 * u[k - 1, 0], 0.01 * u[k - 1, 1], 0.005 * u[k - 1].sum()])
        X[k, 2:] = a1 * X[k - 1, 2:] + a2 * X[k - 2, 2:] + drive
    return X


def test_fit_recovers_second_order_system():
    X = second_order_run()
    m = arx.fit_arx([X], ts=0.01, delays=2, spacing=1, ridge=0.0)
    est = arx.ARXEstimator(m)
    r = est.series(X)
    assert np.abs(r.one_step_error[5:, 2:]).max() < 1e-9      # exact on the tip axes
    one = arx.fit_arx([X], ts=0.01, delays=1, ridge=0.0)     # position only: cannot
    r1 = arx.ARXEstimator(one).series(X)
    assert np.abs(r1.one_step_error[5:, 2:]).max() > 1e-4


@pytest.mark.parametrize('delays,spacing,K', [(3, 1, 200), (4, 5, 120), (3, 10, 40)])
def test_update_and_series_agree(delays, spacing, K):
    X = second_order_run(K, seed=1) + np.random.default_rng(2).normal(0, 1e-3, (K, 5))
    m = arx.fit_arx([X], ts=0.12, delays=delays, spacing=spacing)
    est = make_estimator(m)
    outs = [est.update(x) for x in X]
    state_after_updates = est.update(X[0])            # what a next sample sees
    r = est.series(X)
    state_after_series = est.update(X[0])
    for k, o in enumerate(outs):
        np.testing.assert_allclose(o.estimate, r.estimate[k], rtol=1e-12, atol=1e-13)
        np.testing.assert_allclose(o.one_step_error, r.one_step_error[k], rtol=1e-12,
                                   atol=1e-15)
        assert o.one_step_valid == (k > 0) and o.in_domain
    for a, b in zip(state_after_updates[:2], state_after_series[:2]):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-13)
    assert r.in_domain.all() and (r.mass == 1.0).all()


def test_file_round_trip_and_kind(tmp_path):
    X = second_order_run()
    m = arx.fit_arx([X], ts=0.01, delays=3, spacing=2)
    p = tmp_path / 'm.npz'
    arx.save_arx(p, m)
    back = load_model(p)
    assert is_arx(back) and back.delays == 3 and back.spacing == 2
    np.testing.assert_array_equal(back.theta, m.theta)
    assert model_digest(back) == model_digest(m)
    with pytest.raises(WeightsError, match='an ARX residual model'):
        load_weights(p)                    # a DL-only tool says what the file is
    # a tampered file: theta of the wrong shape
    d = dict(np.load(p))
    d['theta'] = d['theta'][:-1]
    np.savez(tmp_path / 'bad.npz', **d)
    with pytest.raises(WeightsError, match='theta'):
        load_model(tmp_path / 'bad.npz')
    d = dict(np.load(p))
    d['theta'] = d['theta'].astype(str)
    np.savez(tmp_path / 'bad3.npz', **d)
    with pytest.raises(WeightsError, match="wrong type"):
        load_model(tmp_path / 'bad3.npz')
    d = dict(np.load(p))
    d.pop('ridge')
    np.savez(tmp_path / 'bad2.npz', **d)
    with pytest.raises(WeightsError, match="ridge"):
        load_model(tmp_path / 'bad2.npz')


def test_fit_refuses_bad_parameters():
    X = second_order_run(30)
    with pytest.raises(ValueError, match='delays'):
        arx.fit_arx([X], 0.01, delays=0)
    with pytest.raises(ValueError, match='transitions to fit'):
        arx.fit_arx([X[:5]], 0.01, delays=3)


def test_train_model_arx_feeds_the_offline_pipeline(tmp_path, capsys):
    out = tmp_path / 'arx.npz'
    code = train_cli.main([str(TRAIN_BAG), '-o', str(out), '--model', 'arx',
                           '--arx-delays', '3'])
    text, err = capsys.readouterr()
    assert code == 0, err
    assert 'ARX model:      3 delays' in text
    m = load_checked_weights(out)
    run = run_estimator(TRAIN_BAG, m)               # the offline (series) face
    est = make_estimator(m)
    for k in range(run.samples):                    # the node's (update) face
        o = est.update(run.X[k])
        np.testing.assert_allclose(o.one_step_error, run.one_step[k], rtol=1e-12, atol=1e-13)
        np.testing.assert_allclose(o.error, run.error[k], rtol=1e-12, atol=1e-13)
    # the one-step residual of a delay model beats the persistence guess x[k+1] = x[k]
    tip = run.tip
    assert np.sqrt(np.mean(run.tip_one_step[1:] ** 2)) < np.sqrt(np.mean(np.diff(tip, axis=0)
                                                                         ** 2))
    code = train_cli.main([str(TRAIN_BAG), '-o', str(tmp_path / 'x.npz'), '--model', 'arx',
                           '--arx-delays', '0'])
    _, err = capsys.readouterr()
    assert code == 2 and 'delays 0' in err and not (tmp_path / 'x.npz').exists()


def test_profiles_calibrated_on_an_arx_model_describe_the_models_residual(tmp_path, capsys):
    """The sequential presets test whichever model the weights file holds: the profile
    descriptions `calibrate` writes say "the model's one-step residual", not DL's."""
    from str_fault_monitor.cli import calibrate as calibrate_cli
    from str_fault_monitor.core.thresholds import load_thresholds
    from str_fault_monitor.offline.calibrate import SEQUENTIAL_PRESETS

    model, th = tmp_path / 'arx.npz', tmp_path / 'th.yaml'
    assert train_cli.main([str(TRAIN_BAG), '-o', str(model), '--model', 'arx']) == 0
    val = [str(TRAIN_BAG.parent / f'healthy_val_{i:02d}') for i in (1, 2)]
    assert calibrate_cli.main(['--weights', str(model), *val, '--sequential',
                               'fast,one_step,baseline', '-o', str(th)]) == 0
    capsys.readouterr()
    p = load_thresholds(th).profiles
    for name in ('fast', 'one_step'):
        assert p[name].description.startswith("the model's one-step residual"), \
            p[name].description
    assert p['baseline'].description.startswith('model-free baseline')
    assert not [n for n, (*_, text) in SEQUENTIAL_PRESETS.items() if 'DL' in text.split()]


def _bent_run(K=300, seed=3):
    """A tip whose increment has a product of input and position and a one-signed input
    term in it (what the 'generic' features carry, the 'delays' ones cannot)."""
    rng = np.random.default_rng(seed)
    u = np.round(rng.normal(0, 8, (K, 2)))
    X = np.zeros((K, 5))
    X[:, :2] = u
    X[0, 2:] = 0.05
    for k in range(K - 1):
        tip = X[k, 2:]
        X[k + 1, 2:] = (tip + 1e-4 * np.array([u[k, 0], u[k, 1], 0.0])
                        + 2e-3 * u[k, 0] * tip + 1e-4 * np.maximum(u[k, 1], 0)
                        - 0.05 * (tip - 0.05))
    return X + rng.normal(0, 1e-6, X.shape)


@pytest.mark.parametrize('delays,spacing', [(2, 1), (3, 4)])
def test_generic_features_update_and_series_agree(delays, spacing):
    X = _bent_run()
    m = arx.fit_arx([X], ts=0.12, delays=delays, spacing=spacing, ridge=1e-9,
                    features='generic')
    assert m.theta.shape == (arx.n_features(5, delays, 'generic'), 5)
    est = make_estimator(m)
    outs = [est.update(x) for x in X]
    r = est.series(X)
    for k, o in enumerate(outs):
        np.testing.assert_allclose(o.one_step_error, r.one_step_error[k], rtol=1e-10,
                                   atol=1e-15)
        np.testing.assert_allclose(o.estimate, r.estimate[k], rtol=1e-10, atol=1e-13)
    # the products and the one-signed part fit what plain delays cannot
    plain = arx.ARXEstimator(arx.fit_arx([X], 0.12, delays=delays, spacing=spacing))
    e_generic = np.abs(r.one_step_error[5:, 2:]).max()
    e_plain = np.abs(plain.series(X).one_step_error[5:, 2:]).max()
    assert e_generic < 0.1 * e_plain


def test_generic_file_round_trip_and_refusals(tmp_path):
    X = _bent_run()
    m = arx.fit_arx([X], ts=0.12, delays=3, features='generic')
    p = tmp_path / 'g.npz'
    arx.save_arx(p, m)
    back = load_model(p)
    assert back.features == 'generic'
    np.testing.assert_array_equal(back.feature_scale, m.feature_scale)
    np.testing.assert_array_equal(arx.ARXEstimator(back).series(X).one_step_error,
                                  arx.ARXEstimator(m).series(X).one_step_error)
    assert model_digest(back) == model_digest(m)
    d = dict(np.load(p))
    d['feature_scale'] = -d['feature_scale']
    np.savez(tmp_path / 'bad.npz', **d)
    with pytest.raises(WeightsError, match='feature_scale'):
        load_model(tmp_path / 'bad.npz')
    d = dict(np.load(p))
    d['format_version'] = np.int64(1)
    np.savez(tmp_path / 'bad2.npz', **d)
    with pytest.raises(WeightsError, match='version'):
        load_model(tmp_path / 'bad2.npz')
    with pytest.raises(ValueError, match="features 'generic' need delays >= 2"):
        arx.fit_arx([X], 0.12, delays=1, features='generic')
    with pytest.raises(ValueError, match='features'):
        arx.fit_arx([X], 0.12, features='cubic')


def test_bank_of_models_equals_separate_estimators_both_faces():
    X = _bent_run()
    ms = [arx.fit_arx([X[i * 50:]], 0.12, delays=3, spacing=2, features='generic')
          for i in range(3)]
    bank = arx.ARXBank(ms)
    per_sample = []
    for x in X:
        r, valid = bank.update(x)
        per_sample.append(r if valid else np.full_like(r, np.nan))
    series = bank.series(X)
    for j, m in enumerate(ms):
        one = arx.ARXEstimator(m).series(X).one_step_error
        np.testing.assert_allclose(series[1:, j], one[1:], rtol=1e-10, atol=1e-15)
        np.testing.assert_allclose(np.array(per_sample)[1:, j], one[1:], rtol=1e-10,
                                   atol=1e-15)
    assert np.isnan(per_sample[0]).all()
    with pytest.raises(ValueError, match='share delays'):
        arx.ARXBank([ms[0], arx.fit_arx([X], 0.12, delays=2, features='generic')])
