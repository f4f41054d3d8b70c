"""Fault detector (detector.py): the state machines on hand-made sequences, sequential
profiles on synthetic loops, and the equality of its two faces (update per sample, run
per run) on the committed corpus and on random streams.

Most norm-error tests use window=1, so the norm error equals |e| and sequences can be
written directly in threshold units.
"""

import copy
import math
import pathlib

import numpy as np
import pytest

from str_fault_monitor.core.detector import (CLEARED, DETECTED, ERROR, OK, WARN, Chain,
                                             DetectionEvent, FaultDetector)
from str_fault_monitor.core.machine import StateMachine
from str_fault_monitor.core.norm_error import norm_error_series
from str_fault_monitor.core.residuals import ResidualSpec, RunInputs, residual_series
from str_fault_monitor.core.statistics import StatisticSpec
from str_fault_monitor.core.thresholds import (OUT_OF_DOMAIN, Profile, Thresholds,
                                               thresholds_from_dict, thresholds_to_dict)

BAGS = pathlib.Path(__file__).resolve().parents[2] / 'bags'
ALL_BAGS = sorted(p for p in BAGS.iterdir() if (p / 'metadata.yaml').exists())


def make_thresholds(window=1, ood=3, **extra):
    profiles = {"default": Profile("default", [1.0, 1.0, 1.0], rule="any")}
    for name, (thr, rule) in extra.items():
        profiles[name] = Profile(name, thr, rule=rule)
    return Thresholds(profiles, window=window, out_of_domain_samples=ood)


def feed(det, rows, in_domain=None, start=0):
    """Feed rows; return list of (step, kind, profile) for all events."""
    got = []
    for i, r in enumerate(rows):
        dom = True if in_domain is None else in_domain[i]
        out = det.update(start + i, np.asarray(r, dtype=float), dom)
        got += [(e.step, e.kind, e.profile) for e in out.events]
    return got


Z = [0.0, 0.0, 0.0]
X = [2.0, 0.0, 0.0]       # only x above 1
XYZ = [2.0, 2.0, 2.0]     # all above 1


def test_event_codes_match_message():
    assert (DETECTED, CLEARED) == (1, 2)
    e = DetectionEvent("CLEARED", "default", 0, np.zeros(3), np.ones(3),
                       np.zeros(3, bool), 0)
    assert e.code == CLEARED


def test_rule_any_vs_all():
    det = FaultDetector(make_thresholds(both=([1.0, 1.0, 1.0], "all")))
    out = det.update(0, X, True)
    assert [(e.kind, e.profile) for e in out.events] == [("DETECTED", "default")]
    np.testing.assert_array_equal(out.exceeded["default"], [True, False, False])
    np.testing.assert_array_equal(out.exceeded["both"], [True, False, False])
    assert det.in_fault("default") and not det.in_fault("both")
    out = det.update(1, XYZ, True)
    assert [(e.kind, e.profile) for e in out.events] == [("DETECTED", "both")]
    assert out.active_faults == ["default", "both"]


def test_threshold_is_strict():
    det = FaultDetector(make_thresholds())
    assert det.update(0, [1.0, 1.0, 1.0], True).events == []
    assert det.update(1, [1.0 + 1e-12, 0, 0], True).events[0].kind == "DETECTED"


def test_detected_event_fields():
    det = FaultDetector(make_thresholds())
    det.update(0, Z, True)
    e = det.update(1, [0.5, -3.0, 0.0], True).events[0]
    assert (e.kind, e.code, e.profile, e.step, e.first_exceeded_step) == \
        ("DETECTED", DETECTED, "default", 1, 1)
    np.testing.assert_allclose(e.norm_error, [0.5, 3.0, 0.0])   # absolute values
    np.testing.assert_allclose(e.threshold, [1.0, 1.0, 1.0])
    np.testing.assert_array_equal(e.exceeded, [False, True, False])


def test_first_exceeded_step_all_rule():
    # x exceeds from step 2, y from 4, z from 5 -> 'all' detected at 5, run started at 2.
    det = FaultDetector(make_thresholds(both=([1.0, 1.0, 1.0], "all")))
    rows = [Z, Z, X, X, [2, 2, 0], XYZ]
    det_events = []
    for k, r in enumerate(rows):
        det_events += [e for e in det.update(k, r, True).events if e.profile == "both"]
    assert len(det_events) == 1
    assert det_events[0].step == 5 and det_events[0].first_exceeded_step == 2


