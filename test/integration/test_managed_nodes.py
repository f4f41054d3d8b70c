"""Managed nodes and the runtime reload, over real DDS with the real `monitor` executable.

The in-test rclpy node publishes StateEstimate on str/estimate itself (healthy: |error|
1 mm; faulty: 50 mm) against small hand-written thresholds (window 1, default 10 mm), so
every sample is judged on its own and each test takes a few seconds:

* lifecycle: the monitor starts unconfigured with a corrupt thresholds file; configure
  through lifecycle_msgs/ChangeState fails in one log line naming the file and the cause
  (the node stays unconfigured); the file is fixed, configure succeeds, activate judges
  (a faulty estimate is DETECTED), deactivate pauses: faulty estimates and a silence
  2.2 times the stale limit (1.8 s here) give no FaultEvent at all (no
  DETECTED, no input_stale) and no norm error, /diagnostics says inactive; activate again
  and the next faulty estimate is DETECTED. Every transition is a NodeEvent.
* estimator: started inactive (start_state), it estimates nothing and says so on
  /diagnostics; activated, every sample from then on is estimated, equal to the offline
  estimate_series started at the first sample after activation (the recursion restarts).
* cleanup: a fault still DETECTED gets its CLEARED, the services go; shutdown: finalized.
* reload: a bad file is refused in one line and the old thresholds keep running (a fault
  is still DETECTED with them); a good file applies from the next sample (its NormError
  carries the new threshold, the sample before the old one) without a restart; both are
  NodeEvents RELOAD on str/node_events.
"""

from __future__ import annotations

import subprocess
import time

import numpy as np
import pytest

from conftest import BAGS, call_service, executable, spin_until

pytestmark = pytest.mark.integration

GOOD = """format_version: 2
window: 1
out_of_domain: {samples: 5, events: warning}
profiles:
  default: {threshold: [%(t)s, %(t)s, %(t)s]}
"""
CORRUPT = GOOD.replace('[%(t)s, %(t)s, %(t)s]', '[%(t)s, %(t)s]')
HEALTHY, FAULTY = 0.001, 0.05          # m
STALE = 'input_stale'
STALE_PERIODS = 15                     # x 0.12 s: input_stale after 1.8 s of silence


class Monitor:
    """The in-test side: str/estimate out; str/fault, str/norm_error, /diagnostics,
    str/node_events in; the monitor's lifecycle and reload services."""

    def __init__(self, node, proc):
        from diagnostic_msgs.msg import DiagnosticArray
        from lifecycle_msgs.srv import ChangeState, GetState
        from str_driver.rosutil import QOS_DIAGNOSTICS, QOS_EVENTS, QOS_FAULT, QOS_STREAM
        from str_msgs.msg import FaultEvent, NodeEvent, NormError, StateEstimate
        from str_msgs.srv import ReloadThresholds

        self.node, self.proc, self.step = node, proc, 0
        self.matched = set()                 # services whose first call has been made
        self.faults, self.norms, self.diag, self.node_events = [], [], [], []
        self.pub = node.create_publisher(StateEstimate, 'str/estimate', QOS_STREAM)
        node.create_subscription(FaultEvent, 'str/fault', self.faults.append, QOS_FAULT)
        node.create_subscription(NormError, 'str/norm_error', self.norms.append, QOS_STREAM)
        node.create_subscription(NodeEvent, 'str/node_events', self.node_events.append,
                                 QOS_EVENTS)
        node.create_subscription(DiagnosticArray, '/diagnostics', lambda m: self.diag.extend(
            s for s in m.status if s.name == 'monitor: Fault monitor'), QOS_DIAGNOSTICS)
        self.change = node.create_client(ChangeState, '/monitor/change_state')
        self.get = node.create_client(GetState, '/monitor/get_state')
        self.reload = node.create_client(ReloadThresholds, 'str/reload_thresholds')

    def transition(self, label: str) -> bool:
        from lifecycle_msgs.srv import ChangeState
        req = ChangeState.Request()
        req.transition.label = label
        # one call only: a transition is not safe to repeat (call_service would retry)
        self._ready(self.change)
        fut = self.change.call_async(req)
        assert spin_until(self.node, fut.done, 20, [self.proc]), f'no reply to {label}'
        return fut.result().success

    def state(self) -> str:
        from lifecycle_msgs.srv import GetState
        return call_service(self.node, self.get, GetState.Request(),
                            [self.proc]).current_state.label

    def reload_file(self, path):
        from str_msgs.srv import ReloadThresholds
        self._ready(self.reload)
        fut = self.reload.call_async(ReloadThresholds.Request(path=str(path)))
        assert spin_until(self.node, fut.done, 20, [self.proc]), 'no reply to reload'
        return fut.result()

    def _ready(self, client):
        """Wait for the server, and before the first call a moment more (its reply writer
        may match our reader later than our request writer matched it: conftest)."""
        assert spin_until(self.node, client.service_is_ready, 20, [self.proc])
        if client.srv_name not in self.matched:
            spin_until(self.node, lambda: False, 0.5, [self.proc])
            self.matched.add(client.srv_name)

    def connect(self):
        assert spin_until(self.node, lambda: self.pub.get_subscription_count() >= 1, 20,
                          [self.proc]), self.proc.output()
        spin_until(self.node, lambda: False, 0.5, [self.proc])

    def publish(self, error: float, n: int = 1):
        from str_msgs.msg import StateEstimate
        for _ in range(n):
            m = StateEstimate()
            m.step = self.step
            m.header.stamp.sec = self.step
            m.error = [0.0, 0.0, error, error, error]
            m.estimate = [0.0, 0.0, 0.0, 0.0, 0.29]
            m.state = [0.0, 0.0, 0.0, 0.0, 0.29]
            m.in_domain = True
            self.pub.publish(m)
            self.step += 1
            spin_until(self.node, lambda: False, 0.02, [self.proc])

    def wait_norm(self, step: int, timeout: float = 10.0):
        assert spin_until(self.node, lambda: any(m.step == step for m in self.norms),
                          timeout, [self.proc]), f'no norm error for step {step}'
        return next(m for m in self.norms if m.step == step)


