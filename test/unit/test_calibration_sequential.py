"""Calibration of the sequential profiles (end of calibration.py): false-alarm rates,
whitening, GLR / tail-fit thresholds, their combination, the out-of-domain level.

Expectations come from closed forms, known quantiles or plain loops, never from a
second call of the function under test.
"""

import math

import numpy as np
import pytest

from str_fault_monitor.core.calibration import (calibrate_sequential_threshold,
                                           glr_gaussian_threshold, ood_level, parse_rate,
                                           tail_fit_threshold, whitening)
from str_fault_monitor.core.statistics import chi2_3_sf


# ----------------------------------------------------------------------------- parse_rate
@pytest.mark.parametrize("text, per_hour", [
    ("1/100h", 0.01), ("1/100 h", 0.01), ("1/100H", 0.01), ("0.5/h", 0.5),
    ("0.01/h", 0.01), ("1e-3", 1e-3), ("2", 2.0), (0.25, 0.25), ("3/10h", 0.3),
])
def test_parse_rate(text, per_hour):
    assert parse_rate(text) == pytest.approx(per_hour, rel=1e-12)


@pytest.mark.parametrize("text", ["", "abc", "1/0h", "0", "-1/h", "0/h", "nan", "inf",
                                  "1/xh", "per hour", "1/100d"])
def test_parse_rate_rejects(text):
    with pytest.raises(ValueError, match="false-alarm rate") as exc:
        parse_rate(text)
    assert "\n" not in str(exc.value)


# ----------------------------------------------------------------------------- whitening
def test_whitening_of_correlated_gaussian_samples():
    rng = np.random.default_rng(1)
    C = np.array([[4.0, 1.5, -0.8], [1.5, 2.0, 0.3], [-0.8, 0.3, 1.0]]) * 1e-8   # m^2
    mu = np.array([1e-4, -2e-4, 5e-5])
    Lc = np.linalg.cholesky(C)
    runs = [mu + rng.normal(size=(n, 3)) @ Lc.T for n in (6000, 4000)]
    runs[0][[0, 17, 500]] = np.nan                   # inactive rows are not used
    m, A, used = whitening(runs)
    assert used == 10000 - 3
    # on the population covariance: A C A^T ~ I (sampling error ~ 1/sqrt(n) = 1 %)
    np.testing.assert_allclose(A @ C @ A.T, np.eye(3), atol=0.05)
    np.testing.assert_allclose(m, mu, atol=4 * 2e-4 / math.sqrt(used))
    # on the calibration data itself it is exact
    R = np.vstack([r[np.isfinite(r).all(axis=1)] for r in runs])
    Z = (R - m) @ A.T
    np.testing.assert_allclose(Z.mean(axis=0), 0.0, atol=1e-9)
    np.testing.assert_allclose(np.cov(Z.T), np.eye(3), atol=1e-9)


def test_whitening_errors():
    rng = np.random.default_rng(2)
    with pytest.raises(ValueError, match="residual samples to estimate their covariance, got 29"):
        whitening([rng.normal(size=(29, 3))])
    R = rng.normal(size=(100, 3))
    R[:, 2] = 0.5                                    # constant axis
    with pytest.raises(ValueError, match="singular"):
        whitening([R])


# ----------------------------------------------------------------------------- GLR threshold
@pytest.mark.parametrize("window, p", [(1, 0.05), (1, 1e-6), (10, 1e-5), (120, 3e-7)])
def test_glr_gaussian_threshold_solves_the_union_bound(window, p):
    h = glr_gaussian_threshold(window, p)
    assert window * chi2_3_sf(2 * h) == pytest.approx(p, rel=1e-9)


def test_glr_gaussian_threshold_known_value():
    # window 1, p = 0.05: 2 h = chi^2_3 95 % quantile = 7.8147
    assert glr_gaussian_threshold(1, 0.05) == pytest.approx(7.8147 / 2, abs=1e-4)
    # a longer window spends the same budget on more tests: a higher threshold
    assert glr_gaussian_threshold(10, 0.05) > glr_gaussian_threshold(1, 0.05)


# ----------------------------------------------------------------------------- tail fit
def test_tail_fit_recovers_the_exponential_quantile():
    rng = np.random.default_rng(3)
    beta = 2.5
    v = rng.exponential(beta, size=200_000)
    p = 1e-6
    h, d = tail_fit_threshold(v, p)
    true = beta * math.log(1.0 / p)          # P(v > h) = exp(-h / beta) = p
    assert h == pytest.approx(true, rel=0.03)
    assert d["u"] == pytest.approx(beta * math.log(100.0), rel=0.03)      # 99th percentile
    assert d["beta"] == pytest.approx(beta, rel=0.05)                     # memoryless
    assert d["fraction_above_u"] == pytest.approx(0.01, rel=0.01)
    assert d["samples"] == 200_000


def test_tail_fit_errors():
    with pytest.raises(ValueError, match=">= 100 active healthy statistic samples, got 99"):
        tail_fit_threshold(np.arange(99.0), 1e-3)
    with pytest.raises(ValueError, match="above the 0.99 quantile, got 0 of 1000"):
        tail_fit_threshold(np.ones(1000), 1e-3)       # nothing above the quantile


