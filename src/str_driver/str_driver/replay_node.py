"""`replay`: play a rosbag2 bag (MCAP) back into the graph, with its timing and QoS.

A small stand-in for `ros2 bag play`, which is not available on the wheel-based machines.
It reads the bag with bagio.read_messages (so a bag of a killed recorder plays too) and
publishes each message's serialized CDR bytes as recorded (no decode/encode).

Parameters (see config/replay.yaml):
  bag                   bag folder (or .mcap file); required. Missing / not a bag /
                        corrupt: one clear error line and exit code 2.
  rate                  time scale > 0 (default 1.0): 10 plays ten times faster.
  topics                only these topics (default []: every topic of the bag); names as
                        in the bag, with or without the leading '/'.
  loop                  start over when the bag is done (default false; /clock jumps back).
  publish_clock         publish rosgraph_msgs/Clock on /clock from the bag's log time
                        (default true): before each message (its log time) and at
                        ~100 Hz in between, so nodes with use_sim_time follow the bag.
                        QoS best effort (what rclpy's time source subscribes with).
  wait_for_subscribers  first wait until that many subscriptions matched str/state (the
                        first topic of the bag when it has no str/state); default 0.
  delay                 then wait this many seconds before the first message, so (other)
                        subscribers can connect (default 1.0); /clock holds the bag's
                        start time meanwhile. DDS discovery on loopback takes 0-4 s on
                        the wheel machines: scripts should use wait_for_subscribers.

Topics: bags store fully qualified names ('/str/state'); replay republishes them relative
to its own namespace ('str/state'), so `--ros-args -r __ns:=/str_b` moves the whole bag
to robot b (all topics, /diagnostics included -> /str_b/diagnostics). Without a namespace
the names are exactly those recorded. /clock of the bag itself is never republished when
publish_clock is true.

QoS: the offered QoS recorded in the bag (reliability, durability, depth at least the
graph's: 1000 for streams, 100 for transient-local events); for a bag without
metadata.yaml (killed recorder) the graph's QoS of the topic, else reliable volatile.

Timing: message i goes out at start + (t_i - t_0) / rate on a steady clock. When done,
replay waits (up to 2 s) until every reliable subscriber acknowledged, lingers 0.5 s,
prints how many messages it published and exits 0.

Signals: SIGTERM or SIGINT stops it within a second in every state: while the bag is read
and checked (the handler installed before rclpy's, which calls it, interrupts the read),
while waiting for subscribers, while playing and while waiting for acknowledgements.

Limits: the whole bag is loaded into memory first (fine for STR runs: thousands of
small messages); message types must be importable Python modules (pkg.msg.Name).
"""

from __future__ import annotations

import pathlib
import signal
import sys
import threading
import time

import rclpy
from builtin_interfaces.msg import Time
from rclpy.duration import Duration
from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from . import bagio
from .bagio.common import one_line
from .rosutil import (QOS_CLOCK, ParameterError, declare, declare_number, declared_all,
                      import_msg_type, run_node)
from .topics import TOPIC_STATE

CLOCK_PERIOD = 0.01   # s of wall time between /clock messages while waiting
LINGER = 0.5          # s after the last message
ACK_TIMEOUT = 2.0     # s to wait for reliable subscribers to acknowledge
ACK_SLICE = 0.05      # s per wait for acknowledgements (a stop is seen between two)

_loading = threading.Event()   # set while the node reads the bag (main thread)


def _interrupt_loading(signum, frame) -> None:
    """SIGTERM while the bag is read: rclpy's handler only shuts the context down, which
    a read in the main thread never looks at; this one (called by rclpy's) ends it."""
    if _loading.is_set():
        _loading.clear()
        raise KeyboardInterrupt


def _rclpy_qos(topic: str, recorded) -> QoSProfile:
    """The publisher QoS of a topic: the recorded profile, else the graph's, else reliable."""
    reliable, latched, depth = True, False, 10
    graph = bagio.GRAPH_TOPICS.get(topic)
    if recorded is not None:
        from rosbags.interfaces import QosDurability, QosReliability
        reliable = recorded.reliability != QosReliability.BEST_EFFORT
        latched = recorded.durability == QosDurability.TRANSIENT_LOCAL
        depth = int(recorded.depth) or 10
    elif graph is not None:
        reliable = graph[1].get('reliable', True)
        latched = graph[1].get('transient_local', False)
        depth = graph[1].get('depth', 10)
    depth = max(depth, 100 if latched else 1000 if graph is not None else 10)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=(ReliabilityPolicy.RELIABLE if reliable
                                   else ReliabilityPolicy.BEST_EFFORT),
                      durability=(DurabilityPolicy.TRANSIENT_LOCAL if latched
                                  else DurabilityPolicy.VOLATILE))


