"""Calibration: default threshold, FD time, fault profiles, Table I formatting."""

import numpy as np
import pytest

import itertools

from str_fault_monitor.core.calibration import (PAPER_TABLE_I, all_rule_lower_bound,
                                           analyze_fault_trials, calibrate_default,
                                           calibrate_fault_profile, detection_time,
                                           first_detection_step, format_table_i,
                                           margin_achieved, pareto_max, table_i_rows)
from str_fault_monitor.core.detector import FaultDetector
from str_fault_monitor.core.norm_error import norm_error_series
from str_fault_monitor.core.thresholds import Profile, Thresholds


# ----------------------------------------------------------------------------- default
def test_calibrate_default_max_times_margin():
    W = 10
    rng = np.random.default_rng(1)
    runs = [norm_error_series(rng.normal(scale=s, size=(200, 3)), W) for s in (1e-3, 2e-3)]
    thr, rep = calibrate_default(runs, window=W, margin=0.3)
    H = np.max([r[W - 1:].max(axis=0) for r in runs], axis=0)
    np.testing.assert_allclose(rep.healthy_max, H)
    np.testing.assert_allclose(thr, 1.3 * H)
    np.testing.assert_allclose(rep.margin_achieved, 0.3)
    assert rep.n_runs == 2 and rep.skip == W - 1
    assert rep.n_samples_used == 2 * (200 - (W - 1))
    for a in range(3):                                   # argmax points at H
        assert runs[rep.argmax_run[a]][rep.argmax_sample[a], a] == H[a]
    assert isinstance(rep.as_dict()["threshold_m"], list)


def test_initial_rise_never_holds_the_max():
    # Norm error from our definition rises during the first window, so skip=0
    # and the default skip=window-1 give the same threshold.
    W = 20
    rng = np.random.default_rng(2)
    run = norm_error_series(rng.normal(size=(100, 3)), W)
    t0, _ = calibrate_default([run], window=W, skip=0)
    t1, _ = calibrate_default([run], window=W)
    np.testing.assert_array_equal(t0, t1)


def test_skip_excludes_samples():
    run = np.full((50, 3), 1.0)
    run[30] = [5.0, 1.0, 1.0]                            # spike in a skipped region
    thr, rep = calibrate_default([run], window=5, margin=0.0, skip=40)
    np.testing.assert_allclose(thr, [1.0, 1.0, 1.0])
    thr, _ = calibrate_default([run], window=5, margin=0.0)
    np.testing.assert_allclose(thr, [5.0, 1.0, 1.0])


def test_single_array_is_one_run():
    thr, rep = calibrate_default(np.ones((10, 3)), window=3, margin=0.5)
    np.testing.assert_allclose(thr, 1.5)
    assert rep.n_runs == 1


def test_default_threshold_does_not_alarm_on_its_own_data():
    W = 10
    rng = np.random.default_rng(3)
    errs = [rng.normal(scale=1e-3, size=(300, 3)) for _ in range(3)]
    thr, _ = calibrate_default([norm_error_series(e, W) for e in errs], window=W)
    th = Thresholds({"default": Profile("default", thr)}, window=W)
    for e in errs:
        assert FaultDetector(th).run(e).events == []


def test_margin_achieved_for_rounded_threshold():
    runs = [np.full((10, 3), 2.0)]
    np.testing.assert_allclose(margin_achieved([3.0, 2.0, 1.0], runs, window=2),
                               [0.5, 0.0, -0.5])


@pytest.mark.parametrize("kwargs, match", [
    (dict(margin=-0.1), "margin"),
    (dict(window=0), "window"),
    (dict(skip=-1), "skip"),
    (dict(skip=100), "none after skip"),
])
def test_calibrate_default_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        calibrate_default([np.ones((20, 3))], **{"window": 5, **kwargs})


def test_calibrate_default_errors_data():
    with pytest.raises(ValueError, match="at least one"):
        calibrate_default([], window=5)
    with pytest.raises(ValueError, match="shape"):
        calibrate_default([np.ones((20, 2))], window=5)
    z = np.ones((20, 3))
    z[:, 1] = 0
    with pytest.raises(ValueError, match="axis y"):
        calibrate_default([z], window=5)


