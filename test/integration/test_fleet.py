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
    for n in ns:
        ros_node.create_subscription(FaultEvent, f'{n}/str/fault',
                                     lambda m, n=n: events[n].append(m), QOS_FAULT)
        ros_node.create_subscription(NormError, f'{n}/str/norm_error',
                                     lambda m, n=n: norms[n].append(m.step), QOS_STREAM)
    # every robot's estimator subscribed to its str/state, and we to theirs; with
    # --pipeline dds the monitor to the estimator's str/estimate too (direct: in process)
    assert spin_until(ros_node, lambda: all(p.get_subscription_count() >= 1 for p in pubs)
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
