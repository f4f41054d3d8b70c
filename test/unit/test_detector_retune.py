"""FaultDetector.retune (the monitor's runtime reload): new thresholds from the next sample
on, with what was observed kept wherever it means the same under the new file."""

import copy

import numpy as np
import pytest

from str_fault_monitor.core.detector import FaultDetector
from str_fault_monitor.core.residuals import ResidualSpec
from str_fault_monitor.core.statistics import StatisticSpec
from str_fault_monitor.core.thresholds import Profile, Thresholds

L, M = 20, 5                 # loop length, GLR window of the synthetic fast profile


def thresholds(default=1.0, window=4, fast=2.0, fast_clear=10, glr_window=M, extra=None,
               ood_events='fault'):
    profiles = {'default': Profile('default', [default] * 3)}
    if fast is not None:
        profiles['fast'] = Profile('fast', fast, residual=ResidualSpec(
            'loop', base='one_step', loop_length=L, warmup=0),
            statistic=StatisticSpec('glr', window=glr_window), clear_samples=fast_clear)
    for name, thr in (extra or {}).items():
        profiles[name] = Profile(name, [thr] * 3)
    return Thresholds(profiles, window=window, out_of_domain_samples=3,
                      out_of_domain_events=ood_events)


def stream(n, seed=0, shift_at=None):
    """(error (n, 3), one_step (n, 3), in_domain (n,)): a periodic one-step residual and
    an error of ~0.5 (under the default threshold 1), a shift of both from shift_at."""
    rng = np.random.default_rng(seed)
    P = rng.normal(size=(L, 3))
    k = np.arange(n)
    one = P[k % L] + 0.02 * rng.normal(size=(n, 3))
    err = 0.5 + 0.05 * rng.normal(size=(n, 3))
    if shift_at is not None:
        one[shift_at:] += 1.5
        err[shift_at:] += 1.0
    return err, one, np.ones(n, dtype=bool)


def step(det, k, err, one, dom):
    return det.update(k, err[k], bool(dom[k]), one_step=one[k], one_step_valid=True,
                      u=np.zeros(2))


def events(outs):
    return [(e.kind, e.profile, e.step) for o in outs for e in o.events]


def test_retune_to_the_same_thresholds_changes_nothing():
    err, one, dom = stream(6 * L, shift_at=4 * L)
    ref, det = FaultDetector(thresholds()), FaultDetector(thresholds())
    a, b = [], []
    for k in range(len(err)):
        if k == 3 * L:
            assert det.retune(copy.deepcopy(thresholds())) == []
        a.append(step(ref, k, err, one, dom))
        b.append(step(det, k, err, one, dom))
    assert events(a) == events(b) and events(a)          # it does detect the shift
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.norm_error, y.norm_error)
        assert x.statistics['fast'] == y.statistics['fast']
        assert x.level == y.level and x.message == y.message


def test_a_lower_threshold_detects_at_the_next_sample():
    err, one, dom = stream(3 * L)
    det = FaultDetector(thresholds())
    for k in range(2 * L):
        assert step(det, k, err, one, dom).events == []
    norm = det.norm_error.copy()                          # ~0.5 on every axis
    assert det.retune(thresholds(default=0.3)) == []      # nothing happens until a sample
    out = step(det, 2 * L, err, one, dom)
    assert [(e.kind, e.profile, e.step) for e in out.events] == \
        [('DETECTED', 'default', 2 * L)]
    np.testing.assert_array_equal(out.events[0].threshold, [0.3] * 3)
    # the window was kept: the norm error moved by one sample only, not from zero
    assert np.all(np.abs(out.norm_error - norm) < 0.2)


def test_a_higher_threshold_clears_with_hysteresis_under_the_new_file():
    err, one, dom = stream(4 * L)
    det = FaultDetector(thresholds(default=0.3, window=1), clear_samples=3)
    outs = [step(det, k, err, one, dom) for k in range(L)]
    assert events(outs) == [('DETECTED', 'default', 0)]
    det.retune(thresholds(default=1.0, window=1))
    outs = [step(det, k, err, one, dom) for k in range(L, L + 5)]
    # the fault stays DETECTED until clear_samples (3) samples are under the new threshold
    assert events(outs) == [('CLEARED', 'default', L + 2)]


def test_a_new_window_restarts_the_norm_error_window():
    err, one, dom = stream(3 * L)
    det, fresh = FaultDetector(thresholds(window=4)), FaultDetector(thresholds(window=8))
    for k in range(2 * L):
        step(det, k, err, one, dom)
    det.retune(thresholds(window=8))
    a = step(det, 2 * L, err, one, dom)
    b = step(fresh, 2 * L, err, one, dom)                 # a fresh window's first sample
    np.testing.assert_array_equal(a.norm_error, b.norm_error)
    assert not a.window_full


def test_new_whitening_restarts_the_statistic_and_keeps_the_stored_loop():
    err, one, dom = stream(4 * L)
    det = FaultDetector(thresholds())
    for k in range(2 * L):
        step(det, k, err, one, dom)
    det.retune(thresholds(glr_window=M + 2))
    out = step(det, 2 * L, err, one, dom)
    # the loop residual kept its reference loop: the profile is active at once (a fresh
    # loop residual would be inactive for a whole loop)
    assert 'fast' not in out.inactive
    det2 = FaultDetector(thresholds())
    det2.retune(thresholds(extra={'extra': 1.0}))          # a fresh, unseen profile
    assert 'fast' in step(det2, 0, err, one, dom).inactive


def test_a_removed_profile_in_fault_is_cleared_and_a_new_one_starts_healthy():
    err, one, dom = stream(2 * L)
    det = FaultDetector(thresholds(window=1, extra={'tight': 0.3}))
    outs = [step(det, k, err, one, dom) for k in range(5)]
    assert events(outs) == [('DETECTED', 'tight', 0)]
    ev = det.retune(thresholds(window=1, extra={'other': 5.0}))
    assert [(e.kind, e.profile, e.step) for e in ev] == [('CLEARED', 'tight', 4)]
    assert 'profile not in the reloaded thresholds' in ev[0].detail
    assert det.profile_names == ['default', 'fast', 'other']
    out = step(det, 5, err, one, dom)
    assert out.events == [] and out.active_faults == []


def test_out_of_domain_events_changed_to_warnings_ends_the_fault_episode():
    err, one, _ = stream(10)
    dom = np.zeros(10, dtype=bool)
    det = FaultDetector(thresholds())
    outs = [step(det, k, err, one, dom) for k in range(4)]
    assert ('DETECTED', 'out_of_domain', 2) in events(outs)
    ev = det.retune(thresholds(ood_events='warning'))
    assert [(e.kind, e.profile) for e in ev] == [('CLEARED', 'out_of_domain')]
    out = step(det, 4, err, one, dom)
    assert out.events == [] and out.warnings == ['out_of_domain']


def test_retune_refuses_a_non_thresholds_and_leaves_the_detector_as_it_was():
    det = FaultDetector(thresholds())
    th = det.thresholds
    with pytest.raises(TypeError, match='Thresholds'):
        det.retune({'profiles': {}})
    assert det.thresholds is th