def test_first_exceeded_step_run_interrupted():
    # x exceeds at 1, falls back at 2 (run broken), exceeds again from 3.
    det = FaultDetector(make_thresholds(both=([1.0, 1.0, 1.0], "all")))
    rows = [Z, X, Z, X, X, XYZ]
    ev = []
    for k, r in enumerate(rows):
        ev += [e for e in det.update(k, r, True).events if e.profile == "both"]
    assert ev[0].step == 5 and ev[0].first_exceeded_step == 3


def test_hysteresis_clears_after_clear_samples():
    C = 4
    det = FaultDetector(make_thresholds(), clear_samples=C)
    got = feed(det, [X] + [Z] * C)
    assert got == [(0, "DETECTED", "default"), (C, "CLEARED", "default")]
    assert not det.in_fault("default")


def test_short_dip_does_not_clear():
    C = 4
    det = FaultDetector(make_thresholds(), clear_samples=C)
    rows = [X] + [Z] * (C - 1) + [X] + [Z] * (C - 1)
    got = feed(det, rows)
    assert got == [(0, "DETECTED", "default")]          # one fault, never cleared
    assert det.in_fault("default")
    got = feed(det, [Z], start=len(rows))                # C-th consecutive -> clears
    assert got == [(len(rows), "CLEARED", "default")]


def test_cleared_event_carries_fault_first_step():
    det = FaultDetector(make_thresholds(), clear_samples=2)
    det.update(0, Z, True)
    det.update(1, X, True)
    det.update(2, X, True)
    det.update(3, Z, True)
    e = det.update(4, Z, True).events[0]
    assert (e.kind, e.step, e.first_exceeded_step) == ("CLEARED", 4, 1)


def test_redetection_after_clear():
    det = FaultDetector(make_thresholds(), clear_samples=2)
    got = feed(det, [X, Z, Z, X])
    assert got == [(0, "DETECTED", "default"), (2, "CLEARED", "default"),
                   (3, "DETECTED", "default")]


def test_latch_and_reset():
    det = FaultDetector(make_thresholds(), clear_samples=2, latch=True)
    got = feed(det, [X] + [Z] * 20)
    assert got == [(0, "DETECTED", "default")]
    assert det.in_fault("default")
    events = det.reset()
    assert [(e.kind, e.profile, e.step, e.first_exceeded_step) for e in events] == \
        [("CLEARED", "default", 20, 0)]
    assert not det.in_fault("default") and det.active_faults() == []
    assert det.reset() == []                              # nothing left to clear
    # reset keeps the window: a still-exceeding rule is re-detected at once.
    assert feed(det, [X], start=21) == [(21, "DETECTED", "default")]


def test_reset_keeps_window_unless_asked():
    det = FaultDetector(make_thresholds(window=4), latch=True)
    for k in range(4):
        det.update(k, [8.0, 0, 0], True)                  # norm x = 8 > 1
    assert det.in_fault("default")
    det.reset(step=10)
    assert det.samples == 4
    assert det.update(4, Z, True).events[0].kind == "DETECTED"    # window still ~6
    ev = det.reset(reset_window=True)
    assert ev[0].step == 4
    assert det.samples == 0
    np.testing.assert_allclose(det.norm_error, 0.0)
    assert det.update(5, Z, True).events == []


def test_a_break_in_the_steps_starts_a_new_segment():
    """A gap (or a step going backwards) restarts the observations as the estimator
    restarts (window, out-of-domain counter), keeps the fault state, and the paper profile
    cannot clear before its window has filled again."""
    det = FaultDetector(make_thresholds(window=4, ood=3), clear_samples=2)
    got = feed(det, [XYZ] * 4)                                     # steps 0..3: DETECTED
    assert got == [(2, "DETECTED", "default")] and det.segments == 1
    out = det.update(10, Z, False)                                 # gap: new segment
    assert det.segments == 2 and det.samples == 1 and det.in_fault("default")
    np.testing.assert_allclose(out.norm_error, 0.0)
    ev = feed(det, [Z] * 6, start=11)
    # window 4 after the restart at 10: counts for clearing from step 13 on, 2 needed
    assert ev == [(14, "CLEARED", "default")], ev
    # out-of-domain run counter restarts at the break too: 2 + 2 samples never make 3
    det2 = FaultDetector(make_thresholds(window=1, ood=3))
    ev = feed(det2, [Z, Z], in_domain=[False, False]) + \
        feed(det2, [Z, Z], in_domain=[False, False], start=5)
    assert ev == []
    # steps going backwards (a new run) is a break as well
    det3 = FaultDetector(make_thresholds(window=1))
    feed(det3, [Z] * 3, start=100)
    det3.update(0, Z, True)
    assert det3.segments == 2