# ----------------------------------------------------------------------------- FD time
def ramp():
    """x, y, z ramps starting at step 10 with slopes 3, 2, 1 (units / step)."""
    k = np.arange(40, dtype=float)
    r = np.clip(k - 10, 0, None)
    return np.stack([3 * r, 2 * r, 1 * r], axis=1)


def test_detection_time_any_all_on_ramp():
    norm, thr, ts = ramp(), np.array([6.0, 6.0, 6.0]), 0.01
    # Rule holds when value > 6: x at r=3 (k=13), y at r=4 (k=14), z at r=7 (k=17).
    assert first_detection_step(norm, thr, 10, "any") == 13
    assert first_detection_step(norm, thr, 10, "all") == 17
    assert detection_time(norm, thr, 10, ts, "any") == pytest.approx(0.03)
    assert detection_time(norm, thr, 10, ts, "all") == pytest.approx(0.07)
    assert detection_time(norm, thr, 10, ts) == pytest.approx(0.07)   # default: paper's 'all'
    # Onset later than the crossing: counts from the first sample >= onset.
    assert detection_time(norm, thr, 20, ts, "all") == 0.0


def test_detection_time_never():
    assert detection_time(ramp(), [1e3, 1.0, 1.0], 0, 0.01, "all") is None
    assert detection_time(ramp(), [1e3, 1e3, 1e3], 0, 0.01, "any") is None


@pytest.mark.parametrize("args, match", [
    ((5, 0.01, "most"), "rule"),
    ((40, 0.01, "any"), "onset_step"),
    ((-1, 0.01, "any"), "onset_step"),
    ((5, 0.0, "any"), "ts"),
])
def test_detection_time_errors(args, match):
    with pytest.raises(ValueError, match=match):
        detection_time(ramp(), [1.0, 1.0, 1.0], *args)
    with pytest.raises(ValueError, match="threshold"):
        detection_time(ramp(), [1.0, 0.0, 1.0], 5, 0.01)


# ----------------------------------------------------------------------------- fault profile
def fault_trial(onset, slope, n=120, base=1.0, top=None):
    """Flat norm `base` until onset, then linear growth `slope` per step (per axis)."""
    k = np.arange(n, dtype=float)
    s = base + np.clip(k - onset, 0, None)[:, None] * np.asarray(slope, float)
    if top is not None:
        s = np.minimum(s, top)
    return s


def test_fault_profile_formula():
    W = 20
    trials = [fault_trial(50, [0.1, 0.2, 0.3]), fault_trial(60, [0.2, 0.2, 0.2])]
    onsets = [50, 60]
    healthy = np.array([1.6, 1.2, 1.2])
    rep = analyze_fault_trials(trials, onsets, healthy, ts=0.01, name="weight", window=W,
                               fraction=0.25)
    # base = 1; peak = 1 + slope * (W - 1); candidate = 1 + 0.25 * slope * 19
    cand = 1 + 0.25 * 19 * np.array([[0.1, 0.2, 0.3], [0.2, 0.2, 0.2]])
    np.testing.assert_allclose(rep.base, 1.0)
    np.testing.assert_allclose(rep.candidate, cand)
    expected = np.maximum(healthy, cand.min(axis=0))
    np.testing.assert_allclose(rep.profile.threshold, expected)
    assert rep.clamped_axes == ["x"]                     # min candidate x = 1.475 < 1.6
    assert rep.profile.name == "weight" and rep.profile.rule == "all"
    # FD time per trial with the final threshold, profile keeps the max.
    times = [detection_time(t, expected, o, 0.01, "all") for t, o in zip(trials, onsets)]
    assert rep.detection_times == times and None not in times
    assert rep.profile.detection_time_s == max(times)
    p = calibrate_fault_profile(trials, onsets, healthy, 0.01, name="weight", window=W)
    np.testing.assert_allclose(p.threshold, expected)
    assert p.detection_time_s == max(times)


