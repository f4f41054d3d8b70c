"""`record` and `replay` as real processes over real DDS (loopback, private domain).

record: every sample of a fast burst lands in the bag (SIGINT closes it cleanly); after a
SIGKILL all but about the last flush period is readable and recoverable.
replay: every message of a bag arrives in order with its QoS, /clock follows the bag;
bad bags give a one-line error naming the file and a non-zero exit code.
"""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest
from rclpy.duration import Duration

from conftest import spin_until

pytestmark = pytest.mark.integration

TS = 0.12


def _publishers(node):
    from str_msgs.msg import FaultInjection, TrunkState
    from str_driver.rosutil import QOS_EVENTS, QOS_STREAM
    return (node.create_publisher(TrunkState, 'str/state', QOS_STREAM),
            node.create_publisher(FaultInjection, 'str/fault_injection', QOS_EVENTS))


def _state(k: int):
    from str_msgs.msg import TrunkState
    m = TrunkState()
    t_ns = int(round(k * TS * 1e9))
    m.header.stamp.sec, m.header.stamp.nanosec = t_ns // 1_000_000_000, t_ns % 1_000_000_000
    m.header.frame_id = 'base'
    m.step = k
    m.u1, m.u2 = float(k % 19), -float(k % 7)
    m.tip.x, m.tip.y, m.tip.z = 0.001 * k, -0.002 * k, 0.3
    return m


def _injection(step: int, fault: int):
    from str_msgs.msg import FaultInjection
    m = FaultInjection()
    m.step, m.fault, m.detail = step, fault, 'test'
    return m


def _start_record(launch, ros_node, out, pub_state, **params):
    rec = launch('str_driver', 'record', params={'output': str(out), **params})
    # the recorder subscribes at start: wait until its subscription matched ours
    assert spin_until(ros_node, lambda: pub_state.get_subscription_count() >= 1, 20, [rec]), \
        f'record never subscribed to str/state:\n{rec.output()}'
    return rec


def test_record_keeps_every_sample_and_closes_on_sigint(launch, ros_node, tmp_path):
    from rosbags.rosbag2 import Reader
    from str_driver import bagio

    out = tmp_path / 'bag'
    pub_state, pub_inj = _publishers(ros_node)
    rec = _start_record(launch, ros_node, out, pub_state)
    assert spin_until(ros_node, lambda: '[record]: recording' in rec.output(), 5, [rec])
    assert str(out) in rec.output()
    pub_inj.publish(_injection(0, 0))
    for k in range(240):                      # 2 loops, one sample every 5 ms
        pub_state.publish(_state(k))
        time.sleep(0.005)
    assert pub_state.wait_for_all_acked(Duration(seconds=5))
    time.sleep(0.3)
    os.killpg(rec.popen.pid, signal.SIGINT)   # not rec.stop(): it closes the log
    assert rec.wait(10) == 0, rec.output()

    assert (out / 'metadata.yaml').exists(), rec.output()
    s = bagio.read_states(out)
    assert s.n == 240, f'{s.n} samples, gaps {s.gaps()}'
    assert np.array_equal(s.step, np.arange(240))
    assert np.allclose(np.diff(s.stamp), TS, atol=1e-9)
    assert np.allclose(s.X[:, 0], np.arange(240) % 19) and s.frame_id == 'base'
    assert [(i.step, i.fault) for i in bagio.read_fault_injections(out)] == [(0, 0)]
    with Reader(out) as r:                    # a complete bag: rosbags opens it
        topics = {c.topic: c for c in r.connections}
        assert topics['/str/state'].msgtype == 'str_msgs/msg/TrunkState'
        assert r.message_count == 241
        qos = topics['/str/fault_injection'].ext.offered_qos_profiles[0]
        assert qos.durability.name == 'TRANSIENT_LOCAL'
    text = rec.output()
    assert 'closed' in text and '/str/state 240' in text, text