def test_out_of_domain_detect_and_clear():
    det = FaultDetector(make_thresholds(ood=3), clear_samples=2)
    dom = [True, False, False, True, False, False, False, False, True, True]
    got = feed(det, [Z] * len(dom), dom)
    # run of 2 (steps 1-2) is too short; run starting at 4 reaches 3 at step 6.
    assert got == [(6, "DETECTED", OUT_OF_DOMAIN), (9, "CLEARED", OUT_OF_DOMAIN)]


def test_out_of_domain_event_fields():
    det = FaultDetector(make_thresholds(ood=2))
    det.update(0, Z, True)
    det.update(1, [0.5, 0, 0], False)
    out = det.update(2, [0.5, 0, 0], False)
    (e,) = out.events
    assert (e.profile, e.step, e.first_exceeded_step) == (OUT_OF_DOMAIN, 2, 1)
    np.testing.assert_allclose(e.threshold, [1, 1, 1])       # default profile's
    np.testing.assert_allclose(e.norm_error, [0.5, 0, 0])
    np.testing.assert_array_equal(e.exceeded, [False, False, False])
    # out of domain alone: WARN (the model does not apply), not ERROR
    assert out.level == WARN and out.active_faults == [OUT_OF_DOMAIN]


def test_out_of_domain_error_still_enters_window():
    det = FaultDetector(make_thresholds(window=3, ood=100))
    det.update(0, Z, True)
    out = det.update(1, [6.0, 0, 0], False)
    np.testing.assert_allclose(out.norm_error, [2.0, 0, 0])
    assert [(e.kind, e.profile) for e in out.events] == [("DETECTED", "default")]


def test_out_of_domain_samples_do_not_count_towards_clearing():
    det = FaultDetector(make_thresholds(ood=100), clear_samples=3)
    feed(det, [X])
    # Below threshold but out of domain: never clears ...
    assert feed(det, [Z] * 10, [False] * 10, start=1) == []
    # ... and an out-of-domain sample restarts the count.
    assert feed(det, [Z, Z, Z, Z, Z], [True, True, False, True, True], start=11) == []
    assert feed(det, [Z], start=16) == [(16, "CLEARED", "default")]


def test_out_of_domain_clear_requires_consecutive_in_domain():
    det = FaultDetector(make_thresholds(ood=1), clear_samples=3)
    dom = [False, True, True, False, True, True, True]
    assert feed(det, [Z] * 7, dom) == [(0, "DETECTED", OUT_OF_DOMAIN),
                                       (6, "CLEARED", OUT_OF_DOMAIN)]


def test_status_levels():
    det = FaultDetector(make_thresholds(ood=5), warn_fraction=0.8)
    assert det.update(0, [0.5, 0, 0], True).level == OK
    out = det.update(1, [0.0, 0.9, 0], True)
    assert out.level == WARN and "y" in out.message and out.level_name == "WARN"
    assert det.update(2, Z, False).level == WARN              # out of domain, not yet fault
    out = det.update(3, X, True)
    assert out.level == ERROR and "default" in out.message
    assert det.update(4, Z, True).level == ERROR              # still in FAULT (hysteresis)


def test_window_full_flag():
    det = FaultDetector(make_thresholds(window=3))
    flags = [det.update(k, Z, True).window_full for k in range(4)]
    assert flags == [False, False, True, True]


def test_norm_error_uses_thresholds_window():
    rng = np.random.default_rng(0)
    E = rng.normal(size=(50, 3))
    th = make_thresholds(window=7)
    th.default.threshold = np.full(3, 100.0)
    res = FaultDetector(th).run(E)
    np.testing.assert_array_equal(res.norm_error, norm_error_series(E, 7))
    assert res.events == [] and res.statistics == {}