def _monitor(launch, ros_node, path, **params):
    proc = launch('str_fault_monitor', 'monitor', params={
        'thresholds': str(path), 'clear_samples': 1, 'startup_grace': 5.0,
        'stale_periods': STALE_PERIODS, **params})
    return Monitor(ros_node, proc)


def test_configure_activate_deactivate_activate_over_dds(launch, ros_node, tmp_path):
    path = tmp_path / 'thresholds.yaml'
    path.write_text(CORRUPT % {'t': 0.01})
    mon = _monitor(launch, ros_node, path, start_state='unconfigured')
    assert mon.state() == 'unconfigured'

    # a bad thresholds file fails configure in one line naming the file and the cause
    assert mon.transition('configure') is False
    assert mon.state() == 'unconfigured'
    lines = [ln for ln in mon.proc.output().splitlines() if 'configure failed' in ln]
    assert len(lines) == 1, mon.proc.output()
    assert str(path) in lines[0] and 'profiles.default.threshold' in lines[0] \
        and 'exactly 3 values' in lines[0], lines[0]

    # fixed in place: configure reads it again
    path.write_text(GOOD % {'t': 0.01})
    assert mon.transition('configure') is True and mon.state() == 'inactive'
    mon.connect()
    assert mon.transition('activate') is True and mon.state() == 'active'
    mon.publish(HEALTHY, 3)
    mon.publish(FAULTY)
    assert spin_until(ros_node, lambda: any(f.kind == 1 and f.profile == 'default'
                                            for f in mon.faults), 10, [mon.proc])
    mon.publish(HEALTHY)                                # clears (clear_samples 1)
    assert spin_until(ros_node, lambda: any(f.kind == 2 and f.profile == 'default'
                                            for f in mon.faults), 10, [mon.proc])
    mon.wait_norm(mon.step - 1)

    # paused: faulty estimates, then a silence 2.2 times the stale limit (1.8 s); the
    # last healthy estimate goes just before the deactivation, so that an input_stale
    # seen at all would be the pause's
    mon.publish(HEALTHY)
    assert mon.transition('deactivate') is True
    seen_faults, t_pause = len(mon.faults), time.monotonic()
    assert mon.state() == 'inactive'
    first_paused = mon.step
    mon.publish(FAULTY, 5)
    spin_until(ros_node, lambda: False, 4.0, [mon.proc])
    assert mon.faults[seen_faults:] == [], [(f.kind, f.profile) for f in mon.faults]
    assert not [m.step for m in mon.norms if m.step >= first_paused]   # nothing judged
    paused = [s for s in mon.diag if {kv.key: kv.value for kv in s.values}.get(
        'lifecycle_state') == 'inactive']
    assert paused and all(s.level == b'\x01' and 'inactive' in s.message for s in paused)
    assert all({kv.key: kv.value for kv in s.values}['input_stale'] == 'false'
               for s in paused)
    assert time.monotonic() - t_pause > 2.2 * STALE_PERIODS * 0.12
    out = mon.proc.output()
    assert 'inactive (paused' in out and 'DETECTED input_stale' not in out, out

    # judging resumes on activate: the next faulty estimate is DETECTED
    assert mon.transition('activate') is True
    mon.publish(FAULTY)
    assert spin_until(ros_node, lambda: any(f.kind == 1 and f.profile == 'default'
                                            for f in mon.faults[seen_faults:]), 10,
                      [mon.proc])
    assert all(f.profile != STALE for f in mon.faults)
    ev = [(e.transition, e.success, e.state) for e in mon.node_events]
    assert ev == [('configure', False, 'unconfigured'), ('configure', True, 'inactive'),
                  ('activate', True, 'active'), ('deactivate', True, 'inactive'),
                  ('activate', True, 'active')], ev
    assert all(e.node == '/monitor' and e.kind == e.LIFECYCLE for e in mon.node_events)
    assert mon.node_events[1].path == str(path) and len(mon.node_events[1].sha256) == 16