def test_fault_profile_never_below_default_and_no_false_alarm():
    healthy = np.array([5.0, 5.0, 5.0])
    trials = [fault_trial(30, [0.01, 0.01, 0.01], n=80)]  # tiny rise, far below default
    rep = analyze_fault_trials(trials, [30], healthy, 0.01, window=20)
    np.testing.assert_allclose(rep.profile.threshold, healthy)
    assert rep.clamped_axes == ["x", "y", "z"]
    assert rep.undetected_trials == [0] and rep.profile.detection_time_s is None
    # A healthy series under the default threshold never triggers the profile.
    quiet = np.full((50, 3), 4.9)
    assert first_detection_step(quiet, rep.profile.threshold, 0, "all") is None


def test_fault_profile_accepts_default_profile_object():
    d = Profile("default", [0.5, 0.5, 0.5])
    p = calibrate_fault_profile([fault_trial(10, [1, 1, 1], n=40)], [10], d, 0.1,
                                name="tie", window=10, rule="any")
    assert p.rule == "any" and np.all(p.threshold >= 0.5)


@pytest.mark.parametrize("kwargs, match", [
    (dict(fraction=0.0), "fraction"),
    (dict(fraction=1.0), "fraction"),
    (dict(rule="some"), "rule"),
    (dict(onsets=[10, 20]), "onsets"),
    (dict(onsets=[100]), "onset"),
    (dict(ts=-1.0), "ts"),
    (dict(healthy_threshold=[1, 1]), "healthy_threshold"),
])
def test_fault_profile_errors(kwargs, match):
    args = dict(fault_norm_series=[fault_trial(10, [1, 1, 1], n=40)], onsets=[10],
                healthy_threshold=[1.0, 1.0, 1.0], ts=0.01)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        calibrate_fault_profile(**args)


# ----------------------------------------------------------------------------- Table I
def test_paper_table_values():
    assert PAPER_TABLE_I["weight"] == (1.19, 1.52, 1.85, 1.20)
    assert PAPER_TABLE_I["tie"] == (0.72, 0.88, 0.96, 0.84)
    assert PAPER_TABLE_I["band"] == (0.59, 0.69, 0.92, 0.96)
    assert PAPER_TABLE_I["motor"] == (0.73, 0.71, 0.83, 1.08)


def test_table_rows_and_text():
    profiles = {
        "default": Profile("default", [0.0005, 0.0006, 0.0007]),
        "weight": Profile("weight", [0.00121, 0.0015, 0.0019], rule="all",
                          detection_time_s=1.234),
        "motor_shutdown": Profile("motor_shutdown", [0.0007, 0.0007, 0.0008], rule="all"),
        "custom": Profile("custom", [0.001, 0.001, 0.001]),
    }
    rows = table_i_rows(profiles)
    assert [r["fault"] for r in rows] == ["weight", "tie", "band", "motor", "custom"]
    assert rows[0]["ours_mm"] == pytest.approx([1.21, 1.5, 1.9])
    assert rows[1]["ours_mm"] is None and rows[1]["paper_fd_s"] == 0.84
    assert rows[3]["ours_mm"] == pytest.approx([0.7, 0.7, 0.8])   # alias motor_shutdown
    text = format_table_i(profiles)
    lines = text.splitlines()
    weight = next(line for line in lines if line.startswith("Weight hanging"))
    assert "1.21" in weight and "1.23" in weight and "1.19" in weight and "1.85" in weight
    cable = next(line for line in lines if line.startswith("Cable tie"))
    assert cable.split("|")[1].split() == ["-", "-", "-", "-"]
    assert any(line.startswith("default") for line in lines)


# ----------------------------------------------------------------------------- all-rule bound
def brute_pareto(p):
    p = np.unique(np.asarray(p, dtype=float), axis=0)
    dom = [any(np.all(q >= x) and np.any(q > x) for q in p) for x in p]
    return p[~np.asarray(dom, dtype=bool)]


def test_pareto_max_hand_made_and_against_brute_force():
    p = np.array([[1, 1, 1], [2, 0, 0], [1, 1, 1], [0.5, 0.5, 0.5], [0, 0, 3], [1, 1, 0]])
    got = pareto_max(p)
    np.testing.assert_array_equal(np.sort(got, axis=0), np.sort(
        np.array([[1, 1, 1], [2, 0, 0], [0, 0, 3]], dtype=float), axis=0))
    rng = np.random.default_rng(3)
    for _ in range(20):
        pts = rng.integers(0, 5, size=(60, 3)).astype(float)     # many ties and duplicates
        a, b = pareto_max(pts), brute_pareto(pts)
        assert {tuple(r) for r in a} == {tuple(r) for r in b}