def test_run_matches_streaming():
    rows = [Z, X, X, Z, Z, Z, XYZ, Z, Z, Z, Z]
    dom = np.array([True] * 8 + [False] * 3)
    th = make_thresholds(both=([1.0, 1.0, 1.0], "all"), ood=2)
    steps = np.arange(100, 100 + len(rows))
    res = FaultDetector(th, clear_samples=2).run(np.array(rows), in_domain=dom, steps=steps)
    norm, events = res.norm_error, res.events
    det = FaultDetector(th, clear_samples=2)
    expected = feed(det, rows, list(dom), start=100)
    assert [(e.step, e.kind, e.profile) for e in events] == expected
    assert expected[0] == (101, "DETECTED", "default")
    np.testing.assert_allclose(norm, np.abs(rows))


def test_run_validation():
    det = FaultDetector(make_thresholds())
    with pytest.raises(ValueError, match="errors must have shape"):
        det.run(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="in_domain"):
        det.run(np.zeros((4, 3)), in_domain=np.ones(3, bool))
    with pytest.raises(ValueError, match="in_domain"):
        det.run(np.zeros((4, 3)), in_domain=np.ones(4))
    with pytest.raises(ValueError, match="steps"):
        det.run(np.zeros((4, 3)), steps=np.zeros(4))
    bad = np.zeros((4, 3))
    bad[2, 1] = np.nan
    with pytest.raises(ValueError, match="finite; first bad value at row 2"):
        det.run(bad)
    th = make_thresholds()
    th.out_of_domain_level = 0.5
    with pytest.raises(ValueError, match="domain_mass must be finite"):
        FaultDetector(th).run(np.zeros((2, 3)), domain_mass=np.array([1.0, np.nan]))
    out = det.run(np.zeros((0, 3)))
    assert out.norm_error.shape == (0, 3) and out.events == []


def test_update_validation():
    det = FaultDetector(make_thresholds())
    with pytest.raises(ValueError, match="error sample"):
        det.update(0, [np.nan, 0, 0], True)
    with pytest.raises(ValueError, match="in_domain"):
        det.update(0, Z, 1)
    with pytest.raises(ValueError, match="step"):
        det.update(1.5, Z, True)
    with pytest.raises(ValueError, match="clear_samples"):
        FaultDetector(make_thresholds(), clear_samples=0)
    with pytest.raises(ValueError, match="warn_fraction"):
        FaultDetector(make_thresholds(), warn_fraction=0)
    with pytest.raises(TypeError):
        FaultDetector({"default": [1, 1, 1]})
    assert det.update(0, Z, np.bool_(True)).in_domain is True


def test_out_of_domain_with_level_is_one_episode_and_warns():
    """Calibrated level on domain_mass: one DETECTED per excursion although the mass
    oscillates around the level, cleared only after the file's clear_samples in domain;
    out_of_domain alone is WARN (model does not apply), another profile makes it ERROR."""
    th = Thresholds({"default": Profile("default", [1.0, 1.0, 1.0])}, window=1,
                    out_of_domain_samples=3, out_of_domain_clear_samples=6,
                    out_of_domain_level=0.3)
    det = FaultDetector(th, clear_samples=2)
    mass = [1.0] * 3 + [0.1] * 4 + [0.5, 0.1, 0.5, 0.5, 0.1, 0.1, 0.1] + [1.0] * 8
    got, levels = [], []
    for k, m in enumerate(mass):
        out = det.update(k, Z, True, domain_mass=m)     # the estimator's flag says "in"
        got += [(e.step, e.kind) for e in out.events]
        levels.append(out.level)
    assert got == [(5, "DETECTED"), (19, "CLEARED")]
    assert levels[5] == WARN and levels[18] == WARN and levels[19] == OK
    det2 = FaultDetector(th, clear_samples=2)
    for k in range(6):
        out = det2.update(k, X, True, domain_mass=0.1)
    assert {"default", OUT_OF_DOMAIN} <= set(out.active_faults) and out.level == ERROR
    # without domain_mass the estimator's flag decides, as in format 1 files
    det3 = FaultDetector(th, clear_samples=2)
    ev = [e.kind for k in range(4) for e in det3.update(k, Z, False).events]
    assert ev == ["DETECTED"]