def test_reload_refuses_a_bad_file_and_applies_a_good_one_from_the_next_sample(
        launch, ros_node, tmp_path):
    old, bad, new = (tmp_path / n for n in ('old.yaml', 'bad.yaml', 'new.yaml'))
    old.write_text(GOOD % {'t': 0.01})
    bad.write_text(CORRUPT % {'t': 0.1})
    new.write_text(GOOD % {'t': 0.1})
    mon = _monitor(launch, ros_node, old)
    mon.connect()
    mon.publish(HEALTHY, 2)
    mon.wait_norm(1)

    r = mon.reload_file(bad)
    assert r.ok is False and '\n' not in r.message
    assert str(bad) in r.message and 'exactly 3 values' in r.message and str(old) in \
        r.message, r.message
    # the old thresholds (10 mm) keep running: a 50 mm error is still a fault
    mon.publish(FAULTY)
    assert spin_until(ros_node, lambda: any(f.kind == 1 and f.profile == 'default'
                                            for f in mon.faults), 10, [mon.proc])
    default = [f for f in mon.faults if f.profile == 'default']
    assert list(default[-1].threshold) == [0.01] * 3
    mon.publish(HEALTHY)
    assert spin_until(ros_node, lambda: any(f.kind == 2 and f.profile == 'default'
                                            for f in mon.faults), 10, [mon.proc])
    last = mon.step - 1
    assert list(mon.wait_norm(last).threshold) == [0.01] * 3

    r = mon.reload_file(new)
    assert r.ok is True and f'after step {last}' in r.message, r.message
    mon.publish(FAULTY)                                  # 50 mm < 100 mm: healthy now
    nm = mon.wait_norm(last + 1)
    assert list(nm.threshold) == [0.1] * 3 and not any(nm.exceeded)
    spin_until(ros_node, lambda: False, 0.5, [mon.proc])
    assert [f.kind for f in mon.faults if f.profile == 'default'] == [1, 2]  # no new one
    assert mon.proc.alive()

    reloads = [e for e in mon.node_events if e.kind == e.RELOAD]
    assert [(e.success, e.path) for e in reloads] == [(False, str(bad)), (True, str(new))]
    assert reloads[1].step == last and len(reloads[1].sha256) == 16
    out = mon.proc.output()
    assert sum('reload refused' in ln for ln in out.splitlines()) == 1, out
    assert any('thresholds reloaded from' in ln for ln in out.splitlines()), out
    notes = [s for s in mon.diag if 'reload' in s.message]
    assert any('refused' in s.message and s.level == b'\x01' for s in notes), \
        [s.message for s in mon.diag]
    assert any('reloaded' in s.message for s in notes)
    d = {kv.key: kv.value for kv in mon.diag[-1].values}
    assert d['thresholds'] == str(new) and d['reloads'] == '1' and \
        d['reloads_refused'] == '1', d


