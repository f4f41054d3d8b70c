"""ROS 2 conventions of the node executables, with the real executables.

- `--help` on every node prints its parameters (name, type, default, range, description)
  and exits 0 without starting work: no file written (record creates no bag), nothing
  published on str/state.
- start-up-only parameters are read_only descriptors: a run-time change through the
  node's real set_parameters service is refused with a reason.
- the shipped record.yaml is keyed /**/record, so under `-r __ns:=/str_a` a value in it
  takes effect.
"""

from __future__ import annotations

import os
import signal
import subprocess

import pytest
import yaml

from conftest import INSTALL, call_service, executable, spin_until

pytestmark = pytest.mark.integration

NODES = {  # executable -> parameters its --help must list
    ('str_driver', 'driver'): ['backend', 'sample_period', 'speedup', 'publish_clock',
                               'tracker_topic', 'tracker_qos', 'tracker_timeout'],
    ('str_driver', 'record'): ['topics', 'output', 'flush_period'],
    ('str_driver', 'replay'): ['bag', 'rate', 'topics', 'loop', 'publish_clock', 'delay',
                               'wait_for_subscribers'],
    ('str_dl_estimator', 'estimator'): ['weights', 'B', 'domain_fraction'],
    ('str_fault_monitor', 'monitor'): ['thresholds', 'clear_samples', 'warn_fraction'],
    ('str_fault_monitor', 'fault_manager'): ['database', 'blackbox_dir', 'robots', 'window',
                                             'post_window', 'max_open_captures',
                                             'disk_budget_mb'],
}


@pytest.mark.parametrize('pkg,exe', sorted(NODES), ids=[e for _, e in sorted(NODES)])
def test_help_lists_parameters_and_starts_nothing(pkg, exe, tmp_path, ros_node):
    from str_msgs.msg import TrunkState
    from str_driver.rosutil import QOS_STREAM

    got = []
    ros_node.create_subscription(TrunkState, 'str/state', got.append, QOS_STREAM)
    p = subprocess.run([str(executable(pkg, exe)), '--help'], cwd=tmp_path,
                       capture_output=True, text=True, timeout=60)
    spin_until(ros_node, lambda: False, 0.5)
    assert p.returncode == 0, p.stdout + p.stderr
    out = p.stdout
    assert out.startswith(f'usage: {exe} '), out
    for name in NODES[(pkg, exe)]:
        assert f'\n  {name} (' in out, f'{name} missing in {exe} --help:\n{out}'
    assert 'default' in out and 'range [' in out
    assert list(tmp_path.iterdir()) == [], f'{exe} --help wrote {list(tmp_path.iterdir())}'
    assert got == [], f'{exe} --help published {len(got)} samples'


def test_record_help_shows_ranges_and_read_only(tmp_path):
    p = subprocess.run([str(executable('str_driver', 'record')), '--help', '--ros-args',
                        '-p', f'output:={tmp_path / "bag"}'], cwd=tmp_path,
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert "flush_period (double, read-only) default 1.0; range [0.001, 3600]" in p.stdout
    assert f"(this invocation: '{tmp_path / 'bag'}')" in p.stdout   # -p values are shown
    assert not (tmp_path / 'bag').exists() and not (tmp_path / 'bags').exists()


def _set_parameter(ros_node, node_name, name, value, procs):
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters
    client = ros_node.create_client(SetParameters, f'{node_name}/set_parameters')
    pv = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value)
    resp = call_service(ros_node, client, SetParameters.Request(
        parameters=[Parameter(name=name, value=pv)]), procs)
    return resp.results[0]


def _describe(ros_node, node_name, names, procs):
    from rcl_interfaces.srv import DescribeParameters
    client = ros_node.create_client(DescribeParameters, f'{node_name}/describe_parameters')
    return call_service(ros_node, client, DescribeParameters.Request(names=names),
                        procs).descriptors


def test_start_up_parameters_are_read_only(launch, ros_node, tmp_path):
    rec = launch('str_driver', 'record', params={'output': str(tmp_path / 'bag')})
    # monitor: its start-up parameters become read_only through rosutil.refuse_changes_of
    thresholds = INSTALL / 'str_fault_monitor' / 'share' / 'str_fault_monitor' / 'config' / \
        'thresholds_example.yaml'
    mon = launch('str_fault_monitor', 'monitor', params={'thresholds': str(thresholds)})
    procs = [rec, mon]

    r = _set_parameter(ros_node, '/record', 'flush_period', 2.0, procs)
    assert not r.successful and 'read-only' in r.reason and 'flush_period' in r.reason, r
    (d,) = _describe(ros_node, '/record', ['flush_period'], procs)
    assert d.read_only and d.floating_point_range[0].to_value == 3600.0, d
    assert 'start-up only' in d.description

    r = _set_parameter(ros_node, '/monitor', 'warn_fraction', 0.5, procs)
    assert r.successful, r                       # a run-time parameter stays writable
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters
    client = ros_node.create_client(SetParameters, '/monitor/set_parameters')
    pv = ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=3)
    resp = call_service(ros_node, client, SetParameters.Request(
        parameters=[Parameter(name='clear_samples', value=pv)]), procs)
    assert not resp.results[0].successful and 'read-only' in resp.results[0].reason
    assert rec.alive() and mon.alive()


