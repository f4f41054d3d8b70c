"""Sequential detectors (sequential.py) and their use in FaultDetector (detector.py).

Every expectation here is computed independently of the code under test: plain-Python
transcriptions of the formulas in sequential.py's docstring, closed-form values, or
the distribution the statistic must have on healthy (Gaussian) data.
"""

import math

import numpy as np
import pytest

from str_fault_monitor.core.detector import FaultDetector, run_detector
from str_fault_monitor.core.norm_error import norm_error_series
from str_fault_monitor.core.sequential import (CUSUMStatistic, DirectResidual, GLRStatistic,
                                          LoopResidual, NormErrorStatistic, Pipeline,
                                          ResidualSpec, Sample, StatisticSpec, chi2_3_sf,
                                          residual_series, samples_of)
from str_fault_monitor.core.thresholds import OUT_OF_DOMAIN, Profile, Thresholds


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
    got = updates(GLRStatistic(M, mu, A), rows)
    want = naive_glr(rows, M, mu, A)
    assert np.all(got[np.isnan(R).any(axis=1)] == 0.0)       # inactive -> 0
    assert np.all(want[~np.isnan(R).any(axis=1)] > 0.0)      # a non-trivial series
    np.testing.assert_allclose(got, want, rtol=1e-11, atol=0)


def test_glr_window_restarts_after_an_inactive_sample():
    # A big shift just before the gap must not be seen after it.
    g = GLRStatistic(10)
    for _ in range(5):
        g.update(np.array([10.0, 0.0, 0.0]))
    assert g.update(None) == 0.0
    assert g.update(np.array([1.0, 0.0, 0.0])) == pytest.approx(0.5)   # ||1||^2 / 2


@pytest.mark.parametrize("M", [1, 7, 50])
def test_glr_batch_equals_update(M):
    # Not bit-exact: batch forms the window sums as differences of cumulative sums
    # C[k] - C[k-m], update sums the newest m samples directly; both round differently.
    rng = np.random.default_rng(20 + M)
    mu, A = random_whitening(rng)
    R = residuals_with_gaps(rng)
    g = GLRStatistic(M, mu, A)
    np.testing.assert_allclose(g.batch(R), updates(GLRStatistic(M, mu, A), as_samples(R)),
                               rtol=1e-9, atol=0)


def test_cusum_update_matches_naive_recursion():
    rng = np.random.default_rng(30)
    mu, A = random_whitening(rng)
    R = residuals_with_gaps(rng)
    rows = as_samples(R)
    got = updates(CUSUMStatistic(0.7, mu, A), rows)
    want = naive_cusum(rows, 0.7, mu, A)
    assert np.count_nonzero(want) > len(want) // 2
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def test_cusum_batch_equals_update_to_rounding():
    rng = np.random.default_rng(31)
    mu, A = random_whitening(rng)
    R = residuals_with_gaps(rng)
    np.testing.assert_allclose(CUSUMStatistic(0.4, mu, A).batch(R),
                               updates(CUSUMStatistic(0.4, mu, A), as_samples(R)),
                               rtol=1e-12, atol=1e-12)


def test_cusum_batch_equals_update_exactly():
    # Same recursion, same sample order: nothing forces a rounding difference.
    rng = np.random.default_rng(32)
    mu, A = random_whitening(rng)
    R = residuals_with_gaps(rng)
    np.testing.assert_array_equal(CUSUMStatistic(0.4, mu, A).batch(R),
                                  updates(CUSUMStatistic(0.4, mu, A), as_samples(R)))


def test_norm_error_statistic_batch_update_and_segments():
    rng = np.random.default_rng(40)
    R = residuals_with_gaps(rng)
    R[204:230] = rng.normal(size=(26, 3))
    R[230] = np.nan
    W = 6
    got = updates(NormErrorStatistic(W), as_samples(R))
    np.testing.assert_allclose(NormErrorStatistic(W).batch(R), got, rtol=1e-12, atol=1e-15)
    # The segment after the run of four inactive rows is a fresh norm-error series.
    np.testing.assert_allclose(got[204:230], norm_error_series(R[204:230], W), rtol=1e-12)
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
    g = GLRStatistic(1, mu, np.linalg.inv(L)).batch(R)
    for h in (0.5, 1.5, 3.0, 5.0):
        p = chi2_3_sf(2 * h)
        frac = float(np.mean(g > h))
        assert abs(frac - p) < 4.0 * math.sqrt(p * (1 - p) / n), (h, frac, p)