# ----------------------------------------------------------------------------- sequential profiles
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


def feed_one_step(det, one, valid=None, start=0, in_domain=None, domain_mass=None):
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
    ev = feed_one_step(det, one)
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
    R, act = residual_series(ResidualSpec("loop", base="one_step", loop_length=L, warmup=0,
                                          reference_delay=0),
                             RunInputs.of(np.zeros_like(one), one_step=one,
                                          one_step_valid=np.ones(len(one), bool)))
    np.testing.assert_allclose(R[onset:onset + L], np.tile(shift, (L, 1)), atol=0.2)
    assert np.max(np.abs(R[onset + L:])) < 0.2
    g = StatisticSpec("glr", window=M).make().series(R, act)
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
    ev = feed_one_step(det, one, valid)
    assert [e[0] for e in ev] == ["DETECTED", "CLEARED"], ev
    assert onset <= ev[0][2] <= onset + 2
    assert ev[1][2] == pause + 5, (pause, ev)    # 5 active healthy samples after the pause


@pytest.mark.parametrize("clear", [C, 2 * L])
def test_fault_removed_gives_one_detected_and_one_cleared(clear):
    rng = np.random.default_rng(130)
    onset, end = 2 * L + 5, 2 * L + 5 + 2 * L
    shift = np.array([3.0, 0.0, 0.0])       # detected on the onset sample itself
    one = synthetic_run(rng, end + 5 * L, shift, onset, end)
    ev = feed_one_step(FaultDetector(fast_thresholds(clear=clear)), one)
    assert [e[0] for e in ev] == ["DETECTED", "CLEARED"], ev
    assert ev[0][2] == onset
    assert end + clear - 1 <= ev[1][2] <= end + clear - 1 + M, ev


def test_new_run_while_in_fault_can_clear():
    rng = np.random.default_rng(135)
    one = synthetic_run(rng, 3 * L, np.array([3.0, 0, 0]), 2 * L + 4, 3 * L)
    det = FaultDetector(fast_thresholds())
    ev = feed_one_step(det, one)
    assert ev == [("DETECTED", "fast", 2 * L + 4)]
    healthy = synthetic_run(rng, 4 * L, np.zeros(3), 0, 0)
    ev = feed_one_step(det, healthy)                  # steps restart at 0: a new run
    assert [e[0] for e in ev] == ["CLEARED"], ev
    assert ev[0][2] <= L + C                 # after one loop of it + C active samples


def test_run_gives_the_events_of_a_manual_loop():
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
    res = FaultDetector(fast_thresholds(), clear_samples=7).run(
        errs, one_step=one, one_step_valid=valid, u=np.zeros((n, 2)))
    norm, events, got_stats = res.norm_error, res.events, res.statistics
    key = [(e.kind, e.profile, e.step, e.first_exceeded_step, e.statistic) for e in manual]
    assert key and key == [(e.kind, e.profile, e.step, e.first_exceeded_step, e.statistic)
                           for e in events]
    np.testing.assert_array_equal(got_stats["fast"], stats)
    np.testing.assert_array_equal(norm, norm_error_series(errs, 10))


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


def tip_sample(k, tip):
    return RunInputs.of(np.zeros((1, 3)), steps=np.array([k]),
                        tip=np.asarray(tip, dtype=float)[None]).sample(0)


def test_chain_reports_why_it_is_inactive():
    chain = Chain.of(ResidualSpec("loop", base="tip", loop_length=2, warmup=0),
                     StatisticSpec("glr", window=3))
    chain.update(tip_sample(0, [0, 0, 0]))
    assert not chain.active and chain.reason.startswith("waiting")
    assert chain.value == 0.0
    chain.update(tip_sample(1, [0, 0, 0]))
    v = chain.update(tip_sample(2, [2, 0, 0]))
    assert chain.active and v == pytest.approx(2.0)           # ||2||^2 / 2