def test_record_yaml_takes_effect_under_a_namespace(launch, ros_node, tmp_path):
    from str_msgs.msg import TrunkState
    from str_driver.rosutil import QOS_STREAM

    shipped = INSTALL / 'str_driver' / 'share' / 'str_driver' / 'config' / 'record.yaml'
    doc = yaml.safe_load(shipped.read_text())
    assert list(doc) == ['/**/record'], list(doc)
    out = tmp_path / 'ns_bag'
    doc['/**/record']['ros__parameters'].update(output=str(out), topics=['str/state'],
                                                flush_period=0.25)
    params = tmp_path / 'record.yaml'
    params.write_text(yaml.safe_dump(doc))

    pub = ros_node.create_publisher(TrunkState, '/str_a/str/state', QOS_STREAM)
    rec = launch('str_driver', 'record', ros_args=['--params-file', str(params),
                                                   '-r', '__ns:=/str_a'])
    assert spin_until(ros_node, lambda: pub.get_subscription_count() >= 1, 20, [rec]), \
        rec.output()
    assert spin_until(ros_node, lambda: 'recording' in rec.output(), 5, [rec])
    text = rec.output()
    assert f'recording /str_a/str/state to {out} ' in text, text
    assert 'flush every 0.25 s' in text, text
    for k in range(5):
        pub.publish(TrunkState(step=k))
    spin_until(ros_node, lambda: False, 1.0)
    os.killpg(rec.popen.pid, signal.SIGINT)
    assert rec.wait(15) == 0, rec.output()
    from str_driver import bagio
    assert list(bagio.read_states(out).step) == list(range(5))


def _tracker_subscription(ros_node, procs):
    """The driver's subscription to mocap/tip_pose as DDS discovery shows it."""
    assert spin_until(ros_node, lambda: ros_node.get_subscriptions_info_by_topic(
        '/mocap/tip_pose'), 20, procs), 'driver never subscribed to mocap/tip_pose'
    (info,) = ros_node.get_subscriptions_info_by_topic('/mocap/tip_pose')
    return info.qos_profile


def test_tracker_qos_default_is_sensor_data_and_takes_best_effort_poses(launch, ros_node):
    from geometry_msgs.msg import PoseStamped
    from rclpy.qos import ReliabilityPolicy, qos_profile_sensor_data
    from str_msgs.msg import TrunkState
    from str_driver.firmata_emulator import FirmataEmulator
    from str_driver.rosutil import QOS_STREAM

    emu = FirmataEmulator().start()
    try:
        states = []
        ros_node.create_subscription(TrunkState, 'str/state', states.append, QOS_STREAM)
        pose_pub = ros_node.create_publisher(PoseStamped, 'mocap/tip_pose',
                                             qos_profile_sensor_data)   # as mocap drivers do
        drv = launch('str_driver', 'driver', params={
            'backend': 'firmata', 'port': emu.port, 'reset_wait': 0.1,
            'sample_period': 0.05, 'start_delay': 0.5, 'tracker_timeout': 0.3})
        qos = _tracker_subscription(ros_node, [drv])
        assert qos.reliability == ReliabilityPolicy.BEST_EFFORT, qos
        msg = PoseStamped()
        msg.pose.position.z = 0.29
        assert spin_until(ros_node, lambda: pose_pub.publish(msg) or len(states) >= 10, 30,
                          [drv]), f'{len(states)} samples from BEST_EFFORT poses'
        assert all(m.tip.z == 0.29 for m in states)
    finally:
        emu.stop()


def test_tracker_qos_reliable_option(launch, ros_node):
    from geometry_msgs.msg import PoseStamped
    from rclpy.qos import ReliabilityPolicy, qos_profile_sensor_data
    from str_driver.firmata_emulator import FirmataEmulator

    emu = FirmataEmulator().start()
    try:
        best_effort = ros_node.create_publisher(PoseStamped, 'mocap/tip_pose',
                                                qos_profile_sensor_data)
        reliable = ros_node.create_publisher(PoseStamped, 'mocap/tip_pose', 10)
        drv = launch('str_driver', 'driver', params={
            'backend': 'firmata', 'port': emu.port, 'reset_wait': 0.1,
            'tracker_qos': 'reliable'})
        qos = _tracker_subscription(ros_node, [drv])
        assert qos.reliability == ReliabilityPolicy.RELIABLE, qos
        assert spin_until(ros_node, lambda: reliable.get_subscription_count() == 1, 20, [drv])
        spin_until(ros_node, lambda: False, 0.5, [drv])
        assert best_effort.get_subscription_count() == 0   # RELIABLE never matches BEST_EFFORT
    finally:
        emu.stop()


def test_record_reports_through_rosout(launch, ros_node, tmp_path):
    """record's start line goes through the rclpy logger, so /rosout carries it."""
    from rcl_interfaces.msg import Log
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    logs = []
    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
    ros_node.create_subscription(Log, '/rosout', logs.append, qos)
    out = tmp_path / 'bag'
    rec = launch('str_driver', 'record', params={'output': str(out)})
    assert spin_until(ros_node, lambda: any(
        m.name == 'record' and m.msg.startswith('recording ') and str(out) in m.msg
        for m in logs), 20, [rec]), [(m.name, m.msg) for m in logs]
