"""Bags recorded on simulated time play, over real DDS.

A sped-up run as `make demo SPEED=10` makes it (driver publish_clock + speedup, record
use_sim_time), recorded and then replayed with the project's replay: the bag has no time 0,
its metadata.yaml starting_time / duration are those of the run, and the replay delivers
every sample in order. A wall-time recording has a wall-clock start and a sane duration.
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
N = 120       # one reference loop
SPEEDUP = 10.0


def _metadata(bag):
    import yaml
    info = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    return (int(info['starting_time']['nanoseconds_since_epoch']),
            int(info['duration']['nanoseconds']), int(info['message_count']))


def _stop(proc):
    os.killpg(proc.popen.pid, signal.SIGINT)     # not proc.stop(): it closes the log
    return proc.wait(15)


def test_speedup_run_on_sim_time_records_and_replays_completely(launch, ros_node, tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from str_msgs.msg import TrunkState
    from str_driver import bagio
    from str_driver.rosutil import QOS_DIAGNOSTICS, QOS_STREAM

    bag = tmp_path / 'sim_bag'
    rec = launch('str_driver', 'record', params={'output': str(bag), 'use_sim_time': True})
    # a message before any /clock exists: stamped 0 by a sim-time recorder unless held
    diag = ros_node.create_publisher(DiagnosticArray, '/diagnostics', QOS_DIAGNOSTICS)
    # the recorder's own reader matched (not just any /diagnostics subscriber of the domain,
    # e.g. a process of an earlier test still leaving): then the ack below is the recorder's
    def recorder_matched():
        subs = ros_node.get_subscriptions_info_by_topic('/diagnostics')
        return (any(i.node_name == 'record' for i in subs)
                and diag.get_subscription_count() >= len(subs))
    assert spin_until(ros_node, recorder_matched, 20, [rec]), rec.output()
    early = DiagnosticArray(status=[DiagnosticStatus(name='test: before clock', message='x')])
    diag.publish(early)
    assert diag.wait_for_all_acked(Duration(seconds=5))

    drv = launch('str_driver', 'driver', params={
        'publish_clock': True, 'speedup': SPEEDUP, 'loops': 1, 'seed': 3,
        'wait_for_subscribers': 1, 'start_delay': 0.5})   # the recorder's subscription
    assert drv.wait(60) == 0, drv.output()
    time.sleep(0.5)                                      # the last samples reach the recorder
    assert _stop(rec) == 0, rec.output()

    s = bagio.read_states(bag)
    assert s.n == N and np.array_equal(s.step, np.arange(N)), f'{s.n} samples {s.gaps()}'
    run_ns = int(round((s.stamp[-1] - s.stamp[0]) * 1e9))     # sim time of the run: 119 Ts
    assert run_ns == pytest.approx((N - 1) * TS * 1e9, abs=1e4)
    first_clock_ns = int(round(s.stamp[0] * 1e9))             # driver: /clock = stamp of k=0
    EPS = 1000  # ns: s.stamp is float seconds (~0.2 us resolution at 1.8e9 s)

    msgs = list(bagio.read_messages(bag))
    log = np.array([m.log_time_ns for m in msgs])
    assert log.min() > 0, 'a message with time 0 in a sim-time bag'
    assert log.min() >= first_clock_ns - EPS, (log.min(), first_clock_ns)
    start, duration, count = _metadata(bag)
    assert count == len(msgs)
    assert start == log.min() and duration == log.max() - log.min()
    assert start >= first_clock_ns - EPS                      # not 0, not 57 years long
    assert abs(duration - run_ns) <= 0.01 * run_ns, (duration, run_ns)
    diag_msgs = [m for m in msgs if m.topic == 'diagnostics']
    assert diag_msgs and diag_msgs[0].log_time_ns == start    # the early one: held, kept
    assert 'before it written with that time' in rec.output(), rec.output()

    got = []
    ros_node.create_subscription(TrunkState, 'str/state', lambda m: got.append(m.step),
                                 QOS_STREAM)
    rp = launch('str_driver', 'replay', params={'bag': str(bag), 'rate': 20.0, 'delay': 0.3,
                                                'wait_for_subscribers': 1})
    assert spin_until(ros_node, lambda: len(got) >= N, 30, []), (len(got), rp.output())
    assert rp.wait(20) == 0, rp.output()
    spin_until(ros_node, lambda: False, 0.3)
    assert got == list(range(N)), got[:10]
    assert f'published {count} messages' in rp.output(), rp.output()


def test_wall_time_recording_has_wall_start_and_duration(launch, ros_node, tmp_path):
    from str_msgs.msg import TrunkState
    from str_driver.rosutil import QOS_STREAM

    bag = tmp_path / 'wall_bag'
    pub = ros_node.create_publisher(TrunkState, 'str/state', QOS_STREAM)
    rec = launch('str_driver', 'record', params={'output': str(bag)})
    assert spin_until(ros_node, lambda: pub.get_subscription_count() >= 1, 20, [rec])
    t_first = time.time_ns()
    for k in range(20):
        pub.publish(TrunkState(step=k))
        time.sleep(0.05)
    t_last = time.time_ns()
    assert pub.wait_for_all_acked(Duration(seconds=5))
    assert _stop(rec) == 0, rec.output()
    start, duration, count = _metadata(bag)
    assert count == 20
    assert t_first - 2e9 <= start <= t_first + 2e9           # wall clock, not 0
    assert 0.5 * (t_last - t_first) <= duration <= 2.0 * (t_last - t_first) + 1e9