# ----------------------------------------------------------------------------- 3. loop residual
L6 = 6


def tip_sample(k, tip, u=(0.0, 0.0)):
    return Sample(k, np.zeros(3), tip=np.asarray(tip, dtype=float),
                  u=None if u is None else np.asarray(u, dtype=float))


def periodic(rng, L=L6):
    return rng.normal(size=(L, 3))


def test_loop_residual_is_b_minus_b_one_loop_earlier():
    rng = np.random.default_rng(60)
    B = rng.normal(size=(5 * L6, 3))               # not periodic at all
    lr = LoopResidual("tip", L6, warmup=0, reference_delay=0)
    for k in range(len(B)):
        r, why = lr.update(tip_sample(k, B[k]))
        if k < L6:
            assert r is None and why.startswith("waiting for one full loop")
        else:
            np.testing.assert_array_equal(r, B[k] - B[k - L6])
            assert why == ""


def test_loop_residual_periodic_signal_gives_exactly_zero():
    rng = np.random.default_rng(61)
    P = periodic(rng)
    U = rng.integers(-19, 20, size=(L6, 2)).astype(float)
    lr = LoopResidual("tip", L6, warmup=0, reference_delay=0)
    out = [lr.update(tip_sample(k, P[k % L6], U[k % L6]))[0] for k in range(4 * L6)]
    assert all(r is None for r in out[:L6])
    assert all(np.array_equal(r, np.zeros(3)) for r in out[L6:])


def test_loop_residual_pauses_for_one_loop_when_the_input_changes():
    rng = np.random.default_rng(62)
    P = periodic(rng)
    UA = np.zeros((L6, 2))
    UB = UA.copy()
    UB[:, 0] += 3.0                      # a different program on every phase
    lr = LoopResidual("tip", L6, input_tolerance=0.5, warmup=0, reference_delay=0)
    k = 0
    for _ in range(2):
        for p in range(L6):
            lr.update(tip_sample(k, P[p], UA[p]))
            k += 1
    for p in range(L6):                  # first loop of program B: paused
        r, why = lr.update(tip_sample(k, P[p], UB[p]))
        assert r is None and why.startswith("input differs from one loop earlier"), why
        k += 1
    for p in range(L6):                  # second loop of B: compared with the first
        r, why = lr.update(tip_sample(k, P[p] + 1.0, UB[p]))
        np.testing.assert_allclose(r, np.ones(3), rtol=0, atol=1e-12)
        k += 1


def test_loop_residual_input_within_tolerance_does_not_pause():
    lr = LoopResidual("tip", 2, input_tolerance=0.5, warmup=0, reference_delay=0)
    lr.update(tip_sample(0, [0, 0, 0], [1.0, 1.0]))
    lr.update(tip_sample(1, [0, 0, 0], [1.0, 1.0]))
    r, _ = lr.update(tip_sample(2, [1, 0, 0], [1.5, 0.5]))     # |du| = 0.5: same program
    np.testing.assert_array_equal(r, [1.0, 0.0, 0.0])
    r, why = lr.update(tip_sample(3, [1, 0, 0], [1.0, 1.6]))    # |du| = 0.6: different
    assert r is None and "input differs" in why


def test_frozen_loop_residual_keeps_the_old_reference():
    rng = np.random.default_rng(63)
    P = periodic(rng)
    shift = np.array([0.5, -0.25, 1.0])
    onset = 2 * L6 + 2
    frozen = LoopResidual("tip", L6, warmup=0, reference_delay=0)
    free = LoopResidual("tip", L6, warmup=0, reference_delay=0)
    for k in range(6 * L6):
        tip = P[k % L6] + (shift if k >= onset else 0.0)
        if k == 2 * L6:
            frozen.frozen = True
        rf, _ = frozen.update(tip_sample(k, tip))
        rn, _ = free.update(tip_sample(k, tip))
        if L6 <= k < onset:
            np.testing.assert_array_equal(rf, np.zeros(3))
        elif k >= onset:
            np.testing.assert_allclose(rf, shift, atol=1e-12)      # every following loop
            if k < onset + L6:
                np.testing.assert_allclose(rn, shift, atol=1e-12)
            else:
                np.testing.assert_allclose(rn, 0.0, atol=1e-12)    # became the reference


