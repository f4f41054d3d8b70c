"""Liveness over real DDS (docs/liveness.md): kill each node of a running graph.

One graph for the module: `bringup` in namespace /str_live, on sim time with the driver
as the /clock source (so /clock dies with the driver), respawn after 2 s. An in-test node
subscribes str/fault with rosutil.QOS_FAULT and a liveliness callback, and /diagnostics;
examples/fault_listener.py listens too. In order:
  - SIGKILL the driver: input_stale DETECTED on str/fault naming the driver, /diagnostics
    ERROR from monitor and estimator; bringup restarts the driver; CLEARED.
  - SIGKILL the estimator: input_stale DETECTED naming the estimator; CLEARED after the
    restart.
  - SIGKILL the monitor: the subscriber's liveliness callback fires (alive_count 0), then
    the restarted monitor is alive again.
The spin timeouts (8 s) are below Fast DDS's 20 s participant lease, so an event that only
a lost participant could produce would fail these tests; measured latencies are printed.
A last test: with --no-respawn bringup says it will not restart a killed node, and the
rest of the graph keeps running and reports it.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from conftest import ROOT, Proc, executable

pytestmark = pytest.mark.integration

NS = '/str_live'
STALE = 'input_stale'
MONITOR = 'str_live/monitor: Fault monitor'
ESTIMATOR = 'str_live/estimator: Dynamic estimator'


def _level(s) -> int:
    return s.level[0] if isinstance(s.level, (bytes, bytearray)) else int(s.level)


def start_graph(model, tmp_path, name, *extra, ns=NS):
    weights, thresholds = model
    return Proc([executable('str_fault_monitor', 'bringup'), '--weights', weights,
                 '--thresholds', thresholds, '--namespace', ns, '--use-sim-time',
                 '--respawn-delay', '2', '-p', 'driver:loops:=0',
                 '-p', 'driver:publish_clock:=true', '-p', 'driver:start_delay:=1.0', *extra],
                tmp_path / f'{name}.log')


def child(graph: Proc, exe: str) -> int:
    """pid of the running node `exe` started by bringup."""
    pids = subprocess.run(['pgrep', '-P', str(graph.popen.pid)], capture_output=True,
                          text=True).stdout.split()
    for pid in pids:
        try:
            with open(f'/proc/{pid}/cmdline', 'rb') as fh:
                argv = fh.read().split(b'\0')
        except OSError:
            continue
        if any(a.endswith(f'/{exe}'.encode()) for a in argv):
            return int(pid)
    raise AssertionError(f'no running {exe} under bringup (children {pids})')


class Listener:
    """The in-test node: str/fault (with liveliness), str/norm_error, /diagnostics."""

    def __init__(self, ns=NS):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.event_handler import SubscriptionEventCallbacks
        from rclpy.executors import SingleThreadedExecutor
        from str_driver.rosutil import QOS_DIAGNOSTICS, QOS_FAULT, QOS_STREAM
        from str_msgs.msg import FaultEvent, NormError

        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node(f'test_liveness_{os.getpid()}_{ns.strip("/")}',
                                     context=self.ctx)
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.events, self.live, self.diag, self.norms = [], [], [], []
        self.node.create_subscription(
            FaultEvent, f'{ns}/str/fault', lambda m: self.events.append((time.monotonic(), m)),
            QOS_FAULT, event_callbacks=SubscriptionEventCallbacks(
                liveliness=lambda s: self.live.append((time.monotonic(), s.alive_count,
                                                       s.not_alive_count))))
        self.node.create_subscription(NormError, f'{ns}/str/norm_error',
                                      lambda m: self.norms.append(time.monotonic()), QOS_STREAM)
        self.node.create_subscription(
            DiagnosticArray, '/diagnostics',
            lambda m: self.diag.extend((time.monotonic(), s) for s in m.status),
            QOS_DIAGNOSTICS)

    def spin_until(self, pred, timeout, procs=()):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.ex.spin_once(timeout_sec=0.02)
            if pred():
                return True
            for p in procs:
                if not p.alive():
                    raise AssertionError(f'{p.argv[0]} exited:\n{p.output()[-3000:]}')
        return pred()

    def stale(self, kind, since):
        return [m for t, m in self.events if t >= since and m.profile == STALE
                and m.kind == kind]

    def statuses(self, name, since):
        return [s for t, s in self.diag if t >= since and s.name == name]

    def running(self, procs, n=20, timeout=40):
        """Norm errors flowing again (the whole chain works)."""
        start = len(self.norms)
        return self.spin_until(lambda: len(self.norms) >= start + n, timeout, procs)

    def close(self):
        import rclpy
        self.ex.remove_node(self.node)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)


@pytest.fixture(scope='module')
def graph(model, tmp_path_factory):
    tmp = tmp_path_factory.mktemp('liveness')
    ear = Listener()
    listener = Proc([sys.executable, ROOT / 'examples' / 'fault_listener.py', NS],
                    tmp / 'fault_listener.log')
    g = start_graph(model, tmp, 'bringup')
    try:
        assert ear.running([g], n=30, timeout=60), g.output()[-3000:]
        yield g, ear, listener
    finally:
        g.stop(signal.SIGINT, timeout=30)
        listener.stop()
        ear.close()


def _kill(g, exe):
    os.kill(child(g, exe), signal.SIGKILL)
    return time.monotonic()


def _kill_until_stale(g, ear, exe):
    """SIGKILL the graph's ``exe``; wait for input_stale DETECTED: (t_kill, its event)."""
    from str_msgs.msg import FaultEvent
    assert ear.running([g])
    t_kill = _kill(g, exe)
    assert ear.spin_until(lambda: ear.stale(FaultEvent.DETECTED, t_kill), 8, [g]), \
        g.output()[-3000:]
    t_det, det = next((t, m) for t, m in ear.events if t >= t_kill and m.profile == STALE)
    print(f'\n  {exe} killed -> input_stale DETECTED after {t_det - t_kill:.2f} s')
    return t_kill, det


