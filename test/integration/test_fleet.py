"""The installed `fleet` host: 5 robots' estimators and monitors in one process over real
DDS; a fault in one robot gives events in its namespace only, at the offline step; bad
samples of another robot do not stop anyone.  Both pipelines: direct (the default: the
estimator hands each estimate to the monitor in process) and dds (str/estimate between
them)."""

import math

import numpy as np
import pytest

from conftest import BAGS, offline_detection, spin_until

pytestmark = pytest.mark.integration

ROBOTS = 5
FAULTY = 2            # robot_02 replays motor_trial1 (fault from step 360)
BAD = 4               # robot_04 gets three NaN samples (rejected by its estimator)
STEPS = 420


def _states(bag):
    from str_driver import bagio
    return bagio.read_states(bag)


@pytest.mark.parametrize('pipeline', ['direct', 'dds'])
def test_five_robots_fault_in_one_namespace_only(launch, ros_node, model, tmp_path, pipeline):
    from str_driver.rosutil import QOS_FAULT, QOS_STREAM
    from str_msgs.msg import FaultEvent, NormError, TrunkState

    weights, thresholds = model
    # liveness is not under test here (test_liveness.py): no input_stale while the test
    # waits for discovery -- one parameters file for every robot's nodes
    params = tmp_path / 'fleet.yaml'
    params.write_text('/**:\n  ros__parameters:\n    startup_grace: 3600.0\n'
                      '    stale_periods: 100000\n')
    host = launch('str_fault_monitor', 'fleet', '--robots', str(ROBOTS), '--weights',
                  str(weights), '--thresholds', str(thresholds), '--params-file', str(params),
                  '--pipeline', pipeline)
    bags = [BAGS / f'healthy_val_{11 + i:02d}' for i in range(ROBOTS)]
    bags[FAULTY] = BAGS / 'motor_trial1'
    runs = [_states(b) for b in bags]
    ns = [f'/robot_{i:02d}' for i in range(ROBOTS)]
    pubs = [ros_node.create_publisher(TrunkState, f'{n}/str/state', QOS_STREAM) for n in ns]
    events = {n: [] for n in ns}
    norms = {n: [] for n in ns}
    subs = []
    for n in ns:
        ros_node.create_subscription(FaultEvent, f'{n}/str/fault',
                                     lambda m, n=n: events[n].append(m), QOS_FAULT)
        subs.append(ros_node.create_subscription(
            NormError, f'{n}/str/norm_error', lambda m, n=n: norms[n].append(m.step),
            QOS_STREAM))
    # every robot's estimator subscribed to its str/state, and we to theirs (matched, not
    # only in the graph); with --pipeline dds the monitor to the estimator's str/estimate
    # too (direct: in process)
    assert spin_until(ros_node, lambda: all(p.get_subscription_count() >= 1 for p in pubs)
                      and all(s.get_publisher_count() >= 1 for s in subs)
                      and all(ros_node.count_publishers(f'{n}/str/norm_error') >= 1
                              and (pipeline == 'direct'
                                   or ros_node.count_subscribers(f'{n}/str/estimate') >= 1)
                              for n in ns), 60, [host]), (
        [p.get_subscription_count() for p in pubs],
        [ros_node.count_publishers(f'{n}/str/norm_error') for n in ns])
    ex = ros_node.executor_for_test
    for k in range(STEPS):
        for i, (p, s) in enumerate(zip(pubs, runs)):
            m = TrunkState()
            m.header.stamp.sec, m.header.stamp.nanosec = divmod(int(round(s.stamp[k] * 1e9)),
                                                                1_000_000_000)
            m.header.frame_id = s.frame_id
            m.step = int(s.step[k])
            m.u1, m.u2 = float(s.X[k, 0]), float(s.X[k, 1])
            m.tip.x, m.tip.y, m.tip.z = (float(v) for v in s.X[k, 2:5])
            if i == BAD and 100 <= k < 103:
                m.tip.x = math.nan
            p.publish(m)
        ex.spin_once(timeout_sec=0.002)
    want = {n: STEPS - (3 if i == BAD else 0) for i, n in enumerate(ns)}
    assert spin_until(ros_node, lambda: all(len(norms[n]) >= want[n] for n in ns), 120,
                      [host]), {n: len(v) for n, v in norms.items()}
    spin_until(ros_node, lambda: False, 1.0)          # late events, if any
    assert host.alive(), host.output()[-3000:]
    assert {n: len(v) for n, v in norms.items()} == want
    assert 100 not in norms[ns[BAD]] and 103 in norms[ns[BAD]]
    # the fault: DETECTED in robot_02 only, at the step (and profile) of the offline pipeline
    ref = offline_detection(weights, thresholds, bags[FAULTY])
    assert ref is not None and ref.step < STEPS
    got = [e for e in events[ns[FAULTY]] if e.kind == 1]
    assert got, host.output()[-3000:]
    assert (got[0].step, got[0].profile) == (ref.step, ref.profile)
    for i, n in enumerate(ns):
        if i != FAULTY:
            assert events[n] == [], (n, [(e.profile, e.step) for e in events[n]])
    assert np.all(np.diff(norms[ns[0]]) == 1)


