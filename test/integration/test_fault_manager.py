"""The real `fault_manager` executable over real DDS (docs/fault_management.md).

This test's node plays the robot's graph: it publishes str/state, str/estimate,
str/norm_error (sample time = step x 0.12 s, far faster than real time) and the monitor's
str/fault events, and it listens on str/faults as a UI would. Checked: a fault with two
profiles -> exactly one record, confirmed, freeze-frame filled from the estimate of the
detection sample, a black-box bag >= 25 s before and after the detection read back with
rosbags and mcap; an acknowledgement from this process is persisted and seen by
`faults list --json`; kill -9 and restart: every record once, ids continue; 100 faults in
10 s: no crash, every record stored, the storm policy applied, memory and disk bounded.
The whole graph (driver, estimator, monitor) feeding the manager: test_graph_e2e.py.
"""

from __future__ import annotations

import json
import os
import pathlib
import signal
import subprocess
import time

import numpy as np
import pytest

from conftest import call_service, executable, spin_until

pytestmark = pytest.mark.integration

TS = 0.12
ONSET = 400          # 48 s of sample time before the fault


class Robot:
    """The graph's publishers for one namespace, on the test's node."""

    def __init__(self, node, ns=''):
        from str_driver.rosutil import QOS_FAULT, QOS_STREAM
        from str_msgs.msg import FaultEvent, NormError, StateEstimate, TrunkState

        self.node = node
        p = (ns.rstrip('/') + '/') if ns else ''
        self.state = node.create_publisher(TrunkState, p + 'str/state', QOS_STREAM)
        self.est = node.create_publisher(StateEstimate, p + 'str/estimate', QOS_STREAM)
        self.norm = node.create_publisher(NormError, p + 'str/norm_error', QOS_STREAM)
        self.fault = node.create_publisher(FaultEvent, p + 'str/fault', QOS_FAULT)
        self.T = (TrunkState, StateEstimate, NormError, FaultEvent)

    def sample(self, k: int):
        TrunkState, StateEstimate, NormError, _ = self.T
        sec, nsec = divmod(int(round(k * TS * 1e9)), 10 ** 9)
        x = [float(k % 19), -1.0, 0.01 + 1e-5 * k, 0.02, 0.30]
        m = TrunkState()
        m.header.stamp.sec, m.header.stamp.nanosec = sec, nsec
        m.step, m.u1, m.u2 = k, x[0], x[1]
        m.tip.x, m.tip.y, m.tip.z = x[2], x[3], x[4]
        self.state.publish(m)
        e = StateEstimate()
        e.header = m.header
        e.step = k
        e.state = x
        e.estimate = [v + 1e-4 for v in x]
        e.error = [1e-4] * 5
        e.in_domain = True
        e.domain_mass = 1.0
        self.est.publish(e)
        n = NormError()
        n.header, n.step, n.profile = m.header, k, 'default'
        self.norm.publish(n)

    def event(self, k: int, profile: str, detected: bool = True):
        FaultEvent = self.T[3]
        m = FaultEvent()
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(int(round(k * TS * 1e9)), 10 ** 9)
        m.step, m.profile = k, profile
        m.kind = FaultEvent.DETECTED if detected else FaultEvent.CLEARED
        m.statistic, m.statistic_threshold = (24.0, 18.7) if detected else (1.0, 18.7)
        m.norm_error, m.threshold = [0.003, 0.002, 0.0007], [0.0028, 0.0047, 0.0014]
        m.detail = f'test {profile}'
        self.fault.publish(m)


def run_samples(node, robots, steps, events=(), per_spin=5, procs=()):
    """Publish samples of every robot in order; events {step: [(robot, profile, det)]}."""
    events = dict(events)
    for k in steps:
        for r in robots:
            r.sample(k)
        for robot, profile, det in events.get(k, ()):
            robot.event(k, profile, det)
        if k % per_spin == 0:
            spin_until(node, lambda: False, 0.004, procs)


