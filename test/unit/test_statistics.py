"""Statistics (statistics.py): the formulas of its docstring, and its two faces.

Every expectation is computed independently of the code under test: plain-Python
transcriptions of the formulas, closed-form values, or the distribution the statistic
must have on healthy (Gaussian) data.  ``series`` (the vectorised face) must equal
``update`` sample by sample bit for bit, from any state, in blocks of any length.
"""

import math

import numpy as np
import pytest

from str_fault_monitor.core.statistics import (StatisticSpec, chi2_3_sf, spans,
                                               statistic_series)


def glr(M, mu=(0, 0, 0), A=np.eye(3), m0=1):
    return StatisticSpec("glr", window=M, min_window=m0, mean=tuple(mu),
                         whitening=np.asarray(A)).make()


def cusum(kappa, mu=(0, 0, 0), A=np.eye(3)):
    return StatisticSpec("cusum", drift=kappa, mean=tuple(mu),
                         whitening=np.asarray(A)).make()


def norm_stat(W):
    return StatisticSpec("norm_error", window=W).make()


# ----------------------------------------------------------------------------- helpers
def random_whitening(rng):
    """A random well-conditioned mean (3,) and whitening matrix (3, 3)."""
    return rng.normal(size=3), rng.normal(size=(3, 3)) + 3.0 * np.eye(3)


def residuals_with_gaps(rng, n=400, p_gap=0.08):
    """(n, 3) residual rows with NaN rows (inactive), some isolated, one run of 4."""
    R = rng.normal(size=(n, 3))
    R[rng.random(n) < p_gap] = np.nan
    R[200:204] = np.nan
    R[0] = np.nan               # starts inactive
    return R


def as_samples(R):
    """NaN rows -> None, the way a pipeline hands inactive samples to a statistic."""
    return [None if np.isnan(r).any() else r for r in R]


def whiten(r, mu, A):
    """z = A (r - mu) written out element by element (no numpy matmul)."""
    d = [float(r[i]) - float(mu[i]) for i in range(3)]
    return [sum(float(A[i][j]) * d[j] for j in range(3)) for i in range(3)]


def naive_glr(rows, M, mu, A):
    """g[k] = max over 1 <= m <= min(M, n_k) of ||sum of the last m z||^2 / (2 m);
    None restarts the window and gives 0 (double loop over m and j, plain Python)."""
    out, seg = [], []
    for r in rows:
        if r is None:
            seg = []
            out.append(0.0)
            continue
        seg.append(whiten(r, mu, A))
        n = len(seg)
        best = -math.inf
        for m in range(1, min(M, n) + 1):
            s = [0.0, 0.0, 0.0]
            for j in range(n - m, n):
                for a in range(3):
                    s[a] += seg[j][a]
            best = max(best, (s[0] ** 2 + s[1] ** 2 + s[2] ** 2) / (2.0 * m))
        out.append(best)
    return np.array(out)


def naive_cusum(rows, kappa, mu, A):
    """Two-sided CUSUM per whitened axis, the largest of the six sums; None resets."""
    out = []
    sp, sm = [0.0] * 3, [0.0] * 3
    for r in rows:
        if r is None:
            sp, sm = [0.0] * 3, [0.0] * 3
            out.append(0.0)
            continue
        z = whiten(r, mu, A)
        sp = [max(0.0, sp[a] + z[a] - kappa) for a in range(3)]
        sm = [max(0.0, sm[a] - z[a] - kappa) for a in range(3)]
        out.append(max(sp + sm))
    return np.array(out)


def updates(stat, rows):
    return np.array([stat.update(r) for r in rows])


