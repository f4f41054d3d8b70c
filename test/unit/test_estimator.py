"""Eq. 6 (stable form), per-sample vs series API, in_domain, NaN handling, bank."""

import numpy as np
import pytest

from str_dl_estimator.estimator import Estimator, EstimatorBank, estimate_series
from str_dl_estimator.lattice import Lattice
from str_dl_estimator.learning import train
from str_dl_estimator.weights import weights_from_result

from test_learning import limit_cycle, naive_gaussians


@pytest.fixture(scope="module")
def small():
    X = limit_cycle(loops=3, per=20, n=3)
    lat = Lattice.from_data(X, m=4)                # box covers the whole lattice
    return X, weights_from_result(train(X, 0.12, lattice=lat))


@pytest.fixture(scope="module")
def trunk():
    X = limit_cycle()                              # 5 loops x 120, 12^5 nodes
    return X, weights_from_result(train(X, 0.12))


def naive_eq6(X, Wbar, lat, B, ts):
    """xbar[0] = x[0]; xbar[k+1] = xbar[k] - Ts B (xbar[k] - x[k]) + Ts Wbar^T S(x[k])."""
    xbar = [X[0].copy()]
    for k in range(len(X) - 1):
        S = naive_gaussians(lat, X[k])
        xbar.append(xbar[k] - ts * B @ (xbar[k] - X[k]) + ts * Wbar.T @ S)
    return np.array(xbar)


@pytest.mark.parametrize("B", [None, 0.8, np.array([0.5, 1.0, 2.0]),
                               np.array([[0.5, 0.1, 0], [0, 0.7, 0], [0.2, 0, 1.0]])])
def test_matches_plain_transcription(small, B):
    X, w = small
    Xe = X + 0.01 * X.std(axis=0) * np.sin(np.arange(len(X)))[:, None]
    Bm = 0.5 * np.eye(3) if B is None else np.diag(np.broadcast_to(B, 3)) if np.ndim(B) < 2 else B
    ref = naive_eq6(Xe, w.dense(), w.lattice, Bm, 0.12)
    est = Estimator(w, B=B)
    out = [est.update(x) for x in Xe]
    xbar = np.array([o.estimate for o in out])
    np.testing.assert_allclose(xbar, ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())
    np.testing.assert_array_equal(np.array([o.error for o in out]), xbar - Xe)
    assert np.array_equal(out[0].estimate, Xe[0])  # xbar[0] = x[0]


def test_series_identical_to_per_sample_and_reset(small):
    X, w = small
    est = Estimator(w)
    first = [est.update(x) for x in X]
    est.reset()
    again = [est.update(x) for x in X]
    res = estimate_series(w, X, batch=False)       # the per-sample path: bit for bit
    for k in range(len(X)):
        assert np.array_equal(first[k].estimate, again[k].estimate)
        assert np.array_equal(res.estimate[k], first[k].estimate)
        assert np.array_equal(res.error[k], first[k].error)
        assert res.in_domain[k] == first[k].in_domain
    assert_batch_equals_per_sample(estimate_series(w, X), res)


def assert_batch_equals_per_sample(batch, per):
    """Both faces take Wbar^T S and the mass from the same box loop on the same factors,
    so the mass, the one-step error and in_domain are equal bit for bit; the batch path
    sums the recurrence of Eq. 6 as a prefix scan (diagonal B), so the estimate and the
    error equal the per-sample path to rounding: 1e-12 of their scale (observed ~1e-15)."""
    for f in ("mass", "one_step_error"):
        a, b = getattr(batch, f), getattr(per, f)
        assert a.shape == b.shape, f
        np.testing.assert_array_equal(a, b, err_msg=f)
    for f in ("estimate", "error"):
        a, b = getattr(batch, f), getattr(per, f)
        assert a.shape == b.shape, f
        scale = max(float(np.abs(b).max()), 1.0)
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * scale, err_msg=f)
    assert np.array_equal(batch.in_domain, per.in_domain)
    assert np.array_equal(batch.one_step_error[0], np.zeros_like(batch.one_step_error[0]))