# ----------------------------------------------------------------------------- combination
TS = 0.1


def check_candidates(cal, stat, kind, window, rate):
    allv = np.concatenate([np.asarray(s, float) for s in stat])
    p = rate * TS / 3600.0
    hmax = float(allv.max())
    assert cal.healthy_max == hmax
    assert cal.hours == pytest.approx(allv.size * TS / 3600.0)
    assert cal.design_rate_per_hour == rate
    cands = {"tail fit": cal.tail_threshold, "healthy max x (1 + margin)": 1.05 * hmax}
    if kind == "glr":
        assert window * chi2_3_sf(2 * cal.gaussian_threshold) == pytest.approx(p, rel=1e-9)
        cands["Gaussian union bound"] = cal.gaussian_threshold
    else:
        assert cal.gaussian_threshold is None
    winner = max(cands, key=cands.get)
    assert cal.threshold == pytest.approx(cands[winner], rel=1e-12)
    assert cal.threshold >= max(cands.values()) * (1 - 1e-12)
    assert cal.method.endswith(f"-> {winner}"), cal.method
    d = cal.as_dict()
    assert d["threshold_tail_fit"] == cal.tail_threshold and d["healthy_max"] == hmax
    return winner


def test_calibrate_sequential_gaussian_wins_on_small_values():
    rng = np.random.default_rng(4)
    stat = [rng.exponential(0.1, 3000) for _ in range(2)]      # far below chi^2 levels
    cal = calibrate_sequential_threshold(stat, "glr", 10, TS, 1 / 100)
    assert check_candidates(cal, stat, "glr", 10, 1 / 100) == "Gaussian union bound"


def test_calibrate_sequential_tail_fit_wins_on_a_heavy_tail():
    rng = np.random.default_rng(5)
    stat = [rng.exponential(20.0, 5000)]
    stat[0][0] = 0.0
    cal = calibrate_sequential_threshold(stat, "glr", 10, TS, 1 / 100)
    assert check_candidates(cal, stat, "glr", 10, 1 / 100) == "tail fit"
    # the tail fit itself, by hand: u + beta log(q_u / p)
    v = stat[0]
    u = np.quantile(v, 0.99)
    exc = v[v > u] - u
    p = (1 / 100) * TS / 3600
    assert cal.tail_threshold == pytest.approx(u + exc.mean() * math.log(exc.size / v.size / p),
                                               rel=1e-9)


def test_calibrate_sequential_healthy_max_wins_on_one_spike_cusum():
    rng = np.random.default_rng(6)
    s = rng.exponential(1.0, 2000)
    s[1234] = 1e4
    cal = calibrate_sequential_threshold([s], "cusum", 10, TS, 100.0)
    assert check_candidates(cal, [s], "cusum", 10, 100.0) == "healthy max x (1 + margin)"
    assert cal.threshold == pytest.approx(1.05e4)


def test_calibrate_sequential_errors():
    with pytest.raises(ValueError, match="false-alarm rate"):
        calibrate_sequential_threshold([np.ones(200)], "glr", 10, TS, 0.0)
    with pytest.raises(ValueError, match="ts"):
        calibrate_sequential_threshold([np.ones(200)], "glr", 10, -1.0, 1.0)


# ----------------------------------------------------------------------------- ood level
def lowest_persistent_mass(runs, n):
    """Plain loop: the lowest value v such that some run stays <= v for n samples in a
    row, i.e. min over runs and windows of n samples of the window's max."""
    low = math.inf
    for run in runs:
        for i in range(len(run) - n + 1):
            w = max(float(x) for x in run[i:i + n])
            low = min(low, w)
    return low


def test_ood_level_is_factor_times_the_lowest_persistent_mass():
    rng = np.random.default_rng(7)
    runs = [0.6 + 0.4 * rng.random(300) for _ in range(3)]
    runs[1][100] = 0.05                  # one-sample dips do not persist
    runs[2][50:53] = [0.3, 0.35, 0.32]   # three samples: persists for n = 3, not 5
    runs.append(np.array([0.01] * 4))    # shorter than n = 5: skipped
    for n, factor in ((5, 0.5), (3, 0.5), (1, 0.8)):
        level, low = ood_level(runs, n, factor)
        want = lowest_persistent_mass([r for r in runs if len(r) >= n], n)
        assert low == pytest.approx(want, rel=1e-15)
        assert level == pytest.approx(factor * want, rel=1e-15)
    assert ood_level(runs, 5)[1] > 0.6           # neither the dips nor the short run
    assert ood_level(runs[:3], 3)[1] == pytest.approx(0.35)
    assert ood_level(runs, 4)[1] == pytest.approx(0.01)


def test_ood_level_clamped_and_errors():
    assert ood_level([np.full(10, 0.9)], 5, factor=2.0)[0] == 1.0
    with pytest.raises(ValueError, match="no healthy run has 5 samples"):
        ood_level([np.ones(4), np.ones(3)], 5)
