"""Fault detector state machines on hand-made sequences.

Most tests use window=1, so the norm error equals |e| and sequences can be
written directly in threshold units.
"""

import numpy as np
import pytest

from str_fault_monitor.core.detector import (CLEARED, DETECTED, ERROR, OK, WARN, DetectionEvent,
                                        FaultDetector, run_detector)
from str_fault_monitor.core.norm_error import norm_error_series
from str_fault_monitor.core.thresholds import OUT_OF_DOMAIN, Profile, Thresholds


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
    norm, events = run_detector(th, E)
    np.testing.assert_allclose(norm, norm_error_series(E, 7), rtol=1e-12)
    assert events == []


def test_run_detector_matches_streaming():
    rows = [Z, X, X, Z, Z, Z, XYZ, Z, Z, Z, Z]
    dom = np.array([True] * 8 + [False] * 3)
    th = make_thresholds(both=([1.0, 1.0, 1.0], "all"), ood=2)
    steps = np.arange(100, 100 + len(rows))
    norm, events = run_detector(th, np.array(rows), dom, steps, clear_samples=2)
    det = FaultDetector(th, clear_samples=2)
    expected = feed(det, rows, list(dom), start=100)
    assert [(e.step, e.kind, e.profile) for e in events] == expected
    assert expected[0] == (101, "DETECTED", "default")
    np.testing.assert_allclose(norm, np.abs(rows))


def test_run_detector_validation():
    th = make_thresholds()
    with pytest.raises(ValueError, match="shape"):
        run_detector(th, np.zeros((4, 2)))
    with pytest.raises(ValueError, match="in_domain"):
        run_detector(th, np.zeros((4, 3)), np.ones(3, bool))
    with pytest.raises(ValueError, match="in_domain"):
        run_detector(th, np.zeros((4, 3)), np.ones(4))
    with pytest.raises(ValueError, match="steps"):
        run_detector(th, np.zeros((4, 3)), None, np.zeros(4))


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