# ------------------------------------------------------------- 1. GLR, CUSUM, norm error
@pytest.mark.parametrize("M", [1, 2, 7, 50])
def test_glr_update_matches_naive_formula(M):
    rng = np.random.default_rng(10 + M)
    mu, A = random_whitening(rng)
    R = residuals_with_gaps(rng)
    rows = as_samples(R)
    got = updates(glr(M, mu, A), rows)
    want = naive_glr(rows, M, mu, A)
    assert np.all(got[np.isnan(R).any(axis=1)] == 0.0)       # inactive -> 0
    assert np.all(want[~np.isnan(R).any(axis=1)] > 0.0)      # a non-trivial series
    np.testing.assert_allclose(got, want, rtol=1e-11, atol=0)


def test_glr_window_restarts_after_an_inactive_sample():
    # A big shift just before the gap must not be seen after it.
    g = glr(10)
    for _ in range(5):
        g.update(np.array([10.0, 0.0, 0.0]))
    assert g.update(None) == 0.0
    assert g.update(np.array([1.0, 0.0, 0.0])) == pytest.approx(0.5)   # ||1||^2 / 2


def test_cusum_update_matches_naive_recursion():
    rng = np.random.default_rng(30)
    mu, A = random_whitening(rng)
    R = residuals_with_gaps(rng)
    rows = as_samples(R)
    got = updates(cusum(0.7, mu, A), rows)
    want = naive_cusum(rows, 0.7, mu, A)
    assert np.count_nonzero(want) > len(want) // 2
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def test_norm_error_statistic_update_and_segments():
    rng = np.random.default_rng(40)
    R = residuals_with_gaps(rng)
    R[204:230] = rng.normal(size=(26, 3))
    R[230] = np.nan
    W = 6
    got = updates(norm_stat(W), as_samples(R))
    # The streak after the four inactive rows is a fresh norm-error series.
    np.testing.assert_array_equal(got[204:230], norm_stat(W).series(R[204:230]))
    # and by hand: |r| summed over the last W samples of the segment, divided by W,
    # also inside its first window (the initial rise)
    for k in (204, 206, 204 + W + 3):
        lo = max(204, k - W + 1)
        np.testing.assert_allclose(got[k], np.abs(R[lo:k + 1]).sum(axis=0) / W, rtol=1e-12)
    assert np.all(got[np.isnan(R).any(axis=1)] == 0.0)


# ----------------------------------------------------------------------------- 2. distribution
def test_chi2_3_sf_known_values():
    # Tabulated chi^2_3 quantiles: 0.95 -> 7.815, 0.99 -> 11.345; sf(1) = 0.80125.
    assert chi2_3_sf(7.815) == pytest.approx(0.05, abs=2e-5)
    assert chi2_3_sf(11.345) == pytest.approx(0.01, abs=2e-6)
    assert chi2_3_sf(1.0) == pytest.approx(0.801252, abs=1e-6)
    assert chi2_3_sf(0.0) == 1.0 and chi2_3_sf(-1.0) == 1.0
    # mean of chi^2_3 is 3: integral of the survival function over [0, inf)
    x = np.linspace(0.0, 80.0, 80001)
    sf = np.array([chi2_3_sf(v) for v in x])
    assert float(np.sum((sf[1:] + sf[:-1]) / 2) * (x[1] - x[0])) == pytest.approx(3.0,
                                                                                   rel=1e-4)


def test_glr_window_one_is_half_chi2_3_on_whitened_noise():
    # r = mu + L w, w ~ N(0, I), A = L^-1: z = w, so 2 g = ||w||^2 ~ chi^2_3.
    rng = np.random.default_rng(50)
    n = 20000
    mu = np.array([0.002, -0.001, 0.0005])
    L = np.array([[2e-3, 0, 0], [1e-3, 1e-3, 0], [-5e-4, 2e-4, 5e-4]])
    R = mu + rng.normal(size=(n, 3)) @ L.T
    g = glr(1, mu, np.linalg.inv(L)).series(R)
    for h in (0.5, 1.5, 3.0, 5.0):
        p = chi2_3_sf(2 * h)
        frac = float(np.mean(g > h))
        assert abs(frac - p) < 4.0 * math.sqrt(p * (1 - p) / n), (h, frac, p)