def test_record_survives_sigkill(launch, ros_node, tmp_path):
    from rosbags.rosbag2 import Reader
    from str_driver import bagio

    out = tmp_path / 'killed'
    pub_state, _ = _publishers(ros_node)
    rec = _start_record(launch, ros_node, out, pub_state, flush_period=1.0)
    n, period, t_end = 0, 0.02, time.monotonic() + 4.0       # 50 Hz for 4 s
    while time.monotonic() < t_end:
        pub_state.publish(_state(n))
        n += 1
        time.sleep(period)
    pub_state.wait_for_all_acked(Duration(seconds=2))
    os.killpg(rec.popen.pid, signal.SIGKILL)
    rec.popen.wait(5)

    assert not (out / 'metadata.yaml').exists()           # killed: no clean close
    got = list(bagio.read_messages(out, ['str/state']))
    lost = n - len(got)
    assert 0 <= lost <= int(1.5 / period), f'{len(got)} of {n} readable after SIGKILL'
    s = bagio.read_states(out)
    assert np.array_equal(s.step, np.arange(s.n))          # a prefix, no holes

    fixed = tmp_path / 'recovered'
    counts = bagio.recover_bag(out, fixed)
    assert counts == {'str/state': s.n}
    assert (fixed / 'metadata.yaml').exists()
    with Reader(fixed) as r:
        assert r.message_count == s.n
    assert np.array_equal(bagio.read_states(fixed).step, s.step)

    # the user is told (recorder start line, readers) and the CLI recovers it
    assert f'python3 -m str_driver.bagio recover {out}' in rec.output()
    import subprocess
    import sys
    r = subprocess.run([sys.executable, '-c', 'import sys; from str_driver import bagio; '
                        'print(bagio.read_states(sys.argv[1]).n)', str(out)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == str(s.n), r.stderr
    assert 'unfinished recording' in r.stderr and 'bagio recover' in r.stderr, r.stderr
    r = subprocess.run([sys.executable, '-m', 'str_driver.bagio', 'recover', str(out),
                        str(tmp_path / 'recovered_cli')], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    assert bagio.read_states(tmp_path / 'recovered_cli').n == s.n


def test_replay_delivers_every_message_in_order_with_clock(launch, ros_node, tmp_path):
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from str_msgs.msg import FaultInjection, TrunkState
    from str_driver import bagio
    from str_driver.rosutil import QOS_EVENTS, QOS_STREAM

    n = 120
    bag = tmp_path / 'run'
    fault = np.where(np.arange(n) >= 60, 4, 0)
    bagio.write_run(bag, np.arange(n), np.arange(n) * TS, np.ones((n, 2)),
                    np.full((n, 3), 0.1), fault)

    steps, injections, clock = [], [], []
    arrival = []

    def on_state(m):
        steps.append(m.step)
        arrival.append(time.monotonic())

    ros_node.create_subscription(TrunkState, 'str/state', on_state, QOS_STREAM)
    ros_node.create_subscription(FaultInjection, 'str/fault_injection',
                                 lambda m: injections.append((m.step, m.fault)), QOS_EVENTS)
    ros_node.create_subscription(
        Clock, '/clock', lambda m: clock.append(m.clock.sec * 10**9 + m.clock.nanosec),
        QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT))

    rate = 10.0
    rp = launch('str_driver', 'replay', params={'bag': str(bag), 'rate': rate, 'delay': 0.5,
                                                'wait_for_subscribers': 1})
    spin_until(ros_node, lambda: rp.popen.poll() is not None, 30)
    spin_until(ros_node, lambda: len(steps) >= n and len(injections) >= 2, 2)
    assert rp.wait(5) == 0, rp.output()

    assert steps == list(range(n)), f'{len(steps)} received, first missing ' \
        f'{sorted(set(range(n)) - set(steps))[:5]}'
    assert injections == [(0, 0), (60, 4)]
    assert clock, 'no /clock received'
    assert all(b >= a for a, b in zip(clock, clock[1:])), '/clock went backwards'
    t_last = int(round((n - 1) * TS * 1e9))
    assert clock[0] == 0 and clock[-1] == t_last
    assert len(set(clock)) > n // 2                        # it moved along with the bag
    spread = arrival[-1] - arrival[0]                      # timing scaled by 1/rate
    assert 0.8 * (n - 1) * TS / rate <= spread <= 2.0 * (n - 1) * TS / rate, spread
    assert 'published 122 messages' in rp.output(), rp.output()


def _one_error_line(proc) -> str:
    lines = [ln for ln in proc.output().splitlines() if ln.strip()]
    assert len(lines) == 1, proc.output()
    return lines[0]


def test_replay_rejects_missing_and_corrupt_bags(launch, tmp_path):
    missing = tmp_path / 'no_such_bag'
    p1 = launch('str_driver', 'replay', params={'bag': str(missing)})

    corrupt = tmp_path / 'corrupt'
    corrupt.mkdir()
    rng = np.random.default_rng(7)
    (corrupt / 'corrupt.mcap').write_bytes(rng.bytes(4096))
    (corrupt / 'metadata.yaml').write_text('rosbag2_bagfile_information: [[\n  version: :\n')
    p2 = launch('str_driver', 'replay', params={'bag': str(corrupt)})

    # right magic bytes, garbage after them and in metadata.yaml
    garbled = tmp_path / 'garbled'
    garbled.mkdir()
    (garbled / 'garbled.mcap').write_bytes(b'\x89MCAP0\r\n' + rng.bytes(4096))
    (garbled / 'metadata.yaml').write_text('{not: [yaml')
    p3 = launch('str_driver', 'replay', params={'bag': str(garbled)})

    p4 = launch('str_driver', 'replay')                    # no bag at all

    for p, where in ((p1, missing), (p2, corrupt / 'corrupt.mcap'), (p3, garbled), (p4, None)):
        rc = p.wait(20)
        line = _one_error_line(p)
        assert rc == 2, line
        assert 'error' in line, line
        assert (str(where) in line) if where else ("'bag'" in line), line