def test_fleet_bad_arguments_one_line(launch):
    host = launch('str_fault_monitor', 'fleet', '--robots', '0', '--weights', 'x.npz',
                  '--thresholds', 'y.yaml')
    assert host.wait(30) == 2
    assert host.output().strip().splitlines()[-1] == \
        'fleet: error: --robots must be in 1..1000, got 0'
    host = launch('str_fault_monitor', 'fleet', '--robots', '2', '--weights',
                  '/nonexistent/w.npz', '--thresholds', 'y.yaml')
    assert host.wait(60) == 2
    assert 'fleet: error:' in host.output() and 'w.npz' in host.output()


@pytest.mark.parametrize('pipeline', ['direct', 'dds'])
def test_fleet_liveness_and_diagnostics_per_robot(launch, ros_node, model, tmp_path, pipeline):
    """Every node's /diagnostics status appears (direct: from the host's shared timer);
    one robot's silent str/state gives input_stale DETECTED in its namespace only, naming
    the driver, ERROR in its monitor's status, and CLEARED when it flows again."""
    from diagnostic_msgs.msg import DiagnosticArray
    from str_driver.rosutil import QOS_DIAGNOSTICS, QOS_FAULT, QOS_STREAM
    from str_msgs.msg import FaultEvent, NormError, TrunkState

    weights, thresholds = model
    params = tmp_path / 'fleet.yaml'
    params.write_text('/**:\n  ros__parameters:\n    startup_grace: 3600.0\n')
    host = launch('str_fault_monitor', 'fleet', '--robots', '2', '--weights', str(weights),
                  '--thresholds', str(thresholds), '--params-file', str(params),
                  '--pipeline', pipeline)
    ns = ['/robot_00', '/robot_01']
    run = _states(BAGS / 'healthy_val_11')
    pubs = [ros_node.create_publisher(TrunkState, f'{n}/str/state', QOS_STREAM) for n in ns]
    events = {n: [] for n in ns}
    norms = {n: [] for n in ns}
    status = {}
    for n in ns:
        ros_node.create_subscription(FaultEvent, f'{n}/str/fault',
                                     lambda m, n=n: events[n].append(m), QOS_FAULT)
        ros_node.create_subscription(NormError, f'{n}/str/norm_error',
                                     lambda m, n=n: norms[n].append(m.step), QOS_STREAM)

    def on_diag(arr):
        for s in arr.status:
            status.setdefault(s.name, []).append(s)

    ros_node.create_subscription(DiagnosticArray, '/diagnostics', on_diag, QOS_DIAGNOSTICS)
    assert spin_until(ros_node, lambda: all(p.get_subscription_count() >= 1 for p in pubs)
                      and all(ros_node.count_publishers(f'{n}/str/norm_error') >= 1
                              for n in ns), 60, [host])
    k = 0

    def send(which):
        nonlocal k
        for i in which:
            m = TrunkState()
            m.header.frame_id = run.frame_id
            m.step = k
            m.u1, m.u2 = float(run.X[k, 0]), float(run.X[k, 1])
            m.tip.x, m.tip.y, m.tip.z = (float(v) for v in run.X[k, 2:5])
            pubs[i].publish(m)
        k += 1
        spin_until(ros_node, lambda: False, 0.1)

    for _ in range(20):
        send((0, 1))
    assert spin_until(ros_node, lambda: all(len(norms[n]) >= 20 for n in ns), 30, [host])
    names = [f'{n.strip("/")}/{node}: {task}' for n in ns for node, task in
             (('estimator', 'Dynamic estimator'), ('monitor', 'Fault monitor'))]
    assert spin_until(ros_node, lambda: all(x in status for x in names), 10, [host]), \
        sorted(status)
    # robot_01's str/state stops, robot_00's flows on
    stale = [e for e in events[ns[1]] if e.profile == 'input_stale']
    for _ in range(40):
        send((0,))
        stale = [e for e in events[ns[1]] if e.profile == 'input_stale']
        if stale:
            break
    assert stale and stale[0].kind == FaultEvent.DETECTED, host.output()[-3000:]
    assert 'silent too' in stale[0].detail, stale[0].detail
    mon1 = f'{ns[1].strip("/")}/monitor: Fault monitor'
    n_before = len(status[mon1])

    def mon1_error():
        return any(s.level == b'\x02' and 'input stale' in s.message
                   for s in status[mon1][n_before:])
    for _ in range(50):           # robot_00 keeps flowing while we wait (up to 1 s apart)
        if mon1_error():
            break
        send((0,))
    assert mon1_error(), [s.message for s in status[mon1][-3:]]
    assert events[ns[0]] == []
    for _ in range(5):
        send((0, 1))
    assert spin_until(ros_node, lambda: [e.kind for e in events[ns[1]]
                                         if e.profile == 'input_stale'][-1:] ==
                      [FaultEvent.CLEARED], 10, [host]), events[ns[1]]
    assert events[ns[0]] == [] and host.alive()