def test_loop_residual_gap_in_steps_uses_the_stored_phase():
    rng = np.random.default_rng(64)
    B = rng.normal(size=(L6, 3))
    lr = LoopResidual("tip", L6, warmup=0, reference_delay=0)
    for k in range(L6):
        lr.update(tip_sample(k, B[k]))
    tip = np.array([1.0, 2.0, 3.0])
    r, _ = lr.update(tip_sample(2 * L6 + 3, tip))       # skipped a loop and a half
    np.testing.assert_array_equal(r, tip - B[3])


def test_loop_residual_steps_going_backwards_start_a_new_run():
    rng = np.random.default_rng(65)
    B = rng.normal(size=(2 * L6, 3))
    lr = LoopResidual("tip", L6, warmup=0, reference_delay=0)
    for k in range(2 * L6):
        lr.update(tip_sample(k, B[k]))
    lr.frozen = True
    for k in range(L6):                                  # a new run from step 0
        r, why = lr.update(tip_sample(k, B[k]))
        assert r is None and why.startswith("waiting"), (k, why)
    r, _ = lr.update(tip_sample(L6, np.zeros(3)))
    np.testing.assert_array_equal(r, -B[0])


def test_loop_residual_bases_and_missing_values():
    # tip base with u None: u counts as (0, 0), so it compares with a stored u of 0.
    lr = LoopResidual("tip", 2, warmup=0, reference_delay=0)
    lr.update(tip_sample(0, [1, 1, 1], None))
    lr.update(tip_sample(1, [2, 2, 2], None))
    r, _ = lr.update(tip_sample(2, [1.5, 1, 1], None))
    np.testing.assert_array_equal(r, [0.5, 0, 0])
    r, why = lr.update(Sample(3, np.zeros(3)))               # no tip
    assert r is None and "no tip" in why
    # one_step base: an invalid prediction is inactive and is not stored
    lo = LoopResidual("one_step", 2, warmup=0, reference_delay=0)
    r, why = lo.update(Sample(0, np.zeros(3), np.ones(3), False))
    assert r is None and "one-step" in why
    lo.update(Sample(1, np.zeros(3), np.ones(3), True))
    r, why = lo.update(Sample(2, np.zeros(3), np.ones(3), True))
    assert r is None and why.startswith("waiting")           # phase 0 was never stored
    r, _ = lo.update(Sample(3, np.zeros(3), 3 * np.ones(3), True))
    np.testing.assert_array_equal(r, 2 * np.ones(3))
    # estimate base takes the Eq. 6 error
    le = LoopResidual("estimate", 2, warmup=0, reference_delay=0)
    le.update(Sample(0, np.array([1.0, 0, 0])))
    le.update(Sample(1, np.array([0.0, 0, 0])))
    r, _ = le.update(Sample(2, np.array([4.0, 0, 0])))
    np.testing.assert_array_equal(r, [3.0, 0, 0])


def test_direct_residuals_and_residual_series():
    err = np.arange(12.0).reshape(4, 3)
    one = -err
    valid = np.array([False, True, True, True])
    S = samples_of(np.arange(4), err, one, valid)
    assert DirectResidual("one_step").update(S[0])[0] is None
    np.testing.assert_array_equal(DirectResidual("one_step").update(S[2])[0], one[2])
    np.testing.assert_array_equal(DirectResidual("estimate").update(S[0])[0], err[0])
    R = residual_series(ResidualSpec("one_step"), S)
    assert np.isnan(R[0]).all()
    np.testing.assert_array_equal(R[1:], one[1:])
    R = residual_series(ResidualSpec("loop", base="estimate", loop_length=2, warmup=0), S)
    assert np.isnan(R[:2]).all()
    np.testing.assert_array_equal(R[2:], err[2:] - err[:2])