# ----------------------------------------------------------------------------- 3. two faces
KINDS = {"glr1": lambda mu, A: glr(1, mu, A), "glr7": lambda mu, A: glr(7, mu, A),
         "glr10_m2": lambda mu, A: glr(10, mu, A, m0=2), "cusum": lambda mu, A: cusum(0.4, mu, A),
         "norm_error": lambda mu, A: norm_stat(6)}


@pytest.mark.parametrize("kind", sorted(KINDS))
@pytest.mark.parametrize("seed", range(3))
def test_series_equals_update_bit_for_bit_from_any_state(kind, seed):
    """The vectorised face continues from the state update left and leaves the state the
    next update needs: the whole stream cut into random blocks (inactive rows inside and
    at block edges) equals update row by row, exactly."""
    rng = np.random.default_rng(300 + seed)
    mu, A = random_whitening(rng)
    R = residuals_with_gaps(rng, n=500)
    act = ~np.isnan(R).any(axis=1)
    R0 = np.where(act[:, None], R, 0.0)
    want = updates(KINDS[kind](mu, A), as_samples(R))
    stat = KINDS[kind](mu, A)
    cuts = np.sort(rng.choice(np.arange(1, 500), size=15, replace=False))
    got = []
    for a, b in zip(np.r_[0, cuts], np.r_[cuts, 500]):
        if rng.random() < 0.3:                       # a block of single updates
            got += [stat.update(R0[k] if act[k] else None) for k in range(a, b)]
        else:
            got += list(stat.series(R0[a:b], act[a:b]))
    np.testing.assert_array_equal(np.array(got), want)
    assert np.count_nonzero(want) > 100


@pytest.mark.parametrize("M", [1, 4, 10])
def test_glr_state_is_its_last_memory_samples(M):
    """``memory``: after a streak of at least M samples, M of them give the same state."""
    rng = np.random.default_rng(60 + M)
    R = rng.normal(size=(40, 3))
    a, b = glr(M), glr(M)
    a.series(R)
    b.series(R[-M:])
    assert a.memory == M
    np.testing.assert_array_equal([a.update(r) for r in R[:5]], [b.update(r) for r in R[:5]])
    assert norm_stat(5).memory is None and cusum(0.5).memory is None


def test_statistic_series_starts_over_at_every_segment():
    rng = np.random.default_rng(9)
    R = rng.normal(size=(60, 3))
    act = np.ones(60, bool)
    steps = np.r_[0:25, 30:45, 0:20]
    spec = StatisticSpec("glr", window=5)
    got = statistic_series(spec, R, act, steps)
    for a, b in ((0, 25), (25, 40), (40, 60)):
        np.testing.assert_array_equal(got[a:b], spec.make().series(R[a:b], act[a:b]))
    assert got[25] == np.sum(R[25] ** 2) / 2                   # a fresh window


def test_spans():
    assert spans([]) == []
    assert spans([True, True, False, True]) == [(0, 2), (3, 4)]
    assert spans([False, False]) == []


def test_spec_is_the_one_place_of_bounds_and_defaults():
    s = StatisticSpec("glr")
    assert s.window == 120 and s.min_window == 1
    assert StatisticSpec("glr", window=10).make().M == 10
    with pytest.raises(ValueError, match="statistic.window"):
        StatisticSpec("glr", window=1001)
    assert StatisticSpec("norm_error", window=5000).make().window == 5000
    with pytest.raises(ValueError, match="statistic.min_window"):
        StatisticSpec("glr", window=3, min_window=4)
    with pytest.raises(ValueError, match="statistic.drift"):
        StatisticSpec("cusum", drift=-1.0)
    with pytest.raises(ValueError, match="active"):
        glr(3).series(np.zeros((4, 3)), np.ones(3, bool))