def heard(node, robot, step, fm, robot_name='str', timeout=30.0) -> int:
    """Publish samples from ``step`` on until the manager's /diagnostics says it hears
    str/state of ``robot_name`` (its status not STALE); the next step to publish."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from str_driver.rosutil import QOS_DIAGNOSTICS
    ok = []
    name = f'fault_manager: Fault manager {robot_name}'
    sub = node.create_subscription(DiagnosticArray, '/diagnostics', lambda a: ok.extend(
        s for s in a.status if s.name == name and s.level != DiagnosticStatus.STALE),
        QOS_DIAGNOSTICS)
    end = time.monotonic() + timeout
    while not ok and time.monotonic() < end:
        robot.sample(step)
        step += 1
        spin_until(node, lambda: False, 0.02, [fm])
    node.destroy_subscription(sub)
    assert ok, f'the fault manager never heard str/state:\n{fm.output()[-2000:]}'
    return step


def manager(launch, tmp_path, name='fault_manager', **params):
    p = {'database': str(tmp_path / 'faults.sqlite'), 'stale_after': 30.0, **params}
    return launch('str_fault_monitor', 'fault_manager', params=p, name=name)


def wait_matched(node, pub_count, topic, timeout=20.0, procs=()):
    assert spin_until(node, lambda: node.count_subscribers(topic) >= pub_count, timeout, procs)


def faults_cli(tmp_path, *argv):
    p = subprocess.run([str(executable('str_fault_monitor', 'faults')), '--db',
                        str(tmp_path / 'faults.sqlite'), *argv], capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    return p.stdout


def stored(tmp_path, what='records', *args):
    """The database as the `faults` command reads it, without starting one (read-only):
    'records' (list --json), 'show' ID (show --json), 'nodes' (nodes --json)."""
    from str_fault_monitor.core.faultstore import FaultStore
    s = FaultStore(tmp_path / 'faults.sqlite', migrate=False, readonly=True)
    try:
        if what == 'records':
            return json.loads(json.dumps([r.as_dict() for r in s.records()]))
        if what == 'nodes':
            return s.node_events()
        rid = int(args[0])
        return {**s.get(rid).as_dict(), 'events': s.events(rid), 'history': s.history(rid)}
    finally:
        s.close()


def records_topic(node, got):
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from str_msgs.msg import FaultRecord
    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
    return node.create_subscription(FaultRecord, 'str/faults', got.append, qos)


def test_fault_record_freeze_frame_bag_ack_kill9_restart(launch, ros_node, tmp_path):
    from str_driver import bagio
    from str_msgs.srv import AcknowledgeFault

    got = []
    records_topic(ros_node, got)
    robot = Robot(ros_node)
    fm = manager(launch, tmp_path)
    for topic in ('str/state', 'str/estimate', 'str/norm_error', 'str/fault'):
        wait_matched(ros_node, 1, topic, procs=[fm])
    spin_until(ros_node, lambda: False, 1.0, [fm])
    # 48 s healthy, fast fires at 400 and default at 405 (a second profile), then 40 s more
    run_samples(ros_node, [robot], range(0, 740),
                {ONSET: [(robot, 'fast', True)], ONSET + 5: [(robot, 'default', True)],
                 ONSET + 40: [(robot, 'out_of_domain', True)]}, procs=[fm])

    # the isolator's final decision (latched, depth 1) names the kind, fills the scores
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from str_msgs.msg import FaultIsolation
    iso_pub = ros_node.create_publisher(FaultIsolation, 'str/fault_isolation', QoSProfile(
        depth=1, reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL))
    iso_pub.publish(FaultIsolation(detection_step=ONSET, mode_names=['healthy', 'motor'],
                                   scores=[80.0, 4.0], normalised=[9.0, 1.1], samples=16,
                                   decision='motor', confidence=0.99, decided_step=ONSET + 16,
                                   final=True))

    def bag_done():
        return any(m.id == 1 and m.bag_state.startswith('complete') for m in got) and \
            any(m.kind == 'motor' for m in got)
    assert spin_until(ros_node, bag_done, 30, [fm]), [(m.change, m.bag_state) for m in got]
    rec = [m for m in got if m.id == 1][-1]
    assert rec.state == 'confirmed' and rec.profiles == ['fast', 'default', 'out_of_domain']
    assert rec.freeze_profile == 'fast' and rec.freeze_statistic > rec.freeze_statistic_threshold
    assert rec.freeze_state_valid and rec.freeze_state[0] == float(ONSET % 19)
    assert rec.kind == 'motor' and list(rec.isolation_scores) == [80.0, 4.0]
    assert np.allclose(np.array(rec.freeze_estimate) - np.array(rec.freeze_state), 1e-4)
    assert {m.id for m in got} == {1}                       # exactly one record
    # the black box: >= 25 s before and after the detection, read by rosbags and by mcap
    bag = pathlib.Path(rec.bag_path)
    assert bag.name == 'fault_000001' and bag.parent == tmp_path / 'faults_blackbox'
    st = bagio.read_states(bag)
    t_det = ONSET * TS
    assert t_det - st.stamp[0] >= 25.0 and st.stamp[-1] - t_det >= 25.0, (st.stamp[0],
                                                                          st.stamp[-1])
    assert list(st.step) == list(range(st.step[0], st.step[-1] + 1))   # nothing lost
    from mcap.reader import make_reader
    (mcap_file,) = bag.glob('*.mcap')
    with open(mcap_file, 'rb') as f:
        topics = {ch.topic for _, ch, _ in make_reader(f).iter_messages()}
    assert {'/str/state', '/str/estimate', '/str/norm_error'} <= topics

    # acknowledge from this (another) process: persisted, published, seen offline
    client = ros_node.create_client(AcknowledgeFault, 'str/acknowledge_fault')
    req = AcknowledgeFault.Request(id=1, action=AcknowledgeFault.Request.ACKNOWLEDGE,
                                   who='ana', why='motor 3 checked')
    resp = call_service(ros_node, client, req, [fm])
    assert resp.accepted and resp.record.acknowledged_by == 'ana', resp.message
    again = call_service(ros_node, client, req, [fm])
    assert not again.accepted and 'already acknowledged by ana' in again.message
    unknown = call_service(ros_node, client, AcknowledgeFault.Request(
        id=42, action=1, who='ana', why=''), [fm])
    assert not unknown.accepted and 'no fault record 42' in unknown.message
    assert spin_until(ros_node, lambda: got[-1].acknowledged, 5, [fm])
    (listed,) = json.loads(faults_cli(tmp_path, 'list', '--json'))
    assert listed['acknowledged'] and listed['ack_by'] == 'ana' and \
        listed['ack_why'] == 'motor 3 checked'

    # a managed node's reload (str/node_events, latched) lands in the history, once
    from str_driver.rosutil import QOS_EVENTS
    from str_msgs.msg import NodeEvent
    ne = ros_node.create_publisher(NodeEvent, 'str/node_events', QOS_EVENTS)
    ev = NodeEvent(node='/monitor', kind=NodeEvent.RELOAD, transition='reload', state='active',
                   success=False, path='/t/bad.yaml', step=740, message='reload refused: x')
    ev.header.stamp.sec = 89
    ne.publish(ev)
    assert spin_until(ros_node, lambda: stored(tmp_path, 'nodes'), 10, [fm])

    # kill -9 mid-run, restart: the latched events come again and are not applied twice
    run_samples(ros_node, [robot], range(740, 760),
                {745: [(robot, p, False) for p in ('fast', 'default', 'out_of_domain')]},
                procs=[fm])
    assert spin_until(ros_node, lambda: got[-1].state == 'cleared', 10, [fm])
    os.killpg(fm.popen.pid, signal.SIGKILL)
    fm.popen.wait(10)
    before = stored(tmp_path)
    fm2 = manager(launch, tmp_path, name='fault_manager_again')
    # the killed manager's subscriptions stay in the graph until their lease ends, so a
    # subscriber count says nothing here: publish until the new one says it hears str/state
    k = heard(ros_node, robot, 760, fm2)
    spin_until(ros_node, lambda: False, 1.0, [fm2])         # the latched str/fault arrives
    run_samples(ros_node, [robot], range(k, k + 40), {k + 10: [(robot, 'fast', True)]},
                procs=[fm2])
    assert spin_until(ros_node, lambda: any(m.id == 2 for m in got), 15, [fm2])
    after = stored(tmp_path)
    assert [r['id'] for r in after] == [1, 2]               # none duplicated, ids continue
    assert after[0] == before[0]                            # the earlier record unchanged
    events = stored(tmp_path, 'show', 1)['events']
    assert len(events) == 6                                 # 3 DETECTED + 3 CLEARED, once
    # (the managers' own transitions are in the history too, as /fault_manager*)
    (node_event,) = [e for e in stored(tmp_path, 'nodes') if e['node'] == '/monitor']
    assert node_event['success'] is False

    # an acknowledgement written offline (the `faults` command) is published by the node
    faults_cli(tmp_path, 'acknowledge', '2', '--who', 'cli', '--why', 'from the shell')
    assert spin_until(ros_node, lambda: any(m.id == 2 and m.acknowledged_by == 'cli'
                                            for m in got), 5, [fm2])

    # kill -9 while fault 2's bag is being written: after a restart its record says so,
    # and what was flushed is readable (bagio's tolerant scan of a bag without metadata)
    assert after[1]['bag_state'].startswith('recording')
    spin_until(ros_node, lambda: False, 1.5, [fm2])         # one flush period
    os.killpg(fm2.popen.pid, signal.SIGKILL)
    fm2.popen.wait(10)
    fm3 = manager(launch, tmp_path, name='fault_manager_third')
    assert spin_until(ros_node, lambda: any(m.id == 2 and m.bag_state.startswith(
        'interrupted') for m in got), 20, [fm3])
    st2 = bagio.read_states(after[1]['bag_path'])   # the pre window, on disk at its opening
    assert st2.step[0] < k + 10 <= st2.step[-1]      # before and at the detection
    # a later change of that record keeps what the restart wrote into it
    k = heard(ros_node, robot, k + 40, fm3)
    run_samples(ros_node, [robot], range(k, k + 5), {k + 1: [(robot, 'fast', False)]},
                procs=[fm3])
    assert spin_until(ros_node, lambda: any(m.id == 2 and m.state == 'cleared' for m in got),
                      10, [fm3])
    rec2 = stored(tmp_path, 'show', 2)
    assert rec2['bag_state'].startswith('interrupted') and rec2['ack_by'] == 'cli'


def test_lifecycle_a_fault_sent_while_inactive_is_recorded_once_after_activate(
        launch, ros_node, tmp_path):
    """The manager driven over lifecycle_msgs: deactivate pauses recording (WARN with
    lifecycle_state on /diagnostics, a NodeEvent); a fault published meanwhile on the
    latched str/fault is no record until activate, then exactly one (the event stored
    once, the one from before the pause not again); cleanup closes the database."""
    from diagnostic_msgs.msg import DiagnosticArray
    from lifecycle_msgs.srv import ChangeState
    from str_driver.rosutil import QOS_DIAGNOSTICS, QOS_EVENTS
    from str_msgs.msg import NodeEvent

    got, diag, nev = [], [], []
    records_topic(ros_node, got)
    ros_node.create_subscription(DiagnosticArray, '/diagnostics', lambda a: diag.extend(
        s for s in a.status if s.name == 'fault_manager: Fault manager'), QOS_DIAGNOSTICS)
    ros_node.create_subscription(NodeEvent, 'str/node_events', nev.append, QOS_EVENTS)
    robot = Robot(ros_node)
    fm = manager(launch, tmp_path, confirm_samples=2)
    change = ros_node.create_client(ChangeState, '/fault_manager/change_state')

    def transition(label):
        assert spin_until(ros_node, change.service_is_ready, 20, [fm])
        req = ChangeState.Request()
        req.transition.label = label
        fut = change.call_async(req)        # once: a transition is not safe to repeat
        assert spin_until(ros_node, fut.done, 20, [fm]), f'no reply to {label}'
        return fut.result().success

    wait_matched(ros_node, 1, 'str/fault', procs=[fm])
    spin_until(ros_node, lambda: False, 0.5, [fm])
    run_samples(ros_node, [robot], range(0, 20), {5: [(robot, 'fast', True)],
                                                   8: [(robot, 'fast', False)]}, procs=[fm])
    assert spin_until(ros_node, lambda: any(m.id == 1 and m.state == 'cleared' for m in got),
                      10, [fm])
    assert transition('deactivate')
    t_pause = time.monotonic()
    run_samples(ros_node, [robot], range(20, 40), {25: [(robot, 'default', True)]},
                procs=[fm])
    spin_until(ros_node, lambda: False, 2.5, [fm])     # a diagnostics period, and more
    assert {m.id for m in got} == {1} and [r['id'] for r in stored(tmp_path)] == [1]
    paused = [s for s in diag if {kv.key: kv.value for kv in s.values}.get(
        'lifecycle_state') == 'inactive']
    assert paused and all(s.level == b'\x01' and 'not recording' in s.message
                          for s in paused), [(s.level, s.message) for s in diag[-3:]]
    assert any(e.node == '/fault_manager' and e.transition == 'deactivate' and e.success
               and 'not recording' in e.message for e in nev)
    assert time.monotonic() - t_pause > 2.0

    assert transition('activate')
    run_samples(ros_node, [robot], range(40, 60), procs=[fm])
    assert spin_until(ros_node, lambda: any(m.id == 2 for m in got), 10, [fm]), \
        fm.output()[-2000:]
    spin_until(ros_node, lambda: False, 1.0, [fm])
    recs = stored(tmp_path)
    assert [r['id'] for r in recs] == [1, 2]                # exactly one new record
    assert recs[1]['first_step'] == 25 and recs[1]['profiles'] == ['default']
    assert 'state' not in recs[1]['freeze'] and recs[1]['freeze']['profile'] == 'default'
    assert recs[0]['bag_state'].startswith('truncated') and 'deactivated' in \
        recs[0]['bag_state']                                # closed at the pause
    assert len(stored(tmp_path, 'show', 1)['events']) == 2    # not stored again
    assert len(stored(tmp_path, 'show', 2)['events']) == 1
    mine = [(e['transition'], e['state']) for e in stored(tmp_path, 'nodes')
            if e['node'] == '/fault_manager']
    assert ('deactivate', 'inactive') in mine and mine[-1] == ('activate', 'active'), mine

    # cleanup closes the database: its last connection gone, SQLite removes the WAL file
    wal = tmp_path / 'faults.sqlite-wal'
    assert wal.exists()
    assert transition('deactivate') and transition('cleanup')
    assert spin_until(ros_node, lambda: any(
        {kv.key: kv.value for kv in s.values}.get('lifecycle_state') == 'unconfigured'
        for s in diag), 5, [fm])
    assert not wal.exists() and fm.alive()


def test_a_bad_database_fails_configure_in_one_line_then_configures(launch, ros_node,
                                                                    tmp_path):
    """Started unconfigured, a database in a missing folder: configure over
    lifecycle_msgs answers false with one log line naming the file; the folder made, the
    next configure opens it and activate records."""
    from lifecycle_msgs.srv import ChangeState, GetState
    db = tmp_path / 'later' / 'faults.sqlite'
    fm = launch('str_fault_monitor', 'fault_manager', params={
        'database': str(db), 'start_state': 'unconfigured'})
    change = ros_node.create_client(ChangeState, '/fault_manager/change_state')
    get = ros_node.create_client(GetState, '/fault_manager/get_state')

    def transition(label):
        assert spin_until(ros_node, change.service_is_ready, 20, [fm])
        req = ChangeState.Request()
        req.transition.label = label
        fut = change.call_async(req)
        assert spin_until(ros_node, fut.done, 20, [fm]), f'no reply to {label}'
        return fut.result().success

    assert call_service(ros_node, get, GetState.Request(), [fm]).current_state.label == \
        'unconfigured'
    assert transition('configure') is False
    lines = [ln for ln in fm.output().splitlines() if 'configure failed' in ln]
    assert len(lines) == 1 and str(db) in lines[0], fm.output()
    assert not db.exists()
    db.parent.mkdir()
    assert transition('configure') and transition('activate')
    assert call_service(ros_node, get, GetState.Request(), [fm]).current_state.label == \
        'active'
    assert db.exists() and fm.alive()


def test_storm_of_100_faults_in_10_s(launch, ros_node, tmp_path):
    """Two robots; 50 DETECTED/CLEARED pairs each within 10 s of wall time. Policy here:
    max_open_captures 1, so robot a's first fault opens the only capture, a's later faults
    share it and b's faults get none (skipped, said in each record)."""
    got = []
    records_topic(ros_node, got)
    a, b = Robot(ros_node, '/ra'), Robot(ros_node, '/rb')
    fm = manager(launch, tmp_path, robots=['/ra', '/rb'], max_open_captures=1,
                 disk_budget_mb=5.0, confirm_samples=2)
    for ns in ('/ra', '/rb'):
        wait_matched(ros_node, 1, f'{ns}/str/fault', procs=[fm])
        wait_matched(ros_node, 1, f'{ns}/str/state', procs=[fm])
    spin_until(ros_node, lambda: False, 1.0, [fm])
    run_samples(ros_node, [a, b], range(0, 300), procs=[fm])
    rss0 = rss_kb(fm.popen.pid)
    t0 = time.monotonic()
    events = {}
    for i in range(50):                     # a fault every 4 samples per robot
        k = 300 + 4 * i
        for r in (a, b):
            events.setdefault(k, []).append((r, 'fast', True))
            events.setdefault(k + 2, []).append((r, 'fast', False))
    steps = range(300, 300 + 4 * 50 + 10)
    for k in steps:                          # spread over ~9 s of wall time
        run_samples(ros_node, [a, b], [k], events, per_spin=1, procs=[fm])
        spin_until(ros_node, lambda: False, max(0.0, t0 + (k - 300) * 0.043
                                                - time.monotonic()), [fm])
    assert time.monotonic() - t0 <= 10.5
    assert spin_until(ros_node, lambda: len({(m.robot, m.id) for m in got
                                              if m.state == 'cleared'}) >= 100, 30, [fm])
    assert fm.alive()
    recs = json.loads(faults_cli(tmp_path, 'list', '--json'))
    assert len(recs) == 100 and sorted(r['id'] for r in recs) == list(range(1, 101))
    by = {rb: [r for r in recs if r['robot'] == rb] for rb in ('ra', 'rb')}
    assert len(by['ra']) == len(by['rb']) == 50
    first = by['ra'][0]
    assert first['bag_state'].startswith('recording') and first['bag_path'].endswith(
        f'fault_{first["id"]:06d}')
    assert all(r['bag_state'].startswith('shared') and r['bag_path'] == first['bag_path']
               for r in by['ra'][1:])
    assert all(r['bag_state'].startswith('skipped') and 'max_open 1' in r['bag_state']
               for r in by['rb'])
    bb = tmp_path / 'faults_blackbox'
    assert [p.name for p in bb.iterdir()] == [f'fault_{first["id"]:06d}']
    size = sum(f.stat().st_size for f in bb.rglob('*') if f.is_file())
    assert size <= 5 * 1024 * 1024
    assert rss_kb(fm.popen.pid) - rss0 < 50_000, 'memory grew by > 50 MB in the storm'