@pytest.mark.parametrize("B", [None, 0.8, np.array([0.5, 1.0, 2.0]),
                               np.array([[0.5, 0.1, 0], [0, 0.7, 0], [0.2, 0, 1.0]])])
def test_batch_path_equals_per_sample_path(small, B):
    X, w = small
    Xe = X + 0.01 * X.std(axis=0) * np.cos(np.arange(len(X)))[:, None]
    assert_batch_equals_per_sample(estimate_series(w, Xe, B=B),
                                   estimate_series(w, Xe, B=B, batch=False))
    # a bank of two sets (one shifted) and a run far outside the lattice
    w1 = weights_from_result(train(Xe, 0.12, lattice=w.lattice))
    assert_batch_equals_per_sample(estimate_series([w, w1], Xe, B=B),
                                   estimate_series([w, w1], Xe, B=B, batch=False))
    far = Xe + 10 * X.std(axis=0)
    assert_batch_equals_per_sample(estimate_series(w, far, B=B),
                                   estimate_series(w, far, B=B, batch=False))


def test_batch_path_on_the_trunk_lattice_and_state_after(trunk):
    X, w = trunk                                   # 12^5 nodes, box 5^5
    Xe = X + 0.002 * X.std(axis=0) * np.sin(0.7 * np.arange(len(X)))[:, None]
    assert_batch_equals_per_sample(estimate_series(w, Xe), estimate_series(w, Xe, batch=False))
    # the bank is left as update() leaves it: the next sample continues the run
    bank, ref = EstimatorBank([w]), Estimator(w)
    bank.series(Xe[:100])
    for x in Xe[:100]:
        ref.update(x)
    a, b = bank.update(Xe[100]), ref.update(Xe[100])
    np.testing.assert_allclose(a.estimate[0], b.estimate, rtol=0, atol=1e-9)
    assert a.one_step_valid and b.one_step_valid
    with pytest.raises(ValueError, match="NaN or inf"):
        estimate_series(w, np.vstack([Xe[:3], np.full((1, 5), np.nan)]))
    assert estimate_series(w, Xe[:0]).estimate.shape == (0, 5)


def test_wbar_s_with_the_learnings_factors(trunk, monkeypatch):
    # train's check passes the factors the learning computed on the same samples: the
    # same numbers as computing them again, across several BATCH_CHUNK parts
    import str_dl_estimator.estimator as est_mod
    X, w = trunk
    r = train(X, 0.12, lattice=w.lattice)
    starts, F = r.local_factors
    assert starts.shape == X.shape and len(F) == X.shape[1]
    monkeypatch.setattr(est_mod, "BATCH_CHUNK", 256)
    bank = EstimatorBank([w])
    np.testing.assert_array_equal(bank.wbar_s(X, r.local_factors), bank.wbar_s(X))
    with pytest.raises(ValueError, match="factors must be"):
        bank.wbar_s(X[:10], r.local_factors)


def test_tracks_periodic_trajectory_and_flags_out_of_domain(trunk):
    X, w = trunk
    Xe = limit_cycle(loops=6, phase=0.01)          # new samples on the same cycle
    res = estimate_series(w, Xe)
    rel_err = np.abs(res.error) / X.std(axis=0)
    assert rel_err.mean() < 0.03 and rel_err.max() < 0.2
    assert res.in_domain.all()
    est = Estimator(w)
    for offset in ([0, 0, 0.06, 0, 0], [400, 0, 0, 0, 0], [0, 0, 0, 0, 0.05]):
        est.reset()
        assert est.update(X[0] + np.array(offset)).in_domain is False
    # in the middle of the (u1, u2) circle: also never visited
    est.reset()
    assert est.update([0, 0, 0, 0, -0.25]).in_domain is False