@pytest.mark.parametrize("latch", [False, True])
@pytest.mark.parametrize("seed", range(4))
def test_machine_transitions_equal_update(seed, latch):
    """The vectorised machine (from any state, in any blocks) == update row by row."""
    rng = np.random.default_rng(500 + seed)
    n = 3000
    holds = rng.random(n) < rng.choice([0.002, 0.02, 0.2])
    counts = ~holds & (rng.random(n) < 0.97)
    C = int(rng.integers(1, 40))
    ref, want = StateMachine(C, latch), []
    for k in range(n):
        kind = ref.update(k, streak=bool(holds[k]), holds=bool(holds[k]),
                          counts=bool(counts[k]))
        if kind:
            want.append((kind, k))
    m, got, pos = StateMachine(C, latch), [], 0
    for cut in [*np.sort(rng.choice(np.arange(1, n), 5, replace=False)).tolist(), n]:
        got += [(kind, pos + k) for kind, k in m.transitions(holds[pos:cut],
                                                               counts[pos:cut])]
        pos = cut
    assert got == want and (m.fault, m.clear_count) == (ref.fault, ref.clear_count)
    assert want


# ----------------------------------------------------------------------------- two faces
def _same(res, ref, tag=""):
    """FaultDetector.run result == the per-sample result: norm error, statistics and every
    field of every event, bit for bit."""
    norm, events, stats = ref
    assert np.array_equal(res.norm_error, norm), tag
    assert len(res.events) == len(events), (tag, len(res.events), len(events))
    for x, y in zip(res.events, events):
        for f in ('kind', 'profile', 'step', 'first_exceeded_step', 'statistic',
                  'statistic_threshold', 'detail'):
            assert getattr(x, f) == getattr(y, f), (tag, f, getattr(x, f), getattr(y, f))
        for f in ('norm_error', 'threshold', 'exceeded'):
            assert np.array_equal(getattr(x, f), getattr(y, f)), (tag, f)
    assert res.statistics.keys() == stats.keys(), tag
    for k in stats:
        assert np.array_equal(res.statistics[k], stats[k]), (tag, k)


def _stream(det, error, steps=None, in_domain=None, one_step=None, one_step_valid=None,
            u=None, tip=None, domain_mass=None):
    """FaultDetector.update over every row, as the monitor node calls it."""
    n = len(error)
    steps = np.arange(n) if steps is None else steps
    norm, events = np.empty((n, 3)), []
    stats = {k: np.zeros(n) for k in det.thresholds.sequential_names()}
    for k in range(n):
        out = det.update(int(steps[k]), error[k],
                         True if in_domain is None else bool(in_domain[k]),
                         one_step=None if one_step is None else one_step[k],
                         one_step_valid=False if one_step_valid is None
                         else bool(one_step_valid[k]),
                         u=None if u is None else u[k], tip=None if tip is None else tip[k],
                         domain_mass=None if domain_mass is None else domain_mass[k])
        norm[k] = out.norm_error
        events += out.events
        for s in stats:
            stats[s][k] = 0.0 if s in out.inactive else float(np.max(out.statistics[s]))
    return norm, events, stats


def _both(th, error, opts=None, **inp):
    """run and update over the same arrays; returns the events."""
    opts = opts or {}
    res = FaultDetector(th, **opts).run(error, **inp)
    _same(res, _stream(FaultDetector(th, **opts), error, **inp))
    return res.events


def _stressed(th, scale):
    """th with every threshold x scale (many detections, clears and re-detections), and
    beside the calibrated loop GLR: a direct one-step GLR, a loop CUSUM and a norm error
    of the loop tip residual (rule all); out_of_domain as fault events."""
    d = copy.deepcopy(thresholds_to_dict(th))
    for p in d['profiles'].values():
        t = p['threshold']
        p['threshold'] = [v * scale for v in t] if isinstance(t, list) else t * scale
    fast = d['profiles']['fast']
    fast['clear_samples'] = 6
    d['profiles']['direct'] = dict(fast, residual={'kind': 'one_step'}, clear_samples=3)
    d['profiles']['loop_cusum'] = dict(fast, statistic=dict(fast['statistic'], kind='cusum',
                                                            drift=0.5),
                                       threshold=fast['threshold'] * 2)
    d['profiles']['loop_norm'] = {
        'residual': {'kind': 'loop', 'base': 'tip', 'loop_length': 120},
        'statistic': {'kind': 'norm_error', 'window': 30}, 'rule': 'all',
        'threshold': [3 * v for v in d['profiles']['default']['threshold']],
        'clear_samples': 4}
    d['out_of_domain'] = dict(d['out_of_domain'], events='fault', clear_samples=7)
    return thresholds_from_dict(d)