def test_estimator_starts_inactive_and_estimates_from_its_activation(launch, ros_node,
                                                                       tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray
    from lifecycle_msgs.srv import ChangeState, GetState
    from rclpy.duration import Duration
    from str_dl_estimator.estimator import estimate_series
    from str_dl_estimator.weights import load_weights
    from str_driver import bagio
    from str_driver.rosutil import QOS_DIAGNOSTICS, QOS_EVENTS, QOS_STREAM
    from str_msgs.msg import NodeEvent, StateEstimate, TrunkState

    weights = tmp_path / 'w.npz'
    subprocess.run([str(executable('str_dl_estimator', 'train')),
                    str(BAGS / 'healthy_train'), '-o', str(weights)], check=True,
                   capture_output=True, timeout=120)
    val = bagio.read_states(BAGS / 'healthy_val_01')
    est = launch('str_dl_estimator', 'estimator', params={
        'weights': str(weights), 'start_state': 'inactive'})
    got, diag, events = [], [], []
    pub = ros_node.create_publisher(TrunkState, 'str/state', QOS_STREAM)
    sub = ros_node.create_subscription(StateEstimate, 'str/estimate', got.append, QOS_STREAM)
    ros_node.create_subscription(NodeEvent, 'str/node_events', events.append, QOS_EVENTS)
    ros_node.create_subscription(DiagnosticArray, '/diagnostics', lambda m: diag.extend(
        s for s in m.status if s.name == 'estimator: Dynamic estimator'), QOS_DIAGNOSTICS)
    get = ros_node.create_client(GetState, '/estimator/get_state')
    assert call_service(ros_node, get, GetState.Request(), [est]).current_state.label == \
        'inactive'
    assert spin_until(ros_node, lambda: pub.get_subscription_count() >= 1 and
                      sub.get_publisher_count() >= 1, 20, [est]), est.output()
    spin_until(ros_node, lambda: False, 1.0, [est])

    def publish(rows):
        for k in rows:
            m = TrunkState()
            m.step = int(val.step[k])
            x = val.X[k]
            m.u1, m.u2 = float(x[0]), float(x[1])
            m.tip.x, m.tip.y, m.tip.z = float(x[2]), float(x[3]), float(x[4])
            pub.publish(m)
            ros_node.executor_for_test.spin_once(timeout_sec=0)
            time.sleep(0.005)
        assert pub.wait_for_all_acked(Duration(seconds=10))

    publish(range(0, 20))                    # paused: dropped, not estimated
    assert spin_until(ros_node, lambda: any({kv.key: kv.value for kv in s.values}.get(
        'paused_samples') == '20' for s in diag), 5, [est]), [s.values for s in diag]
    assert got == []
    paused = [s for s in diag if s.message.startswith('inactive')]
    assert paused and all(s.level == b'\x01' for s in paused)

    change = ros_node.create_client(ChangeState, '/estimator/change_state')
    req = ChangeState.Request()
    req.transition.label = 'activate'
    assert spin_until(ros_node, change.service_is_ready, 20, [est])
    spin_until(ros_node, lambda: False, 0.5, [est])
    fut = change.call_async(req)
    assert spin_until(ros_node, fut.done, 20, [est]) and fut.result().success
    publish(range(20, 60))
    assert spin_until(ros_node, lambda: len(got) >= 40, 20, [est]), len(got)
    assert [m.step for m in got] == list(range(20, 60))
    ref = estimate_series(load_weights(weights), val.X[20:60])
    np.testing.assert_allclose(np.array([m.estimate for m in got]), ref.estimate, rtol=0,
                               atol=1e-9)
    assert spin_until(ros_node, lambda: len(events) >= 2, 5, [est])
    assert [(e.transition, e.success, e.state) for e in events] == [
        ('configure', True, 'inactive'), ('activate', True, 'active')]
    assert events[0].path == str(weights) and events[0].node == '/estimator'


def test_cleanup_clears_open_faults_and_shutdown_finalizes(launch, ros_node, tmp_path):
    """cleanup from inactive: a fault still DETECTED gets its CLEARED (nobody judges it any
    more), the topics and services go (str/reload_thresholds too); shutdown: finalized."""
    path = tmp_path / 'thresholds.yaml'
    path.write_text(GOOD % {'t': 0.01})
    mon = _monitor(launch, ros_node, path)
    mon.connect()
    def default():
        return [f for f in mon.faults if f.profile == 'default']

    mon.publish(FAULTY)
    assert spin_until(ros_node, lambda: [f.kind for f in default()] == [1], 10, [mon.proc])
    assert mon.transition('cleanup') is False             # not from active
    assert spin_until(ros_node, mon.reload.service_is_ready, 10, [mon.proc])
    assert mon.transition('deactivate') is True
    assert mon.transition('cleanup') is True and mon.state() == 'unconfigured'
    assert spin_until(ros_node, lambda: len(default()) == 2, 10, [mon.proc])
    cleared = default()[1]
    assert (cleared.kind, cleared.profile) == (2, 'default') and \
        'cleaned up' in cleared.detail, cleared
    assert spin_until(ros_node, lambda: not mon.reload.service_is_ready(), 10, [mon.proc])
    assert mon.transition('shutdown') is True and mon.state() == 'finalized'
    assert spin_until(ros_node, lambda: any({kv.key: kv.value for kv in s.values}.get(
        'lifecycle_state') == 'finalized' for s in mon.diag), 5, [mon.proc])
    ev = [(e.transition, e.success, e.state) for e in mon.node_events]
    assert ev[-3:] == [('deactivate', True, 'inactive'), ('cleanup', True, 'unconfigured'),
                       ('shutdown', True, 'finalized')], ev
    assert mon.proc.alive()