def test_shares_split_evenly():
    from str_fault_monitor.nodes.fleet import shares
    ns = [f'/r{i}' for i in range(7)]
    assert shares(ns, 2) == [ns[:4], ns[4:]]
    assert shares(ns, 3) == [ns[:3], ns[3:5], ns[5:]]
    assert shares(ns[:1], 4) == [ns[:1]]
    assert sum(shares(ns, 7), []) == ns


def test_fleet_processes_split_the_robots(launch, ros_node, model, tmp_path):
    """--processes 2: three robots over two child hosts, every robot's norm errors come,
    Ctrl-C stops them all with exit 0; --processes 0 is refused in one line."""
    import os
    import signal

    from str_driver.rosutil import QOS_STREAM
    from str_msgs.msg import NormError, TrunkState

    weights, thresholds = model
    params = tmp_path / 'fleet.yaml'
    params.write_text('/**:\n  ros__parameters:\n    startup_grace: 3600.0\n'
                      '    stale_periods: 100000\n')
    host = launch('str_fault_monitor', 'fleet', '--robots', '3', '--processes', '2',
                  '--weights', str(weights), '--thresholds', str(thresholds),
                  '--params-file', str(params))
    ns = [f'/robot_{i:02d}' for i in range(3)]
    run = _states(BAGS / 'healthy_val_12')
    pubs = [ros_node.create_publisher(TrunkState, f'{n}/str/state', QOS_STREAM) for n in ns]
    norms = {n: [] for n in ns}
    subs = [ros_node.create_subscription(NormError, f'{n}/str/norm_error',
                                         lambda m, n=n: norms[n].append(m.step), QOS_STREAM)
            for n in ns]
    # matched both ways as far as this node can see: its writers to the estimators, its
    # readers to the monitors (the graph's count alone can come before the match)
    assert spin_until(ros_node, lambda: all(p.get_subscription_count() >= 1 for p in pubs)
                      and all(s.get_publisher_count() >= 1 for s in subs), 60, [host])
    # two host processes (children of the one started), not one
    kids = open(f'/proc/{host.popen.pid}/task/{host.popen.pid}/children').read().split()
    assert len(kids) == 2, kids
    # The monitor's writer may match this node's reader a moment after the reader matched
    # it; what is tested is that every robot's norm errors come, so the states go on (one
    # loop at most) until each robot has sent 30.
    for k in range(len(run.X)):
        if all(len(v) >= 30 for v in norms.values()):
            break
        for p in pubs:
            m = TrunkState()
            m.step = k
            m.u1, m.u2 = float(run.X[k, 0]), float(run.X[k, 1])
            m.tip.x, m.tip.y, m.tip.z = (float(v) for v in run.X[k, 2:5])
            p.publish(m)
        spin_until(ros_node, lambda: False, 0.01)
    assert spin_until(ros_node, lambda: all(len(v) >= 30 for v in norms.values()), 60,
                      [host]), {n: len(v) for n, v in norms.items()}
    # nothing lost once a robot's norm errors started: its steps are consecutive
    for n, v in norms.items():
        assert v == list(range(v[0], v[0] + len(v))), (n, v[:40])
    assert {n: v for n, v in norms.items()} == {n: list(range(30)) for n in ns}
    os.kill(host.popen.pid, signal.SIGINT)         # the parent only: it forwards
    assert host.wait(30) == 0, host.output()[-3000:]
    for k in kids:
        assert not os.path.exists(f'/proc/{k}') or \
            open(f'/proc/{k}/stat').read().split()[2] == 'Z'
    bad = launch('str_fault_monitor', 'fleet', '--robots', '2', '--processes', '0',
                 '--weights', 'x.npz', '--thresholds', 'y.yaml')
    assert bad.wait(30) == 2
    assert bad.output().strip().splitlines()[-1] == \
        'fleet: error: --processes must be in 1..16, got 0'


