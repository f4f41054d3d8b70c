"""`record`: record topics of the STR graph into a rosbag2 bag (MCAP storage).

A small stand-in for `ros2 bag record`, which is not available on the wheel-based machines;
the bags it writes are ordinary rosbag2 bags (metadata.yaml + one .mcap file with the
message definitions and the offered QoS of every topic) and open with rosbags,
`ros2 bag info` and bagio.read_messages.

Parameters (see config/record.yaml):
  topics        topics to record (string list). Relative names resolve in the node's
                namespace, so `--ros-args -r __ns:=/str_a` records robot a. Default: the
                graph's str/state, str/estimate, str/norm_error, str/fault,
                str/fault_injection and /diagnostics. The entry '*' adds every topic of
                the graph (except /rosout, /parameter_events and /clock), as they appear.
  output        bag folder to create (must not exist). Default '': a timestamped folder
                bags/recordings/record_<namespace>_<YYYYmmdd-HHMMSS> under the current
                directory.
  flush_period  seconds between flushes of the MCAP chunk to disk (default 1.0): after a
                SIGKILL everything but the last flush_period or so is readable by
                bagio.read_messages (tolerant scan) and recoverable by bagio.recover_bag.

Behaviour:
- Topics whose type the graph is known to use (bagio.GRAPH_TOPICS and /diagnostics) are
  subscribed at start, so a driver started after the recorder loses no sample; any
  other topic is subscribed when the graph shows it with a publisher (type from
  get_topic_names_and_types, QoS adapted to the publishers: reliable / transient local
  only when every publisher offers it). Topics appearing later are recorded from then on.
- Subscriptions are raw (serialized CDR, never decoded) with the graph's QoS:
  RELIABLE everywhere, TRANSIENT_LOCAL for str/fault and str/fault_injection (latched
  events published before the recorder started are still recorded), /diagnostics
  reliable volatile.
- Each message is stored with its receive time on the node clock (as rosbag2 does), so
  with use_sim_time:=true the bag follows /clock. Sim time is 0 until the first /clock
  arrives: messages received before it (e.g. a latched str/fault_injection, a
  /diagnostics of the driver's wait) are held in memory (at most EARLY_LIMIT; beyond
  that they are dropped and counted) and written, in arrival order, stamped with the
  first non-zero sim time, so the bag never holds a time 0 and its metadata.yaml
  starting_time / duration are those of the run. Nothing is buffered on wall time.
  If no /clock ever arrives the held messages are not written (a warning with their
  count says so). rosbags' Writer takes this time as the MCAP log time (= publish
  time) and computes starting_time = the smallest and duration = largest - smallest.
- Topic names are stored fully qualified but relative to the recorder's namespace:
  /str_a/str/state recorded in namespace /str_a is stored as /str/state (bags of robot a
  and b read alike; `replay` republishes them relative to its own namespace). Topics
  outside the namespace (/diagnostics) are stored as they are.
- A topic enters the bag with its first message; topics without messages are not in it.
- SIGINT (Ctrl-C) and SIGTERM close the bag cleanly (complete MCAP + metadata.yaml).
- One line on start (topics, folder) and a summary at exit (messages per topic), through
  the rclpy logger (so also on /rosout).
"""

from __future__ import annotations

import datetime
import pathlib
import signal
import sys

import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

from . import bagio
from .rosutil import (QOS_DIAGNOSTICS, QOS_EVENTS, QOS_STREAM, ParameterError, declare,
                      declare_number, declared_all, import_msg_type, run_node)
from .topics import (T_DIAGNOSTICS, TOPIC_DIAGNOSTICS, TOPIC_ESTIMATE, TOPIC_FAULT,
                     TOPIC_FAULT_INJECTION, TOPIC_NORM_ERROR, TOPIC_STATE, TOPIC_STATISTICS)