@pytest.fixture(scope='module')
def corpus(model):
    from str_dl_estimator.weights import load_weights
    from str_fault_monitor.core.thresholds import load_thresholds
    from str_fault_monitor.offline.runs import run_estimator
    w = load_weights(model[0])
    return load_thresholds(model[1]), [run_estimator(b, w) for b in ALL_BAGS]


CORPUS_CASES = {'calibrated': (None, {}), 'half': (0.5, {}),
                'quarter-clear2': (0.25, {'clear_samples': 2}),
                'latch': (0.4, {'latch': True}), 'low-clear1': (0.15, {'clear_samples': 1})}


@pytest.mark.parametrize('case', list(CORPUS_CASES))
def test_run_equals_update_on_the_committed_corpus(corpus, case):
    """Every committed bag (every third one for the stressed files), as recorded and with
    gaps inside fault episodes plus a restart from step 0: run == update, bit for bit."""
    th0, runs = corpus
    scale, opts = CORPUS_CASES[case]
    th = th0 if scale is None else _stressed(th0, scale)
    keep = np.r_[0:200, 230:430, 433:500, 505:720]
    kinds = {}
    for r in runs if scale is None else runs[::3]:
        inp = dict(r.detector_inputs())
        variants = [(r.tip_error, inp)]
        if r.samples == 720:
            cut = {k: (None if v is None else np.asarray(v)[keep]) for k, v in inp.items()}
            st = cut['steps'].copy()
            st[450:] = np.arange(len(st) - 450)
            variants += [(r.tip_error[keep], cut), (r.tip_error[keep], dict(cut, steps=st))]
        for err, v in variants:
            for e in _both(th, err, opts, **v):
                kinds[(e.profile, e.kind)] = kinds.get((e.profile, e.kind), 0) + 1
    assert sum(v for (p, k), v in kinds.items() if k == 'DETECTED') > 12
    if scale is not None and not opts.get('latch'):
        for prof in ('fast', 'direct', 'loop_cusum'):
            assert kinds.get((prof, 'CLEARED'), 0) >= 2, kinds


def test_run_equals_update_on_edge_variants(corpus):
    """A faulty bag without the sequential inputs, all out of domain, a detection at the
    very first sample, and a large error from the middle on."""
    th, runs = corpus
    r = next(r for r in runs if r.onset_step is not None)
    inp = r.detector_inputs()
    _both(th, r.tip_error, steps=inp['steps'], in_domain=inp['in_domain'])
    _both(th, r.tip_error, steps=inp['steps'], in_domain=np.zeros(r.samples, dtype=bool))
    big = r.tip_error.copy()
    big[0] = 1.0
    assert _both(th, big, **inp)[0].step == inp['steps'][0]
    big = r.tip_error.copy()
    big[400:] *= 50
    assert _both(th, big, **inp)


