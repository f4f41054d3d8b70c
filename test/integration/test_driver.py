"""The `driver` node over real DDS: simulator + `record`, the inject service, diagnostics,
and the firmata backend end to end against an emulated StandardFirmata board."""

import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

from conftest import BAGS, call_service, spin_until

pytestmark = pytest.mark.integration

RELIABLE = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
LATCHED = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


def _wait_matched(node, pub_or_sub, timeout=15.0):
    getter = (pub_or_sub.get_subscription_count if hasattr(pub_or_sub, 'get_subscription_count')
              else pub_or_sub.get_publisher_count)
    return spin_until(node, lambda: getter() > 0, timeout)


def test_driver_two_loops_recorded(launch, ros_node, tmp_path):
    """driver (sim, 2 loops, sim time x10) recorded by `record`: every sample, in order."""
    from str_driver import bagio
    from str_msgs.msg import TrunkState

    bag = tmp_path / 'two_loops'
    rec = launch('str_driver', 'record', params={'output': str(bag)})
    got = []
    ros_node.create_subscription(TrunkState, 'str/state', got.append, RELIABLE)
    drv = launch('str_driver', 'driver', params={
        'loops': 2, 'speedup': 10.0, 'publish_clock': True, 'start_delay': 5.0, 'seed': 3})
    assert drv.wait(60) == 0, drv.output()
    spin_until(ros_node, lambda: len(got) >= 240, 10)
    time.sleep(1.0)  # let the recorder take the last messages
    assert rec.stop() == 0
    s = bagio.read_states(bag)
    assert s.n == 240, f'bag holds {s.n} samples, expected 240'
    assert list(s.step) == list(range(240))
    np.testing.assert_allclose(np.diff(s.stamp), 0.12, atol=1e-6)  # float s since epoch
    inj = bagio.read_fault_injections(bag)
    assert inj and inj[0].step == 0 and inj[0].fault == 0
    # `simulate` writes the same topics with the same types as `record` from a live graph
    sim = bagio.bag_topics(BAGS / 'healthy_train')
    live = bagio.bag_topics(bag)
    assert {t: v[0] for t, v in sim.items()} == {t: live[t][0] for t in sim}
    # what the recorder stored is what a live subscriber saw
    assert [m.step for m in got[:240]] == list(range(240))
    assert s.X[10, 2] == pytest.approx(got[10].tip.x, abs=0)


def test_inject_service_and_diagnostics(launch, ros_node):
    from str_msgs.msg import FaultInjection
    from str_msgs.srv import InjectFault

    inj, diags = [], []
    ros_node.create_subscription(FaultInjection, 'str/fault_injection', inj.append, LATCHED)
    ros_node.create_subscription(DiagnosticArray, '/diagnostics', diags.append, 10)
    drv = launch('str_driver', 'driver', params={'speedup': 5.0, 'publish_clock': True})
    cli = ros_node.create_client(InjectFault, 'str/inject_fault')

    def call(**kw):
        return call_service(ros_node, cli, InjectFault.Request(**kw), [drv])

    bad = call(fault=9)
    assert not bad.accepted and 'unknown fault' in bad.message
    bad = call(fault=1, detail='magnitude=-1')
    assert not bad.accepted and 'magnitude' in bad.message
    bad = call(fault=1, detail='colour=red')
    assert not bad.accepted and 'colour' in bad.message
    # magnitudes beyond the stated physical range (1e308 would make the simulator NaN)
    bad = call(fault=1, detail='magnitude=1e308')
    assert not bad.accepted and 'physical range' in bad.message, bad.message
    bad = call(fault=2, detail='magnitude=501')
    assert not bad.accepted and 'physical range' in bad.message, bad.message
    ok = call(fault=InjectFault.Request.MOTOR_SHUTDOWN, detail='location=3')
    assert ok.accepted, ok.message
    assert spin_until(ros_node, lambda: any(m.fault == 4 for m in inj), 10, [drv])
    assert spin_until(ros_node, lambda: any(
        d.status and d.status[0].name.endswith('driver') for d in diags), 10, [drv])
    values = {kv.key: kv.value for kv in diags[-1].status[0].values}
    assert values['backend'] == 'sim' and int(values['samples']) > 0