DEFAULT_TOPICS = [TOPIC_STATE, TOPIC_ESTIMATE, TOPIC_NORM_ERROR, TOPIC_STATISTICS,
                  TOPIC_FAULT, TOPIC_FAULT_INJECTION, TOPIC_DIAGNOSTICS]
# Never recorded by '*': the recorder's own traffic and the clock.
EXCLUDED_FROM_ALL = {'/rosout', '/parameter_events', '/clock'}
DISCOVERY_PERIOD = 0.2  # s, graph polling for topics not subscribed yet
EARLY_LIMIT = 100_000   # messages held before the first /clock (use_sim_time)


def known_topic(stored: str):
    """(type, rclpy QoS, rosbags Qos) of a topic of the STR graph, or None."""
    key = stored.lstrip('/')
    if key == TOPIC_DIAGNOSTICS.lstrip('/'):
        return T_DIAGNOSTICS, QOS_DIAGNOSTICS, bagio.qos_profile(reliable=True, depth=10)
    if key in bagio.GRAPH_TOPICS:
        msgtype, kw = bagio.GRAPH_TOPICS[key]
        qos = QOS_EVENTS if kw.get('transient_local') else QOS_STREAM
        return msgtype, qos, bagio.qos_profile(**kw)
    return None


def default_output(namespace: str) -> pathlib.Path:
    ns = namespace.strip('/').replace('/', '_') or 'root'
    stamp = datetime.datetime.now().strftime('%Y%m%d-%H%M%S')
    return pathlib.Path('bags') / 'recordings' / f'record_{ns}_{stamp}'


class _Topic:
    def __init__(self, resolved: str, stored: str):
        self.resolved = resolved
        self.stored = stored
        self.msgtype: str | None = None
        self.bag_qos = None
        self.sub = None
        self.in_bag = False
        self.count = 0
        self.failed = False