class ReplayNode(Node):
    def __init__(self):
        super().__init__('replay')
        try:
            bag = declare(self, 'bag', '', 'bag folder (or .mcap file) to play; required',
                          read_only=True)
            self.rate = declare_number(self, 'rate', 1.0, 'time scale > 0: 10 plays ten '
                                       'times faster than recorded', min_value=1e-6,
                                       max_value=1e6, read_only=True)
            topics = list(declare(self, 'topics', [''], 'only these topics of the bag '
                                  "([] or [''] = all), with or without the leading '/'",
                                  read_only=True, allow_empty=True))
            self.loop = bool(declare(self, 'loop', False, 'start over when the bag is done',
                                     read_only=True))
            self.publish_clock = bool(declare(self, 'publish_clock', True,
                                              'publish /clock from the bag log time',
                                              read_only=True))
            self.delay = declare_number(self, 'delay', 1.0, 'seconds to wait before the '
                                        'first message, so subscribers can connect',
                                        min_value=0.0, max_value=3600.0, read_only=True)
            self.wait_subs = int(declare(self, 'wait_for_subscribers', 0,
                                         'wait until this many subscriptions matched '
                                         f'{TOPIC_STATE} before starting', min_value=0,
                                         max_value=1000, read_only=True))
        except ParameterException as exc:
            raise ParameterError(one_line(exc)) from exc
        declared_all(self)
        if not bag:
            raise ParameterError("parameter 'bag' is required: --ros-args -p bag:=<bag folder>")
        if not self.rate > 0.0 or self.rate != self.rate or self.rate == float('inf'):
            raise ParameterError(f'rate = {self.rate:g}: expected a time scale > 0')
        if not self.delay >= 0.0:
            raise ParameterError(f'delay = {self.delay:g}: expected seconds >= 0')
        self.exit_code = 0
        self.path = pathlib.Path(bag).expanduser().resolve()
        wanted = [t for t in topics if t]
        try:
            self._load(wanted)
        finally:
            _loading.clear()

    def _load(self, wanted: list) -> None:
        """Read and check the bag, make the publishers and start the playing thread."""

        try:
            bagio.check_bag_path(self.path)
            bagio.check_mcap_magic(self.path)
            qos_of = bagio.recorded_qos(self.path)
            msgs = list(bagio.read_messages(self.path, wanted or None))
        except bagio.BagError as exc:
            raise ParameterError(one_line(exc)) from exc
        except OSError as exc:
            raise ParameterError(one_line(f'{self.path}: cannot read bag: {exc}')) from exc
        if self.publish_clock:
            msgs = [m for m in msgs if m.topic != 'clock']
        if not msgs:
            what = f' on {", ".join(wanted)}' if wanted else ''
            raise ParameterError(f'{self.path}: no messages to replay{what} '
                                 '(empty, truncated before the first flush, or corrupt)')
        # every payload of a type we know must deserialize (a flipped byte is refused here
        # in one line naming bag, topic and message index, never sent to the graph)
        known, index = bagio.typestore().fielddefs, {}
        try:
            for m in msgs:
                i = index[m.topic] = index.get(m.topic, -1) + 1
                if m.msgtype in known:
                    m.decode(str(self.path), i)
        except bagio.BagError as exc:
            raise ParameterError(one_line(exc)) from exc
        msgs.sort(key=lambda m: m.log_time_ns)  # stable: keeps the recorded order on ties
        self.msgs = msgs
        present = {m.topic for m in msgs}
        for t in wanted:
            if t.lstrip('/') not in present:
                self.get_logger().warning(f'topic {t} is not in {self.path}; ignored')

        self.pubs = {}
        self.counts: dict[str, int] = {}
        types = {}
        for m in msgs:
            types.setdefault(m.topic, m.msgtype)
        for topic, msgtype in types.items():
            try:
                cls = import_msg_type(msgtype)
            except (ImportError, AttributeError, ValueError) as exc:
                raise ParameterError(f'{self.path}: topic /{topic}: cannot import message '
                                     f'type {msgtype} ({exc})') from exc
            self.pubs[topic] = self.create_publisher(cls, topic,
                                                     _rclpy_qos(topic, qos_of.get(topic)))
            self.counts[topic] = 0
        self.clock_pub = None
        if self.publish_clock:
            from rosgraph_msgs.msg import Clock
            self._Clock = Clock
            self.clock_pub = self.create_publisher(Clock, '/clock', QOS_CLOCK)
        self._last_clock = None
        self._stop = threading.Event()
        self._report_lock = threading.Lock()
        self._reported = False
        self.t0 = msgs[0].log_time_ns
        self.t1 = msgs[-1].log_time_ns
        topics_txt = ', '.join(f'{self.pubs[t].topic_name} ({self.counts_in_bag(t)})'
                               for t in self.pubs)
        self.get_logger().info(
            f'playing {self.path}: {len(msgs)} messages over '
            f'{(self.t1 - self.t0) * 1e-9:.2f} s of bag time at rate {self.rate:g} on '
            f'{topics_txt}; /clock {"on" if self.publish_clock else "off"}')
        self._thread = threading.Thread(target=self._play, name='replay', daemon=True)
        self._thread.start()

    def counts_in_bag(self, topic: str) -> int:
        return sum(1 for m in self.msgs if m.topic == topic)

    # ------------------------------------------------------------------ clock

    def _send_clock(self, t_ns: int, force: bool = False) -> None:
        if self.clock_pub is None:
            return
        if self._last_clock is not None and t_ns < self._last_clock and not force:
            t_ns = self._last_clock  # never backwards within one pass
        self._last_clock = t_ns
        self.clock_pub.publish(self._Clock(clock=Time(sec=int(t_ns // 1_000_000_000),
                                                      nanosec=int(t_ns % 1_000_000_000))))

    def _wait(self, seconds: float, clock_ns: int) -> bool:
        """Sleep, publishing /clock = clock_ns; False when asked to stop."""
        end = time.monotonic() + seconds
        while not self._stop.is_set():
            self._send_clock(clock_ns)
            left = end - time.monotonic()
            if left <= 0:
                return True
            time.sleep(min(left, CLOCK_PERIOD))
        return False

    # ------------------------------------------------------------------ playing

    def _start_gate(self) -> bool:
        if self.wait_subs > 0 and not self._wait_for_subscribers():
            return False
        return self._wait(self.delay, self.t0)

    def _wait_for_subscribers(self) -> bool:
        pub = self.pubs.get(TOPIC_STATE) or next(iter(self.pubs.values()))
        self.get_logger().info(f'waiting for {self.wait_subs} subscription(s) on '
                               f'{pub.topic_name}')
        last_note = time.monotonic()
        while pub.get_subscription_count() < self.wait_subs:
            if not self._wait(0.05, self.t0):
                return False
            if time.monotonic() - last_note > 5.0:
                last_note = time.monotonic()
                self.get_logger().info(f'still waiting: {pub.get_subscription_count()} of '
                                       f'{self.wait_subs} subscription(s) on {pub.topic_name}')
        return True

    def _play_once(self) -> bool:
        t0, rate = self.t0, self.rate
        w0 = time.monotonic()
        self._send_clock(t0, force=True)
        last_clock_wall = w0
        for m in self.msgs:
            due = w0 + (m.log_time_ns - t0) * 1e-9 / rate
            while True:
                if self._stop.is_set():
                    return False
                now = time.monotonic()
                if now >= due:
                    break
                if self.clock_pub is not None and now - last_clock_wall >= CLOCK_PERIOD:
                    self._send_clock(min(t0 + int((now - w0) * rate * 1e9), m.log_time_ns))
                    last_clock_wall = now
                time.sleep(min(due - now, CLOCK_PERIOD))
            self._send_clock(m.log_time_ns)
            self.pubs[m.topic].publish(m.data)
            self.counts[m.topic] += 1
        return True

    def _play(self) -> None:
        completed = False
        try:
            if not self._start_gate():
                return
            while self._play_once() and self.loop:
                pass
            if self._stop.is_set():
                return
            deadline = time.monotonic() + ACK_TIMEOUT
            for pub in self.pubs.values():
                if pub.qos_profile.reliability == ReliabilityPolicy.RELIABLE:
                    # in slices of ACK_SLICE, so a stop request is seen meanwhile
                    while not self._stop.is_set() and not pub.wait_for_all_acked(
                            Duration(nanoseconds=int(ACK_SLICE * 1e9))):
                        if time.monotonic() >= deadline:
                            break
            if self._stop.is_set():
                return
            self._wait(LINGER, self.t1)
            completed = True
        except Exception as exc:  # report, do not hang the process
            self.get_logger().error(one_line(exc))
            self.exit_code = 1
        finally:
            if not self._stop.is_set():
                self._report(completed)
                rclpy.try_shutdown(context=self.context)

    def _report(self, completed: bool) -> None:
        with self._report_lock:
            if self._reported:
                return
            self._reported = True
        total = sum(self.counts.values())
        per_topic = ', '.join(f'{self.pubs[t].topic_name} {n}' for t, n in self.counts.items())
        state = 'done' if completed else 'stopped'
        self.get_logger().info(f'{state}: published {total} messages ({per_topic}) from '
                               f'{self.path}')

    def close(self) -> None:
        if self._thread.is_alive():
            self._stop.set()
            self._thread.join(timeout=2.0)
        self._report(False)


def main(args=None) -> int:
    _loading.set()
    signal.signal(signal.SIGTERM, _interrupt_loading)    # before rclpy's, which chains it
    return run_node(ReplayNode, args=args)


if __name__ == '__main__':
    sys.exit(main())