def _random_thresholds(rng, L):
    mu = tuple(0.01 * rng.normal(size=3))
    A = np.eye(3) * 20.0 + rng.normal(size=(3, 3))
    loop = {'kind': 'loop', 'base': 'one_step', 'loop_length': L, 'warmup': int(rng.integers(0, L)),
            'reference_delay': int(rng.integers(0, L // 2 + 1))}
    glr = {'kind': 'glr', 'window': int(rng.integers(1, 12)), 'min_window': 1,
           'mean': list(mu), 'whitening': A.tolist()}
    d = {'format_version': 2, 'window': int(rng.integers(1, 40)),
         'out_of_domain': {'samples': int(rng.integers(1, 6)),
                           'clear_samples': int(rng.integers(1, 30)),
                           'level': float(rng.choice([0.3, 0.5])) if rng.random() < 0.5
                           else None, 'events': 'fault'},
         'profiles': {
             'default': {'threshold': [0.02, 0.025, 0.03], 'rule': 'any'},
             'both': {'threshold': [0.015, 0.015, 0.015], 'rule': 'all',
                      'clear_samples': int(rng.integers(1, 20))},
             'fast': {'residual': loop, 'statistic': dict(glr, min_window=2) if
                      glr['window'] > 1 else glr, 'threshold': float(rng.uniform(3, 12)),
                      'clear_samples': int(rng.integers(1, 2 * L))},
             'direct': {'residual': {'kind': 'one_step'}, 'statistic': glr,
                        'threshold': float(rng.uniform(5, 20))},
             'cusum': {'residual': dict(loop, base='tip'),
                       'statistic': dict(glr, kind='cusum', drift=0.5),
                       'threshold': float(rng.uniform(5, 20))},
             'seq_norm': {'residual': dict(loop, base='estimate'),
                          'statistic': {'kind': 'norm_error', 'window': 7},
                          'threshold': [0.01, 0.012, 0.014],
                          'rule': str(rng.choice(['any', 'all']))}}}
    return thresholds_from_dict(d)


def _random_stream(rng, n, L):
    """A periodic program with a fault that comes and goes, samples lost (gaps), steps
    that jump back (restarts), out-of-domain stretches, invalid one-step predictions and
    a changed input program for a while."""
    steps = np.empty(n, dtype=np.int64)
    s = int(rng.integers(0, 500))
    for k in range(n):
        steps[k] = s
        r = rng.random()
        s = s + 1 if r < 0.985 else (s + int(rng.integers(2, 50)) if r < 0.995
                                     else int(rng.integers(0, 100)))
    P = rng.normal(size=(L, 3)) * 0.01
    ph = steps % L
    fault = np.zeros(n, dtype=bool)
    for _ in range(int(rng.integers(1, 5))):
        a = int(rng.integers(0, n))
        fault[a:a + int(rng.integers(5, 3 * L))] = True
    shift = np.where(fault[:, None], rng.normal(size=3) * 0.03, 0.0)
    one = P[ph] + 0.002 * rng.normal(size=(n, 3)) + shift
    err = 0.01 * rng.normal(size=(n, 3)) + shift
    tip = P[ph] * 3 + 0.002 * rng.normal(size=(n, 3)) + shift
    U = rng.integers(-5, 5, size=(L, 2)).astype(float)[ph]
    a = int(rng.integers(0, n))
    U[a:a + L] += 2.0
    valid = rng.random(n) > 0.03
    dom = np.ones(n, dtype=bool)
    mass = np.ones(n)
    for _ in range(int(rng.integers(0, 4))):
        a, b = int(rng.integers(0, n)), int(rng.integers(3, 40))
        dom[a:a + b] = False
        mass[a:a + b] = rng.uniform(0.0, 0.6, size=len(mass[a:a + b]))
    return err, dict(steps=steps, in_domain=dom, one_step=one, one_step_valid=valid, u=U,
                     tip=tip, domain_mass=mass)


@pytest.mark.parametrize('opts', [{}, {'clear_samples': 1}, {'latch': True}],
                         ids=['default', 'clear1', 'latch'])
@pytest.mark.parametrize('seed', range(8))
def test_run_equals_update_on_random_streams(seed, opts):
    """Random runs with gaps, restarts and out-of-domain stretches, every kind of profile:
    run == update bit for bit, also without the sequential inputs."""
    rng = np.random.default_rng(900 + seed)
    L = int(rng.integers(4, 25))
    th = _random_thresholds(rng, L)
    err, inp = _random_stream(rng, int(rng.integers(50, 1500)), L)
    events = _both(th, err, opts, **inp)
    assert events
    _both(th, err, opts, steps=inp['steps'], in_domain=inp['in_domain'])
    _both(th, err[:1], opts, **{k: v[:1] for k, v in inp.items()})


def test_run_leaves_the_live_detector_alone():
    rng = np.random.default_rng(3)
    th = _random_thresholds(rng, 8)
    err, inp = _random_stream(rng, 300, 8)
    det = FaultDetector(th)
    before = _stream(det, err[:100], **{k: v[:100] for k, v in inp.items()})
    det.run(err, **inp)
    after = _stream(det, err[100:], **{k: v[100:] for k, v in inp.items()})
    whole = _stream(FaultDetector(th), err, **inp)
    np.testing.assert_array_equal(np.r_[before[0], after[0]], whole[0])
    assert [(e.step, e.kind, e.profile) for e in before[1] + after[1]] == \
        [(e.step, e.kind, e.profile) for e in whole[1]]