def test_pipeline_reports_why_it_is_inactive():
    pipe = Pipeline.of(ResidualSpec("loop", base="tip", loop_length=2, warmup=0),
                       StatisticSpec("glr", window=3))
    pipe.update(tip_sample(0, [0, 0, 0]))
    assert not pipe.active and pipe.inactive_reason.startswith("waiting")
    assert pipe.value == 0.0
    pipe.update(tip_sample(1, [0, 0, 0]))
    v = pipe.update(tip_sample(2, [2, 0, 0]))
    assert pipe.active and v == pytest.approx(2.0)           # ||2||^2 / 2


# ----------------------------------------------------------------------------- 4. detector
L = 20          # loop length of the synthetic program
M = 5           # GLR window
H = 2.0         # threshold (whitened units, identity whitening)
C = 10          # clear_samples of the fast profile
NOISE = 0.02    # residual noise (the loop difference has sigma ~0.03 << 1)


def fast_thresholds(clear=C, **ood):
    profiles = {
        "default": Profile("default", [1.0, 1.0, 1.0]),
        "fast": Profile("fast", H, residual=ResidualSpec("loop", base="one_step",
                                                         loop_length=L, warmup=0),
                        statistic=StatisticSpec("glr", window=M), clear_samples=clear),
    }
    return Thresholds(profiles, window=10, **ood)


def synthetic_run(rng, n, shift, onset, end):
    """Periodic one-step residuals (a model error that repeats every loop) + noise, with
    ``shift`` added on [onset, end); Eq. 6 errors zero, so the default never fires."""
    P = rng.normal(size=(L, 3))
    k = np.arange(n)
    one = P[k % L] + NOISE * rng.normal(size=(n, 3))
    one[onset:end] += shift
    return one


def feed(det, one, valid=None, start=0, in_domain=None, domain_mass=None):
    events = []
    for k in range(len(one)):
        out = det.update(start + k, np.zeros(3),
                         True if in_domain is None else bool(in_domain[k]),
                         one_step=one[k], one_step_valid=True if valid is None
                         else bool(valid[k]), u=np.zeros(2),
                         domain_mass=None if domain_mass is None else domain_mass[k])
        events += [(e.kind, e.profile, e.step) for e in out.events]
    return events


def detect_step_bounds(shift):
    """Noise-free: g after m faulty samples = m |s|^2 / 2; first m with that > H."""
    m = int(math.floor(2 * H / float(shift @ shift))) + 1
    return m - 1            # detection m - 1 samples after the onset


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fast_profile_detects_a_step_fault_right_after_onset(seed):
    rng = np.random.default_rng(100 + seed)
    onset = 2 * L + int(rng.integers(L))
    d = rng.normal(size=3)
    shift = 1.5 * d / np.linalg.norm(d)                # |s|^2 / 2 = 1.125 < H < |s|^2
    one = synthetic_run(rng, onset + 3 * L, shift, onset, onset + 3 * L)
    det = FaultDetector(fast_thresholds())
    ev = feed(det, one)
    assert ev[0][:2] == ("DETECTED", "fast")
    lag = detect_step_bounds(shift)
    assert lag == 1
    assert onset + lag - 1 <= ev[0][2] <= onset + lag + 1
    # persisting fault: stays in FAULT for three loops (the frozen reference)
    assert ev == [("DETECTED", "fast", ev[0][2])]
    assert det.in_fault("fast")


def test_without_freezing_the_shift_becomes_the_reference_after_a_loop():
    # The reason the detector freezes the loop while in FAULT: a free LoopResidual
    # compares the persisting fault with itself after one loop and goes back to ~0.
    rng = np.random.default_rng(110)
    onset = 2 * L + 7
    shift = np.array([1.5, 0.0, 0.0])
    one = synthetic_run(rng, onset + 3 * L, shift, onset, onset + 3 * L)
    R = residual_series(ResidualSpec("loop", base="one_step", loop_length=L, warmup=0,
                                     reference_delay=0),
                        samples_of(np.arange(len(one)), np.zeros_like(one), one,
                                   np.ones(len(one), bool)))
    np.testing.assert_allclose(R[onset:onset + L], np.tile(shift, (L, 1)), atol=0.2)
    assert np.max(np.abs(R[onset + L:])) < 0.2
    g = GLRStatistic(M).batch(R)
    assert g[onset + 1] > H and np.all(g[onset + L + M:] < H)