def test_invalid_parameters_refused(launch):
    p = launch('str_driver', 'driver', params={'backend': 'robot'})
    assert p.wait(30) == 2
    assert 'backend' in p.output() and 'one of' in p.output()
    p = launch('str_driver', 'driver', params={'speedup': 4.0})
    assert p.wait(30) == 2
    assert 'publish_clock' in p.output()


def test_firmata_backend_end_to_end(launch, ros_node):
    """One loop on an emulated StandardFirmata board: pulses == commanded steps per motor;
    the tip comes from the mocap PoseStamped; a stale tracker stops the samples."""
    from str_driver.firmata_emulator import FirmataEmulator
    from str_msgs.msg import TrunkState

    emu = FirmataEmulator().start()
    try:
        states = []
        diags = []
        ros_node.create_subscription(TrunkState, 'str/state', states.append, RELIABLE)
        ros_node.create_subscription(DiagnosticArray, '/diagnostics', diags.append, 10)
        pose_pub = ros_node.create_publisher(PoseStamped, 'mocap/tip_pose', 10)
        drv = launch('str_driver', 'driver', params={
            'backend': 'firmata', 'port': emu.port, 'reset_wait': 0.1, 'loops': 1,
            'sample_period': 0.05, 'start_delay': 3.0, 'tracker_timeout': 0.3})
        t_end = time.monotonic() + 60
        k = 0
        while drv.alive() and time.monotonic() < t_end:
            msg = PoseStamped()
            msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = 0.01, -0.02, 0.29
            pose_pub.publish(msg)
            k += 1
            ros_node.executor_for_test.spin_once(timeout_sec=0.01)
        assert drv.wait(5) == 0, drv.output()
        spin_until(ros_node, lambda: len(states) >= 120, 5)
        assert [m.step for m in states] == list(range(120))
        assert all((m.tip.x, m.tip.y, m.tip.z) == (0.01, -0.02, 0.29) for m in states)
        time.sleep(0.3)
        # pulses counted by the emulated board, per motor and direction
        u = np.array([(m.u1, m.u2) for m in states])
        log = emu.pulse_log
        for motor, col, sign in ((1, 0, 1), (3, 0, -1), (2, 1, 1), (4, 1, -1)):
            cmd = sign * u[:, col]
            pulls = sum(1 for _, mm, s in log if mm == motor and s > 0)
            releases = sum(1 for _, mm, s in log if mm == motor and s < 0)
            assert pulls == int(cmd[cmd > 0].sum()), f'motor {motor} pull pulses'
            assert releases == int(-cmd[cmd < 0].sum()), f'motor {motor} release pulses'
        assert sum(abs(v) for v in u.ravel()) > 0
    finally:
        emu.stop()


def test_firmata_stale_tracker_gives_error_and_no_samples(launch, ros_node):
    from str_driver.firmata_emulator import FirmataEmulator
    from str_msgs.msg import TrunkState

    emu = FirmataEmulator().start()
    try:
        states, diags = [], []
        ros_node.create_subscription(TrunkState, 'str/state', states.append, RELIABLE)
        ros_node.create_subscription(DiagnosticArray, '/diagnostics', diags.append, 10)
        drv = launch('str_driver', 'driver', params={
            'backend': 'firmata', 'port': emu.port, 'reset_wait': 0.1})
        assert spin_until(ros_node, lambda: any(
            d.status and d.status[0].level == b'\x02' and 'tracker' in d.status[0].message
            for d in diags), 20, [drv])
        assert states == [], 'no samples may be fabricated without the tracker'
        # fault injection is for the simulator only
        from str_msgs.srv import InjectFault
        cli = ros_node.create_client(InjectFault, 'str/inject_fault')
        res = call_service(ros_node, cli, InjectFault.Request(fault=1), [drv])
        assert not res.accepted and 'simulator' in res.message
    finally:
        emu.stop()


def test_firmata_missing_port_is_a_clear_error(launch):
    p = launch('str_driver', 'driver', params={'backend': 'firmata',
                                               'port': '/dev/does-not-exist'})
    rc = p.wait(30)
    assert rc != 0
    assert '/dev/does-not-exist' in p.output()