class RecordNode(Node):
    def __init__(self):
        super().__init__('record')
        try:
            topics = list(declare(self, 'topics', list(DEFAULT_TOPICS),
                                  'topics to record; relative names resolve in the node '
                                  "namespace; '*' adds every topic of the graph",
                                  read_only=True))
            output = declare(self, 'output', '',
                             "bag folder to create (must not exist); '' = "
                             'bags/recordings/record_<ns>_<YYYYmmdd-HHMMSS> in the '
                             'current directory', read_only=True)
            self.flush_period = declare_number(
                self, 'flush_period', 1.0, 'seconds between flushes of the bag to disk '
                '(about what a SIGKILL loses)', min_value=0.001, max_value=3600.0,
                read_only=True)
        except ParameterException as exc:
            raise ParameterError(str(exc)) from exc
        if not 0.0 < self.flush_period <= 3600.0:
            raise ParameterError(f'flush_period = {self.flush_period:g}: expected a period '
                                 'in (0, 3600] s')
        declared_all(self)  # --help stops here: no bag folder is created
        self.exit_code = 0
        self._writer = None
        self._closed = False
        # use_sim_time: messages received before the first /clock (sim time 0)
        self.sim_time = bool(self.get_parameter('use_sim_time').value)
        self._early: list[tuple[_Topic, bytes]] = []
        self._early_dropped = 0
        self._clock_started = not self.sim_time

        self.record_all = '*' in topics
        self.topics: dict[str, _Topic] = {}
        for name in topics:
            if name == '*':
                continue
            try:
                resolved = self.resolve_topic_name(name)
            except Exception as exc:  # invalid names raise several rclpy error types
                raise ParameterError(f'topics: {name!r} is not a valid topic name ({exc})')
            self.topics.setdefault(resolved, _Topic(resolved, self._stored_name(resolved)))
        if not self.topics and not self.record_all:
            raise ParameterError('topics: nothing to record (empty list)')

        self.path = pathlib.Path(output) if output else default_output(self.get_namespace())
        self.path = self.path.expanduser().resolve()
        if self.path.exists():
            raise ParameterError(f'output {self.path}: exists already; refusing to overwrite '
                                 'a bag (choose another output)')
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._writer = bagio.BagWriter(self.path)

        # graph topics of known type: subscribe now, before their publishers exist
        for t in self.topics.values():
            known = known_topic(t.stored)
            if known is not None:
                self._subscribe(t, known[0], known[1], known[2], announce=False)

        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._flush_timer = self.create_timer(self.flush_period, self._flush, clock=steady)
        self._discovery_timer = self.create_timer(DISCOVERY_PERIOD, self._discover,
                                                  clock=steady)
        # SIGINT / SIGTERM: stop between callbacks (never inside a bag write), take what
        # DDS has already received, then close the bag (run_node -> close()).
        self._stop_requested = False
        self._stop_timer = self.create_timer(0.05, self._check_stop, clock=steady)
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._on_signal)
        names = ', '.join(t.resolved for t in self.topics.values())
        if self.record_all:
            names = (names + ', ' if names else '') + "* (every topic as it appears)"
        clock = ('sim time (/clock); messages before the first /clock are held and stamped '
                 'with it' if self.sim_time else 'wall time')
        self.get_logger().info(f'recording {names} to {self.path} (rosbag2, MCAP; flush every '
                               f'{self.flush_period:g} s; {clock}); Ctrl-C to stop (if this '
                               f'process is killed instead, make the bag complete with: '
                               f'python3 -m str_driver.bagio recover {self.path} '
                               f'{self.path}_recovered)')
        self._discover()

    # ------------------------------------------------------------------ names, QoS

    def _stored_name(self, resolved: str) -> str:
        ns = self.get_namespace().rstrip('/')
        if ns and resolved.startswith(ns + '/'):
            return resolved[len(ns):]
        return resolved

    def _adapted_qos(self, resolved: str):
        """QoS matching every publisher of a topic (None while it has no publisher)."""
        infos = self.get_publishers_info_by_topic(resolved)
        if not infos:
            return None
        reliable = all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in infos)
        latched = all(i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
                      for i in infos)
        qos = QoSProfile(depth=1000 if not latched else 100,
                         reliability=(ReliabilityPolicy.RELIABLE if reliable
                                      else ReliabilityPolicy.BEST_EFFORT),
                         durability=(DurabilityPolicy.TRANSIENT_LOCAL if latched
                                     else DurabilityPolicy.VOLATILE))
        depth = max(int(i.qos_profile.depth) for i in infos) or 10
        return qos, bagio.qos_profile(reliable=reliable, transient_local=latched, depth=depth)

    # ------------------------------------------------------------------ subscriptions

    def _subscribe(self, t: _Topic, msgtype: str, qos, bag_qos, announce=True) -> bool:
        try:
            cls = import_msg_type(msgtype)
        except (ImportError, AttributeError, ValueError) as exc:
            self.get_logger().warning(f'{t.resolved}: cannot import type {msgtype} ({exc}); '
                                      'not recorded')
            return False
        if msgtype not in bagio.typestore().fielddefs:
            self.get_logger().warning(f'{t.resolved}: no message definition of {msgtype} '
                                      'for the bag; not recorded')
            return False
        t.msgtype, t.bag_qos = msgtype, bag_qos
        t.sub = self.create_subscription(cls, t.resolved, lambda data, t=t: self._on_msg(t, data),
                                         qos, raw=True)
        if announce:
            self.get_logger().info(f'subscribed to {t.resolved} ({msgtype})')
        return True

    def _discover(self):
        if self._closed:
            return
        pending = [t for t in self.topics.values() if t.sub is None]
        if not pending and not self.record_all:
            return
        graph = dict(self.get_topic_names_and_types())
        if self.record_all:
            for name in graph:
                if name not in self.topics and name not in EXCLUDED_FROM_ALL:
                    self.topics[name] = _Topic(name, self._stored_name(name))
            pending = [t for t in self.topics.values() if t.sub is None]
        for t in pending:
            types = graph.get(t.resolved)
            if not types:
                continue
            if t.failed:
                continue
            if len(types) > 1:
                self.get_logger().warning(f'{t.resolved} has several types {types}; '
                                          f'recording {types[0]}')
            qos = self._adapted_qos(t.resolved)
            if qos is None:
                continue  # only subscribers so far: wait for a publisher to know its QoS
            if not self._subscribe(t, types[0], qos[0], qos[1]):
                t.failed = True

    def _on_msg(self, t: _Topic, data: bytes):
        if self._writer is None:
            return
        t_ns = self.get_clock().now().nanoseconds
        if not self._clock_started:
            if t_ns <= 0:  # use_sim_time and no /clock yet: hold it
                if len(self._early) < EARLY_LIMIT:
                    self._early.append((t, bytes(data)))
                else:
                    self._early_dropped += 1
                return
            self._release_early(t_ns)
        self._write(t, t_ns, data)

    def _release_early(self, t_ns: int):
        """The first /clock came: write the held messages stamped with its time."""
        self._clock_started = True
        held, self._early = self._early, []
        for t, data in held:
            self._write(t, t_ns, data)
        if held or self._early_dropped:
            self.get_logger().info(
                f'first /clock at {t_ns * 1e-9:.3f} s: {len(held)} message(s) received '
                f'before it written with that time'
                + (f'; {self._early_dropped} dropped (more than {EARLY_LIMIT} held)'
                   if self._early_dropped else ''))

    def _release_on_clock(self) -> bool:
        """Write the held messages as soon as /clock has started, even when no message came
        since (they are not held longer); False while use_sim_time has no clock yet."""
        if self._clock_started:
            return True
        t_ns = self.get_clock().now().nanoseconds
        if t_ns <= 0:
            return False
        self._release_early(t_ns)
        return True

    def _write(self, t: _Topic, t_ns: int, data: bytes):
        if not t.in_bag:
            self._writer.add_topic(t.stored, t.msgtype, qos=t.bag_qos)
            t.in_bag = True
        self._writer.write(t.stored, t_ns, data)
        t.count += 1

    def _flush(self):
        if self._writer is None:
            return
        self._release_on_clock()
        self._writer.flush()

    # ------------------------------------------------------------------ end

    def _on_signal(self, signum, frame):
        if self._stop_requested:  # second signal: stop at once
            rclpy.try_shutdown(context=self.context)
        self._stop_requested = True

    def _check_stop(self):
        if self._stop_requested:
            self._drain()
            rclpy.try_shutdown(context=self.context)

    def _drain(self):
        """Record the messages already received by DDS but not yet taken by the executor."""
        for t in list(self.topics.values()):
            if t.sub is None:
                continue
            for _ in range(100_000):
                try:
                    with t.sub.handle:
                        got = t.sub.handle.take_message(t.sub.msg_type, True)
                except Exception:  # destroyed / shut down: nothing more to take
                    break
                if got is None:
                    break
                self._on_msg(t, got[0])

    def close(self):
        if self._closed:
            return
        self._closed = True
        if self._writer is None:
            return
        if not self._release_on_clock() and (self._early or self._early_dropped):
            self.get_logger().warning(
                f'use_sim_time is on but no /clock arrived: '
                f'{len(self._early) + self._early_dropped} message(s) not written '
                '(a bag must not hold time 0)')
        try:
            self._writer.close()
        finally:
            self._writer = None
        total = sum(t.count for t in self.topics.values())
        per_topic = ', '.join(f'{t.resolved} {t.count}' for t in self.topics.values()
                              if t.sub is not None or t.count)
        missing = [t.resolved for t in self.topics.values() if t.sub is None]
        line = f'closed {self.path}: {total} messages ({per_topic})'
        if missing:
            line += f'; never appeared: {", ".join(missing)}'
        self.get_logger().info(line)


def main(args=None) -> int:
    return run_node(RecordNode, args=args)


if __name__ == '__main__':
    sys.exit(main())