def test_bound_hand_made():
    W = 10
    healthy = [np.ones((40, 3))]                         # every axis at 1.0 after the window
    trial = np.full((60, 3), 0.5)
    trial[30:, 0] = 0.5 + 0.1 * np.arange(30)            # only x rises, from the onset 30
    r = all_rule_lower_bound([trial], [30], healthy, ts=0.1, window=W)
    # x must exceed 1.0 (y, z may sit below the healthy level): first at 30 + 6 (x = 1.1)
    assert r.delay_samples == 6 and r.delay_s == pytest.approx(0.6)
    np.testing.assert_allclose(r.threshold, [1.1, 0.5, 0.5])
    assert first_detection_step(trial, r.threshold - 1e-9, 30, "all") == 36
    assert r.healthy_points == 1
    # No rise at all -> never within the horizon.
    flat = all_rule_lower_bound([np.full((60, 3), 0.5)], [30], healthy, 0.1, window=W,
                                horizon=20)
    assert flat.delay_s is None and flat.threshold is None


def test_bound_matches_a_brute_force_threshold_search():
    rng = np.random.default_rng(7)
    W, o, n = 5, 10, 22
    found = 0
    for _ in range(4):
        healthy = [rng.uniform(0.5, 1.0, (20, 3)) for _ in range(2)]
        trials = [np.vstack([rng.uniform(0.5, 1.0, (o, 3)),
                             rng.uniform(0.5, 1.0, (n - o, 3))
                             + np.outer(np.arange(n - o), rng.uniform(0.0, 0.06, 3))])
                  for _ in range(2)]
        r = all_rule_lower_bound(trials, [o, o], healthy, 1.0, window=W, horizon=n - o - 1)
        # Independent search: thresholds just below values taken by the trials after onset.
        H = np.concatenate([h[W - 1:] for h in healthy])
        vals = [np.unique(np.concatenate([t[o:, a] for t in trials])) - 1e-9 for a in range(3)]
        best = None
        for T in itertools.product(*vals):
            T = np.array(T)
            if np.any(np.all(H > T, axis=1)):             # false alarm on a healthy sample
                continue
            times = [detection_time(t, T, o, 1.0, "all") for t in trials]
            if None not in times:
                best = max(times) if best is None else min(best, max(times))
        assert r.delay_s == best
        found += best is not None and best > 0
    assert found >= 2                                     # non-trivial cases were compared


def test_calibrated_thresholds_are_never_faster_than_the_bound():
    rng = np.random.default_rng(11)
    W, o = 8, 30
    healthy = [rng.uniform(0.8, 1.0, (60, 3)) for _ in range(3)]
    trials = []
    for _ in range(3):
        t = rng.uniform(0.8, 1.0, (80, 3))
        t[o:] += np.outer(np.arange(50), rng.uniform(0.005, 0.05, 3))
        trials.append(t)
    r = all_rule_lower_bound(trials, [o] * 3, healthy, 0.1, window=W)
    for margin in (0.0, 0.1, 0.3):
        thr, _ = calibrate_default(healthy, window=W, margin=margin)
        fd = max(detection_time(t, thr, o, 0.1, "all") for t in trials)
        assert fd >= r.delay_s


@pytest.mark.parametrize("kwargs, match", [
    (dict(fault_norm_series=[]), "at least one fault trial"),
    (dict(onsets=[1, 2]), "onsets"),
    (dict(onsets=[50]), "onset"),
    (dict(horizon=-1), "horizon"),
    (dict(ts=0.0), "ts"),
    (dict(healthy_norm_series=[np.ones((5, 3))]), "none after skip"),
])
def test_bound_errors(kwargs, match):
    args = dict(fault_norm_series=[np.ones((40, 3))], onsets=[10],
                healthy_norm_series=[np.ones((40, 3))], ts=0.1, window=10)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        all_rule_lower_bound(**args)