def test_root_namespace_is_the_plain_graph_in_one_process(launch, ros_node, model, tmp_path):
    """`fleet --namespaces /`: one robot on the plain topics (str/state in, str/norm_error
    and str/fault out), the fault at the offline step, in one process; --processes > 1
    with it is one line."""
    from str_driver.rosutil import QOS_FAULT, QOS_STREAM
    from str_msgs.msg import FaultEvent, NormError, TrunkState

    weights, thresholds = model
    bad = launch('str_fault_monitor', 'fleet', '--namespaces', '/', '--processes', '2',
                 '--weights', str(weights), '--thresholds', str(thresholds))
    assert bad.wait(30) == 2
    assert bad.output().strip().splitlines()[-1].startswith(
        'fleet: error: --namespaces / is one robot in the root namespace')
    params = tmp_path / 'fleet.yaml'
    params.write_text('/**:\n  ros__parameters:\n    startup_grace: 3600.0\n'
                      '    stale_periods: 100000\n')
    host = launch('str_fault_monitor', 'fleet', '--namespaces', '/', '--weights',
                  str(weights), '--thresholds', str(thresholds), '--params-file', str(params))
    s = _states(BAGS / 'motor_trial1')
    pub = ros_node.create_publisher(TrunkState, '/str/state', QOS_STREAM)
    events, norms = [], []
    ros_node.create_subscription(FaultEvent, '/str/fault', events.append, QOS_FAULT)
    sub = ros_node.create_subscription(NormError, '/str/norm_error',
                                       lambda m: norms.append(m.step), QOS_STREAM)
    assert spin_until(ros_node, lambda: pub.get_subscription_count() >= 1 and
                      sub.get_publisher_count() >= 1, 60, [host]), host.output()[-2000:]
    ex = ros_node.executor_for_test
    for k in range(STEPS):
        m = TrunkState()
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(int(round(s.stamp[k] * 1e9)),
                                                            1_000_000_000)
        m.step = int(s.step[k])
        m.u1, m.u2 = float(s.X[k, 0]), float(s.X[k, 1])
        m.tip.x, m.tip.y, m.tip.z = (float(v) for v in s.X[k, 2:5])
        pub.publish(m)
        ex.spin_once(timeout_sec=0.002)
    assert spin_until(ros_node, lambda: len(norms) >= STEPS, 120, [host]), len(norms)
    spin_until(ros_node, lambda: False, 1.0)
    assert norms == list(range(STEPS))
    ref = offline_detection(weights, thresholds, BAGS / 'motor_trial1')
    got = [e for e in events if e.kind == 1]
    assert got and (got[0].step, got[0].profile) == (ref.step, ref.profile), host.output()