def test_fast_profile_clears_only_after_clear_samples_active_samples():
    rng = np.random.default_rng(120)
    onset = 2 * L + 5
    end = onset + 2 * L + 3            # the fault's first phases come back at end + L - 3
    shift = np.array([0.0, 1.5, 0.0])  # detected one sample after the onset
    n = end + L - 4                    # stop before they do (see the xfail test below)
    one = synthetic_run(rng, n, shift, onset, end)
    valid = np.ones(n, bool)
    # The GLR window still holds faulty samples for up to 2 samples after `end` (with
    # |s| = 1.5, M = 5); one inactive sample after that restarts the clear count.
    pause = end + 2
    valid[pause] = False
    det = FaultDetector(fast_thresholds(clear=5), clear_samples=50)   # the profile's C wins
    ev = feed(det, one, valid)
    assert [e[0] for e in ev] == ["DETECTED", "CLEARED"], ev
    assert onset <= ev[0][2] <= onset + 2
    assert ev[1][2] == pause + 5, (pause, ev)    # 5 active healthy samples after the pause


@pytest.mark.parametrize("clear", [C, 2 * L])
def test_fault_removed_gives_one_detected_and_one_cleared(clear):
    rng = np.random.default_rng(130)
    onset, end = 2 * L + 5, 2 * L + 5 + 2 * L
    shift = np.array([3.0, 0.0, 0.0])       # detected on the onset sample itself
    one = synthetic_run(rng, end + 5 * L, shift, onset, end)
    ev = feed(FaultDetector(fast_thresholds(clear=clear)), one)
    assert [e[0] for e in ev] == ["DETECTED", "CLEARED"], ev
    assert ev[0][2] == onset
    assert end + clear - 1 <= ev[1][2] <= end + clear - 1 + M, ev


def test_new_run_while_in_fault_can_clear():
    rng = np.random.default_rng(135)
    one = synthetic_run(rng, 3 * L, np.array([3.0, 0, 0]), 2 * L + 4, 3 * L)
    det = FaultDetector(fast_thresholds())
    ev = feed(det, one)
    assert ev == [("DETECTED", "fast", 2 * L + 4)]
    healthy = synthetic_run(rng, 4 * L, np.zeros(3), 0, 0)
    ev = feed(det, healthy)                  # steps restart at 0: a new run
    assert [e[0] for e in ev] == ["CLEARED"], ev
    assert ev[0][2] <= L + C                 # after one loop of it + C active samples


def test_run_detector_gives_the_events_of_a_manual_loop():
    rng = np.random.default_rng(140)
    onset, end = 2 * L + 11, 2 * L + 11 + L
    one = synthetic_run(rng, end + L, np.array([0, 0, -2.0]), onset, end)
    n = len(one)
    valid = np.ones(n, bool)
    valid[[0, 70]] = False
    errs = 1e-4 * rng.normal(size=(n, 3))
    det = FaultDetector(fast_thresholds(), clear_samples=7)
    manual, stats = [], []
    for k in range(n):
        out = det.update(k, errs[k], True, one_step=one[k], one_step_valid=bool(valid[k]),
                         u=np.zeros(2))
        manual += out.events
        stats.append(0.0 if "fast" in out.inactive else out.statistics["fast"])
    got_stats = {}
    norm, events = run_detector(fast_thresholds(), errs, clear_samples=7, one_step=one,
                                one_step_valid=valid, u=np.zeros((n, 2)),
                                statistics=got_stats)
    key = [(e.kind, e.profile, e.step, e.first_exceeded_step, e.statistic) for e in manual]
    assert key and key == [(e.kind, e.profile, e.step, e.first_exceeded_step, e.statistic)
                           for e in events]
    np.testing.assert_array_equal(got_stats["fast"], stats)
    np.testing.assert_allclose(norm, norm_error_series(errs, 10), atol=1e-15)


def ood_events(det, mass, in_domain=None):
    ev = []
    for k, m in enumerate(mass):
        out = det.update(k, np.zeros(3), True if in_domain is None else bool(in_domain[k]),
                         domain_mass=m)
        ev += [(e.kind, e.profile, e.step) for e in out.events if e.profile == OUT_OF_DOMAIN]
    return ev