def test_nan_raises_and_leaves_state_untouched(small):
    X, w = small
    a, b = Estimator(w), Estimator(w)
    for x in X[:5]:
        a.update(x), b.update(x)
    for bad in ([np.nan, 0, 0], [0, np.inf, 0]):
        with pytest.raises(ValueError, match="NaN or inf"):
            a.update(bad)
    with pytest.raises(ValueError, match="3 entries"):
        a.update([0.0, 0.0])
    for x in X[5:]:
        oa, ob = a.update(x), b.update(x)
        assert np.array_equal(oa.estimate, ob.estimate)
    fresh = Estimator(w)
    with pytest.raises(ValueError):
        fresh.update([np.nan, 0, 0])
    assert np.array_equal(fresh.update(X[0]).estimate, X[0])   # still "first sample"


def test_bank_equals_separate_estimators(small):
    X, w0 = small
    X1 = X * np.array([1.0, 0.9, 1.0]) + np.array([5.0, 0, 0])  # a "fault" trajectory
    w1 = weights_from_result(train(X1, 0.12, lattice=w0.lattice))
    bank = EstimatorBank([w0, w1])
    singles = [Estimator(w0), Estimator(w1)]
    for x in X:
        out = bank.update(x)
        assert out.estimate.shape == (2, 3) and out.in_domain.shape == (2,)
        for j, est in enumerate(singles):
            o = est.update(x)
            np.testing.assert_allclose(out.estimate[j], o.estimate, rtol=1e-14, atol=1e-12)
            assert out.in_domain[j] == o.in_domain
    res = estimate_series([w0, w1], X)
    assert res.estimate.shape == (len(X), 2, 3)
    # domain level: each set's trained mass over its training median; in_domain at >= 0.5
    bank.reset()
    with pytest.raises(ValueError, match="no sample"):
        bank.domain_level()
    lv = []
    for k, x in enumerate(X):
        out = bank.update(x)
        lv.append(bank.domain_level())
        np.testing.assert_allclose(lv[-1], res.mass[k] / [w0.domain_reference,
                                                          w1.domain_reference], rtol=1e-12)
        assert np.array_equal(out.in_domain, lv[-1] >= bank.domain_fraction)
    lv = np.array(lv)
    assert np.median(lv[:, 0]) == pytest.approx(1.0, abs=0.3)   # w0 on its own samples
    assert np.median(lv[:, 1]) < np.median(lv[:, 0])           # w1 was trained elsewhere
    other = Lattice.from_data(X, m=5)
    with pytest.raises(ValueError, match="same lattice"):
        EstimatorBank([w0, weights_from_result(train(X, 0.12, lattice=other))])


def test_parameters(small):
    X, w = small
    assert Estimator(w).ts == w.ts == 0.12
    assert Estimator(w, ts=0.1).ts == 0.1
    np.testing.assert_array_equal(Estimator(w).B, 0.5 * np.eye(3))
    with pytest.raises(ValueError, match="unstable"):
        Estimator(w, B=-1.0)
    with pytest.raises(ValueError, match="unstable"):
        Estimator(w, B=100.0)                      # |1 - Ts B| > 1
    with pytest.raises(ValueError, match="shape"):
        Estimator(w, B=np.ones(4))


def test_one_step_error_is_the_one_step_predictor_residual(small):
    """r1[k] = x[k-1] + Ts Wbar^T S(x[k-1]) - x[k] (naive Gaussians), 0 at k = 0;
    per-sample and series paths agree, and a reset invalidates the next prediction."""
    X, w = small
    Xe = X + 0.01 * X.std(axis=0) * np.cos(np.arange(len(X)))[:, None]
    Wbar = w.dense()
    want = np.zeros_like(Xe)
    for k in range(1, len(Xe)):
        want[k] = Xe[k - 1] + 0.12 * Wbar.T @ naive_gaussians(w.lattice, Xe[k - 1]) - Xe[k]
    r = estimate_series(w, Xe)
    np.testing.assert_allclose(r.one_step_error, want, atol=1e-12, rtol=0)
    est = Estimator(w)
    outs = [est.update(x) for x in Xe[:5]]
    assert [o.one_step_valid for o in outs] == [False, True, True, True, True]
    np.testing.assert_array_equal(outs[3].one_step_error, r.one_step_error[3])
    est.reset()
    o = est.update(Xe[5])
    assert not o.one_step_valid and not o.one_step_error.any()