def test_killed_driver_gives_input_stale_then_cleared(graph):
    from str_msgs.msg import FaultEvent

    g, ear, _ = graph
    t_kill, det = _kill_until_stale(g, ear, 'driver')
    assert det.kind == FaultEvent.DETECTED
    assert 'str/estimate' in det.detail and 'driver' in det.detail, det.detail
    assert 'str/state silent too' in det.detail, det.detail
    # the stated contract: 7 periods of Ts = 0.12 s, i.e. within 1 s
    assert det.statistic_threshold == pytest.approx(0.84) and det.statistic_threshold < 1.0
    assert det.statistic > det.statistic_threshold
    # /diagnostics ERROR from both watchers, with the reason (steady timer: /clock is dead)
    assert ear.spin_until(lambda: any(_level(s) == 2 and 'input stale' in s.message
                                      for s in ear.statuses(MONITOR, t_kill)), 5, [g])
    assert ear.spin_until(lambda: any(_level(s) == 2 and 'str/state' in s.message
                                      for s in ear.statuses(ESTIMATOR, t_kill)), 5, [g])
    mon = [s for s in ear.statuses(MONITOR, t_kill) if _level(s) == 2][0]
    assert mon.hardware_id == 'str_live'
    values = {kv.key: kv.value for kv in mon.values}
    assert values['input_stale'] == 'true' and STALE in values['active_faults']
    # bringup restarts the driver; samples flow again -> CLEARED
    assert ear.spin_until(lambda: ear.stale(FaultEvent.CLEARED, t_kill), 25, [g]), \
        g.output()[-3000:]
    out = g.output()
    assert 'node driver was killed by signal SIGKILL' in out and 'restarting driver' in out
    assert ear.running([g])


def test_killed_estimator_gives_input_stale_naming_it(graph):
    from str_msgs.msg import FaultEvent

    g, ear, _ = graph
    t_kill, det = _kill_until_stale(g, ear, 'estimator')
    assert 'str/state still flowing: the estimator stopped' in det.detail, det.detail
    assert ear.spin_until(lambda: any(_level(s) == 2 for s in ear.statuses(MONITOR, t_kill)),
                          5, [g])
    assert ear.spin_until(lambda: ear.stale(FaultEvent.CLEARED, t_kill), 25, [g]), \
        g.output()[-3000:]
    assert 'restarting estimator' in g.output()
    assert ear.running([g])


def test_killed_monitor_loses_liveliness_within_the_lease(graph):
    from str_driver.rosutil import FAULT_LEASE_S

    g, ear, listener = graph
    assert ear.running([g])
    assert ear.live and ear.live[-1][1] == 1, ear.live       # one alive writer
    t_kill = _kill(g, 'monitor')
    lost = lambda: [t for t, alive, _ in ear.live if t >= t_kill and alive == 0]  # noqa: E731
    assert ear.spin_until(lost, 8, [g]), ear.live
    print(f'\n  monitor killed -> liveliness lost after {lost()[0] - t_kill:.2f} s '
          f'(lease {FAULT_LEASE_S:g} s)')
    # restarted by bringup: alive again
    assert ear.spin_until(lambda: ear.live[-1][1] == 1, 25, [g]), ear.live
    # the example listener of another system printed all of it
    end = time.monotonic() + 10
    while time.monotonic() < end and 'liveliness REGAINED' not in \
            listener.output().split('liveliness LOST')[-1]:
        time.sleep(0.2)
    out = listener.output()
    assert f'{NS} liveliness LOST' in out, out
    assert f'{NS} DETECTED input_stale' in out and f'{NS} CLEARED input_stale' in out, out
    assert 'the driver' in out and 'the estimator stopped' in out, out


