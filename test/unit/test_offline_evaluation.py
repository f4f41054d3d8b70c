"""Run -> evaluation (str_fault_monitor.offline.evaluation): detection and false-alarm
bookkeeping on hand-made runs."""

import numpy as np
import pytest

from str_fault_monitor.core.thresholds import Profile, Thresholds
from str_fault_monitor.offline import evaluation
from str_fault_monitor.offline import runs as offline


def test_false_alarm_logic_hand_made():
    # window 10, onset at step 200: a burst at steps 50-59 (false alarm), the fault after 200
    n = 300
    steps = np.arange(n)
    err = np.zeros((n, 5))
    err[50:60, 2:5] = 1.0
    err[210:, 2:5] = 1.0

    def run(e, onset):
        return offline.BagRun("synthetic", 0.12, steps, steps * 0.12, np.zeros((n, 5)),
                              np.zeros((n, 5)), e, np.ones(n, bool), np.ones(n), [2, 3, 4],
                              onset, 4 if onset is not None else 0, "")
    th = Thresholds({"default": Profile("default", [0.5] * 3, rule="all")}, window=10)
    ev = evaluation.evaluate_run(run(err, 200), th)
    assert ev.false_alarm and ev.false_alarms[0].step == 55     # 6/10 > 0.5 (strict)
    assert ev.detected and ev.first_detection_step == 215 and ev.profile == "default"
    assert ev.fd_time_all_s == pytest.approx(15 * 0.12) and ev.fault == "motor"
    clean = err.copy()
    clean[50:60] = 0.0
    ev = evaluation.evaluate_run(run(clean, 200), th)
    assert not ev.false_alarm and ev.detected
    ev = evaluation.evaluate_run(run(clean, None), th)            # no fault: any detection = FA
    assert ev.false_alarm and ev.detected and ev.fd_time_all_s is None
    ev = evaluation.evaluate_run(run(np.zeros((n, 5)), None), th)
    assert not ev.false_alarm and not ev.detected