def test_out_of_domain_level_one_episode_one_detected():
    level, N, CL = 0.4, 3, 8
    th = fast_thresholds(out_of_domain_samples=N, out_of_domain_clear_samples=CL,
                         out_of_domain_level=level)
    mass = [1.0] * 10 + [0.3] * 4                 # dip: DETECTED at the 3rd sample (12)
    mass += [0.45, 0.3] * 6 + [0.4, 0.39] * 3     # oscillates around the level
    back = len(mass)
    mass += [0.4] + [0.9] * 12                     # exactly the level counts as in domain
    det = FaultDetector(th, clear_samples=50)      # the monitor's C is not used for OOD
    ev = ood_events(det, mass)
    assert ev == [("DETECTED", OUT_OF_DOMAIN, 12), ("CLEARED", OUT_OF_DOMAIN, back + CL - 1)]


def test_out_of_domain_level_overrides_the_flag_and_falls_back_without_mass():
    th = fast_thresholds(out_of_domain_samples=2, out_of_domain_clear_samples=3,
                         out_of_domain_level=0.5)
    # mass high, flag False: in domain (the level decides)
    assert ood_events(FaultDetector(th), [0.9] * 5, in_domain=[False] * 5) == []
    # no mass: the flag decides
    ev = ood_events(FaultDetector(th), [None] * 6, in_domain=[False, False, True, True,
                                                                True, True])
    assert ev == [("DETECTED", OUT_OF_DOMAIN, 1), ("CLEARED", OUT_OF_DOMAIN, 4)]


def test_out_of_domain_without_level_uses_the_in_domain_flag():
    th = fast_thresholds(out_of_domain_samples=3)
    assert th.out_of_domain_level is None
    # a mass of 0 means nothing without a level
    assert ood_events(FaultDetector(th, clear_samples=2), [0.0] * 10) == []
    dom = [True, False, False, False, True, True, True]
    ev = ood_events(FaultDetector(th, clear_samples=2), [1.0] * 7, in_domain=dom)
    assert ev == [("DETECTED", OUT_OF_DOMAIN, 3), ("CLEARED", OUT_OF_DOMAIN, 5)]


Z3 = np.zeros(3)


def test_warmup_samples_are_never_a_reference():
    """The first `warmup` samples of a run (the start from rest) are not stored: the phases
    they cover wait one more loop; later phases are referenced after one loop."""
    lr = LoopResidual("tip", 6, warmup=4, reference_delay=0)
    tip = np.arange(30, dtype=float)[:, None] * np.ones(3)
    got = [lr.update(Sample(k, Z3, tip=tip[k]))[0] for k in range(30)]
    assert all(g is None for g in got[:10])           # phases 0-3: stored only from step 6
    assert [k for k in range(6, 12) if got[k] is not None] == [10, 11]
    assert all(g is not None and np.allclose(g, 6.0) for g in got[12:])


def test_reference_delay_and_freezing_drop_the_samples_around_a_detection():
    """A value becomes the reference only `reference_delay` samples after it arrived; if the
    residual is frozen meanwhile it never does (bug B of the first review: the detection
    sample used to become the healthy reference)."""
    L, D = 8, 3
    lr = LoopResidual("tip", L, warmup=0, reference_delay=D)
    base = np.zeros(3)
    for k in range(2 * L):                          # two healthy loops: reference = 0
        lr.update(Sample(k, Z3, tip=base))
    spike = np.array([5.0, 0, 0])
    for k in range(2 * L, 2 * L + 2):               # two faulty samples, then frozen
        lr.update(Sample(k, Z3, tip=spike))
    lr.frozen = True
    for k in range(2 * L + 2, 3 * L):
        lr.update(Sample(k, Z3, tip=base))
    lr.frozen = False
    r, _ = lr.update(Sample(3 * L, Z3, tip=base))   # phase of the first faulty sample
    np.testing.assert_array_equal(r, base)          # its reference is still the healthy 0
    free = LoopResidual("tip", L, warmup=0, reference_delay=0)
    for k in range(2 * L):
        free.update(Sample(k, Z3, tip=base))
    free.update(Sample(2 * L, Z3, tip=spike))
    free.frozen = True                              # frozen one sample too late: stored
    for k in range(2 * L + 1, 3 * L):
        free.update(Sample(k, Z3, tip=base))
    r, _ = free.update(Sample(3 * L, Z3, tip=base))
    np.testing.assert_array_equal(r, -spike)