def test_no_respawn_says_so_and_the_rest_keeps_reporting(model, tmp_path):
    from str_msgs.msg import FaultEvent

    ear = Listener(ns='/str_nr')
    g = start_graph(model, tmp_path, 'no_respawn', '--no-respawn', ns='/str_nr')
    try:
        assert ear.running([g], n=20, timeout=60), g.output()[-3000:]
        t_kill = _kill(g, 'estimator')
        assert ear.spin_until(lambda: ear.stale(FaultEvent.DETECTED, t_kill), 8, [g]), \
            g.output()[-3000:]
        # the monitor keeps running and keeps reporting ERROR while nothing restarts it
        name = 'str_nr/monitor: Fault monitor'
        assert ear.spin_until(lambda: sum(_level(s) == 2 for s in ear.statuses(name, t_kill))
                              >= 3, 10, [g])
        assert ear.stale(FaultEvent.CLEARED, t_kill) == []
        out = g.output()
        assert 'NOT restarting it (--no-respawn)' in out, out[-3000:]
        assert 'restarting estimator' not in out
    finally:
        rc = g.stop(signal.SIGINT, timeout=30)
        ear.close()
    assert rc == 1, g.output()[-3000:]          # a node died and was left dead


def test_lost_estimates_show_as_warn_with_counts(launch, ros_node, model):
    """A gap in str/estimate (steps 40..49 never sent) is a WARN on /diagnostics that counts
    the lost samples, not only a log line."""
    from diagnostic_msgs.msg import DiagnosticArray
    from str_driver.rosutil import QOS_DIAGNOSTICS, QOS_STREAM
    from str_msgs.msg import StateEstimate

    from conftest import spin_until

    _, thresholds = model
    # stale_periods: this test stops its input at the end, which is not what it checks
    mon = launch('str_fault_monitor', 'monitor', params={'thresholds': str(thresholds),
                                                         'stale_periods': 10000})
    diag = []
    ros_node.create_subscription(
        DiagnosticArray, '/diagnostics',
        lambda m: diag.extend(s for s in m.status if s.name == 'monitor: Fault monitor'),
        QOS_DIAGNOSTICS)
    pub = ros_node.create_publisher(StateEstimate, 'str/estimate', QOS_STREAM)
    assert spin_until(ros_node, lambda: pub.get_subscription_count() >= 1, 20, [mon])
    spin_until(ros_node, lambda: False, 1.0, [mon])   # its reader sees our writer too
    for k in [*range(0, 40), *range(50, 100)]:
        m = StateEstimate()
        m.step = k
        m.in_domain = True
        pub.publish(m)
        ros_node.executor_for_test.spin_once(timeout_sec=0)
        time.sleep(0.005)

    def counted():
        return [s for s in diag if {kv.key: kv.value for kv in s.values}.get('samples') == '90']

    assert spin_until(ros_node, counted, 5, [mon]), [s.message for s in diag]
    values = {kv.key: kv.value for kv in counted()[-1].values}
    assert (values['gaps'], values['lost']) == ('1', '10'), values
    warn = [s for s in diag if _level(s) == 1 and '10 estimates lost in 1 gaps' in s.message]
    assert warn, [(s.level, s.message) for s in diag]
    assert 'gap in str/estimate: step 39 -> 50 (10 lost)' in mon.output()


def test_no_first_sample_is_stale_after_the_grace(launch, ros_node, model):
    """Nothing ever published: after startup_grace the estimator is ERROR and the monitor
    publishes input_stale DETECTED, saying it is still waiting for the first sample."""
    from diagnostic_msgs.msg import DiagnosticArray
    from str_driver.rosutil import QOS_DIAGNOSTICS, QOS_FAULT
    from str_msgs.msg import FaultEvent

    from conftest import spin_until

    weights, thresholds = model
    events, diag = [], []
    ros_node.create_subscription(FaultEvent, '/str_grace/str/fault', events.append, QOS_FAULT)
    ros_node.create_subscription(DiagnosticArray, '/diagnostics', lambda m: diag.extend(
        s for s in m.status if s.name.startswith('str_grace/')), QOS_DIAGNOSTICS)
    ns = ('-r', '__ns:=/str_grace')
    procs = [launch('str_fault_monitor', 'monitor', ros_args=ns,
                    params={'thresholds': str(thresholds), 'startup_grace': 2.0}),
             launch('str_dl_estimator', 'estimator', ros_args=ns,
                    params={'weights': str(weights), 'startup_grace': 2.0})]
    assert spin_until(ros_node, lambda: events, 20, procs), [p.output() for p in procs]
    ev = events[0]
    assert (ev.profile, ev.kind) == (STALE, FaultEvent.DETECTED)
    assert 'since start' in ev.detail and ev.statistic_threshold == 2.0, ev.detail
    assert spin_until(ros_node, lambda: any(
        s.name == 'str_grace/estimator: Dynamic estimator' and _level(s) == 2
        and 'since start' in s.message for s in diag), 5, procs)