def rss_kb(pid: int) -> int:
    for line in pathlib.Path(f'/proc/{pid}/status').read_text().splitlines():
        if line.startswith('VmRSS:'):
            return int(line.split()[1])
    return 0


def test_diagnostics_stale_semantics(launch, ros_node, tmp_path):
    """One status per robot, STALE while its str/state is silent; the summary follows the
    diagnostic aggregator: ERROR while one robot is stale, STALE once both are."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from str_driver.rosutil import QOS_DIAGNOSTICS

    seen = {}

    def on_diag(arr):
        for st in arr.status:
            if st.name.startswith('fault_manager: '):
                seen[st.name] = (st.level, st.message, time.monotonic())
    ros_node.create_subscription(DiagnosticArray, '/diagnostics', on_diag, QOS_DIAGNOSTICS)
    a = Robot(ros_node, '/da')
    fm = manager(launch, tmp_path, robots=['/da', '/db'], stale_after=0.6)
    wait_matched(ros_node, 1, '/da/str/state', procs=[fm])
    STALE, ERROR = DiagnosticStatus.STALE, DiagnosticStatus.ERROR
    name = 'fault_manager: Fault manager'
    t0 = time.monotonic()

    def fresh(key):
        return key in seen and seen[key][2] > t0 + 1.5
    k = 0
    while not (fresh(name) and fresh(name + ' da')) and time.monotonic() < t0 + 20:
        a.sample(k)
        k += 1
        spin_until(ros_node, lambda: False, 0.05, [fm])
    assert seen[name + ' da'][0] == DiagnosticStatus.OK, seen
    assert seen[name + ' db'][0] == STALE and 'no str/state yet' in seen[name + ' db'][1]
    assert seen[name][0] == ERROR and 'stale robots: db' in seen[name][1], seen[name]
    t1 = time.monotonic()                    # robot da stops too: every robot is stale
    assert spin_until(ros_node, lambda: seen[name][2] > t1 + 1.0 and seen[name][0] == STALE,
                      10, [fm]), seen[name]
    assert seen[name + ' da'][0] == STALE


@pytest.mark.parametrize('case', ['no folder', 'not sqlite', 'other sqlite', 'newer',
                                  'robots twice'])
def test_bad_database_or_robots_one_line_exit_2(tmp_path, case):
    import sqlite3

    from str_fault_monitor.core.faultstore import SCHEMA_VERSION, FaultStore
    db = tmp_path / 'faults.sqlite'
    extra = []
    if case == 'no folder':
        db = tmp_path / 'missing' / 'faults.sqlite'
    elif case == 'not sqlite':
        db.write_text('hello\n' * 200)
    elif case == 'other sqlite':
        sqlite3.connect(db).execute('CREATE TABLE t (x)').connection.commit()
    elif case == 'newer':
        FaultStore(db).close()
        c = sqlite3.connect(db)
        c.execute(f'PRAGMA user_version = {SCHEMA_VERSION + 1}')
        c.commit()
        c.close()
    else:
        extra = ['-p', "robots:=['/a', 'a']"]
    before = db.read_bytes() if db.exists() else None
    p = subprocess.run([str(executable('str_fault_monitor', 'fault_manager')), '--ros-args',
                        '-p', f'database:={db}', *extra], capture_output=True, text=True,
                       timeout=60)
    err = [line for line in p.stderr.splitlines() if line.strip()]
    assert p.returncode == 2 and len(err) == 1, p.stderr
    assert ('twice' in err[0]) if case == 'robots twice' else (str(db) in err[0]), err
    if before is not None:
        assert db.read_bytes() == before                  # nothing written to it


def test_demo_fault_through_the_whole_graph(model, tmp_path):
    """bringup as `make demo` runs it (simulator, motor fault at step 360, 6 loops, sim time
    x20, the fault manager on by default): exactly one fault record, confirmed, its
    freeze-frame filled, and its black-box bag >= 25 s before and after the detection on
    sample time, read by rosbags and by mcap."""
    from conftest import Proc

    from str_driver import bagio
    weights, thresholds = model
    db = tmp_path / 'faults.sqlite'
    g = Proc([executable('str_fault_monitor', 'bringup'), '--weights', weights,
              '--thresholds', thresholds, '--use-sim-time', '--fault-db', db,
              '-p', 'driver:fault:=motor', '-p', 'driver:seed:=7',
              '-p', 'driver:publish_clock:=true', '-p', 'driver:speedup:=20.0',
              '-p', 'driver:start_delay:=1.0', '-p', 'driver:wait_for_subscribers:=2',
              '-p', 'monitor:startup_grace:=60.0', '-p', 'estimator:startup_grace:=60.0'],
             tmp_path / 'bringup.log')
    assert g.wait(120) == 0, g.output()[-3000:]
    recs = json.loads(faults_cli(tmp_path, 'list', '--json'))
    trunk = [r for r in recs if r['channel'] == 'trunk']
    assert all(r['kind'] == 'input_stale' for r in recs if r['channel'] != 'trunk')
    assert len(trunk) == 1, recs
    (r,) = trunk
    assert r['state'] == 'confirmed' and r['robot'] == 'str' and r['first_step'] >= 360
    ff = r['freeze']
    assert ff['step'] == r['first_step'] and ff['statistic'] > ff['statistic_threshold']
    assert len(ff['state']) == len(ff['estimate']) == 5 and ff['state'][2] != 0.0
    assert r['bag_state'].startswith('complete'), r['bag_state']
    st = bagio.read_states(r['bag_path'])
    t_det = r['first_stamp']
    assert t_det - st.stamp[0] >= 25.0 and st.stamp[-1] - t_det >= 25.0
    from mcap.reader import make_reader
    (mcap_file,) = pathlib.Path(r['bag_path']).glob('*.mcap')
    with open(mcap_file, 'rb') as f:
        n = sum(1 for _, ch, _ in make_reader(f).iter_messages() if ch.topic == '/str/state')
    assert n == len(st.step)


def test_the_monitors_reloads_and_transitions_are_in_the_history(model, launch, ros_node,
                                                                  tmp_path):
    """The real monitor (a managed node): its start-up transitions and a refused and an
    accepted thresholds reload reach the fault manager's history over str/node_events."""
    from str_msgs.srv import ReloadThresholds

    _, thresholds = model
    bad = tmp_path / 'bad.yaml'
    bad.write_text('format_version: 2\nwindow: 120\nprofiles: {default: {threshold: [1]}}\n')
    fm = manager(launch, tmp_path)
    mon = launch('str_fault_monitor', 'monitor', params={'thresholds': str(thresholds),
                                                         'startup_grace': 60.0})
    client = ros_node.create_client(ReloadThresholds, 'str/reload_thresholds')
    refused = call_service(ros_node, client, ReloadThresholds.Request(path=str(bad)), [mon, fm])
    accepted = call_service(ros_node, client, ReloadThresholds.Request(path=str(thresholds)),
                            [mon, fm])
    assert not refused.ok and accepted.ok, (refused.message, accepted.message)

    def reloads():
        return [e for e in stored(tmp_path, 'nodes') if e['kind'] == 'reload']
    assert spin_until(ros_node, lambda: len(reloads()) == 2, 15, [mon, fm]), \
        stored(tmp_path, 'nodes')
    assert [(e['success'], e['path']) for e in reloads()] == [(False, str(bad)),
                                                              (True, str(thresholds))]
    assert reloads()[0]['message'] == refused.message
    lifecycle = [(e['transition'], e['state']) for e in stored(tmp_path, 'nodes')
                 if e['kind'] == 'lifecycle' and e['node'] == '/monitor']
    assert ('activate', 'active') in lifecycle, lifecycle