@pytest.mark.parametrize('exe, param', [('driver', 'pins'), ('record', 'topics')])
def test_empty_list_parameter_one_line_exit_2(launch, tmp_path, exe, param):
    """`pins:=[]` / `topics:=[]`: one line naming the parameter, exit 2, no traceback."""
    p = launch('str_driver', exe, ros_args=['-p', f'{param}:=[]'], name=f'{exe}_empty')
    assert p.wait(30) == 2, p.output()
    out = p.output()
    assert 'Traceback' not in out, out
    lines = [ln for ln in out.splitlines() if 'error' in ln.lower()]
    assert len(lines) == 1 and f"parameter '{param}' is an empty list" in lines[0], out


def test_non_finite_simulator_output_stops_with_error(ros_node):
    """A simulator that produces a non-finite tip (here: its measure() is made
    to return NaN) stops sampling with ERROR diagnostics and publishes nothing non-finite.
    The driver is a real node in this process (its own context), listened to over DDS."""
    import math

    import numpy as np
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from str_driver.driver_node import DriverNode
    from str_msgs.msg import TrunkState

    rclpy.init(args=['--ros-args', '-r', '__node:=driver_nan'])    # the default context
    states, diags = [], []
    ros_node.create_subscription(TrunkState, 'str/state', states.append, 100)
    ros_node.create_subscription(DiagnosticArray, '/diagnostics', lambda m: diags.extend(
        s for s in m.status if s.name.endswith('driver')), 10)
    drv = DriverNode()
    ex = SingleThreadedExecutor()
    ex.add_node(drv)
    try:
        good = drv.sim.measure
        calls = []

        def measure():
            calls.append(1)
            return good() if len(calls) <= 3 else np.array([np.nan, 0.0, 0.0])

        drv.sim.measure = measure
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and not any(d.level == b'\x02' for d in diags):
            ex.spin_once(timeout_sec=0.05)
            ros_node.executor_for_test.spin_once(timeout_sec=0.05)
        assert any(d.level == b'\x02' and 'non-finite' in d.message for d in diags), diags
        for _ in range(10):
            ex.spin_once(timeout_sec=0.05)
            ros_node.executor_for_test.spin_once(timeout_sec=0.05)
        assert drv.samples == 3 and drv.k == 3 and drv.exit_code == 1
        assert all(math.isfinite(m.tip.x) for m in states)
        assert len(calls) == 4                    # sampling stopped at the bad sample
    finally:
        ex.remove_node(drv)
        drv.destroy_node()
        rclpy.try_shutdown()


def test_firmata_out_of_bound_poses_rejected(launch, ros_node):
    """Tracker poses outside the workspace box (|tip| <= 10 m) or NaN are not
    measurements: no sample from them, counted in rejected_poses, tracker goes stale."""
    from str_driver.firmata_emulator import FirmataEmulator
    from str_msgs.msg import TrunkState

    emu = FirmataEmulator().start()
    try:
        states, diags = [], []
        ros_node.create_subscription(TrunkState, 'str/state', states.append, RELIABLE)
        ros_node.create_subscription(DiagnosticArray, '/diagnostics', diags.append, 10)
        pose_pub = ros_node.create_publisher(PoseStamped, 'mocap/tip_pose', 10)
        drv = launch('str_driver', 'driver', params={
            'backend': 'firmata', 'port': emu.port, 'reset_wait': 0.1,
            'sample_period': 0.05, 'tracker_timeout': 0.3})

        def rejected():
            for d in reversed(diags):
                if d.status and d.status[0].name.endswith('driver'):
                    v = {kv.key: kv.value for kv in d.status[0].values}
                    return int(v.get('rejected_poses', 0)), d.status[0]
            return 0, None

        t_end = time.monotonic() + 20
        i = 0
        while time.monotonic() < t_end and rejected()[0] < 20:
            msg = PoseStamped()
            msg.pose.position.x = (1e307, float('nan'), 10.5)[i % 3]
            msg.pose.position.z = 0.29
            pose_pub.publish(msg)
            i += 1
            ros_node.executor_for_test.spin_once(timeout_sec=0.02)
        n, st = rejected()
        assert n >= 20, drv.output()
        assert st.level == b'\x02' and 'tracker' in st.message      # stale: ERROR
        assert states == [] and drv.alive()
        assert 'mocap/tip_pose: pose rejected (tip.x = ' in drv.output()
    finally:
        emu.stop()
