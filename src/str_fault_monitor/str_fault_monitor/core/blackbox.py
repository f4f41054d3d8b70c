"""The black box: a ring buffer of each robot's last seconds, and one bag per new fault.

Pure (stdlib only); the bag writer is handed in (the node gives str_driver.bagio.BagWriter),
so the policy is tested without ROS and with a fake writer. docs/fault_management.md.

Time: everything here is on sample time, in ns: a stream message (str/state, str/estimate,
str/norm_error) is placed at its header stamp, read from its CDR bytes without decoding
(:func:`header_stamp_ns`); a /diagnostics message at the newest sample stamp of the robot
(its node clock may be wall time while the robot runs on simulated time). A stamp more than
one window before the newest one starts the ring again (a new run from time 0).

What holds:

* A ring keeps the messages of the last ``window_s`` of sample time, and never more than
  ``max_messages`` nor ``max_bytes`` (the oldest go first): memory is bounded whatever the
  rate.
* A capture holds the ring's messages from ``pre_s`` before the detection stamp, then
  every message of that robot until ``post_s`` after it; then it closes (a complete
  rosbag2 MCAP bag). The pre window is pushed to disk when the capture opens, and
  ``flush`` pushes the open captures (a kill -9 loses at most what came after the last
  flush; bagio reads such a bag and recovers it).
* Storm policy, in this order, for a new fault of robot R (``decide``):
  1. a capture of R is open: the fault shares it (its record names that bag), and the
     capture's end is not moved (a storm does not make a bag longer);
  2. the black-box folder has no room left in ``disk_budget_bytes`` for the ring's
     pre window: no bag (``skipped``);
  3. ``max_open`` captures are open (all robots): no bag;
  4. ``max_per_minute`` captures were opened in the last 60 s (monotonic clock): no bag;
  5. otherwise a new capture, named by the fault id.
  An open capture that would take the folder past the budget is closed there
  (``truncated``). Nothing is ever deleted; a skipped fault's record says why.
"""

from __future__ import annotations

import collections
import os
import struct
import time
from dataclasses import dataclass, field

NS = 1_000_000_000
DEFAULT_WINDOW_S = 30.0
DEFAULT_POST_S = 30.0
DEFAULT_MAX_MESSAGES = 20_000
DEFAULT_MAX_BYTES = 32 * 1024 * 1024
MESSAGE_OVERHEAD = 64      # bytes a bag adds per message (MCAP record, index), an estimate

RECORDING = 'recording'
COMPLETE = 'complete'
SHARED = 'shared'
SKIPPED = 'skipped'
TRUNCATED = 'truncated'
FAILED = 'failed'
INTERRUPTED = 'interrupted'
_STAMP = struct.Struct('<iI')
_U32 = struct.Struct('<I')


def header_stamp_ns(cdr: bytes) -> int:
    """header.stamp of a CDR message that starts with a std_msgs/Header, in ns.

    CDR (little endian, encapsulation 00 01 00 00): stamp.sec int32 and stamp.nanosec
    uint32 right after the 4-byte encapsulation header."""
    if len(cdr) < 12 or cdr[1] != 1:
        raise ValueError('not a little-endian CDR message with a header')
    sec, nsec = _STAMP.unpack_from(cdr, 4)
    return sec * NS + nsec


def header_step(cdr: bytes) -> int:
    """The uint32 ``step`` right after the header (TrunkState, StateEstimate, NormError);
    ValueError for bytes too short to hold it."""
    try:
        (n,) = _U32.unpack_from(cdr, 12)               # frame_id length, with its NUL
        pos = 12 + 4 + n
        pos += (-(pos - 4)) % 4                        # CDR aligns from the payload start
        return _U32.unpack_from(cdr, pos)[0]
    except struct.error:
        raise ValueError('CDR message too short for a header and a step') from None


class Ring:
    """The last ``window_s`` of one robot's messages: (t_ns, topic, payload)."""

    def __init__(self, window_s: float = DEFAULT_WINDOW_S,
                 max_messages: int = DEFAULT_MAX_MESSAGES, max_bytes: int = DEFAULT_MAX_BYTES):
        if not window_s > 0 or max_messages < 1 or max_bytes < 1:
            raise ValueError('ring: window_s, max_messages and max_bytes must be > 0')
        self.window_ns = int(window_s * NS)
        self.max_messages = int(max_messages)
        self.max_bytes = int(max_bytes)
        self.items: collections.deque = collections.deque()
        self.bytes = 0
        self.now_ns: int | None = None                 # newest sample stamp
        self.dropped = 0                               # dropped by the count / byte bounds

    def add(self, t_ns: int, topic: str, payload) -> None:
        now = self.now_ns
        if now is not None and t_ns < now - self.window_ns:
            self.items.clear()                         # a new run (time went back)
            self.bytes = 0
            now = None
        if now is None or t_ns > now:
            self.now_ns = now = t_ns
        items = self.items
        items.append((t_ns, topic, payload))
        self.bytes += len(payload)
        limit = now - self.window_ns
        while items[0][0] < limit:
            self.bytes -= len(items.popleft()[2])
        while len(items) > self.max_messages or self.bytes > self.max_bytes:
            self.bytes -= len(items.popleft()[2])
            self.dropped += 1

    def since(self, t0_ns: int) -> list:
        return [it for it in self.items if it[0] >= t0_ns]


@dataclass
class Capture:
    """One bag being written: the faults that share it, its window, what it holds."""
    robot: str
    path: str
    record_ids: list
    detect_ns: int
    start_ns: int
    end_ns: int
    writer: object
    state: str = RECORDING
    why: str = ''
    messages: int = 0
    bytes: int = 0
    first_ns: int | None = None
    last_ns: int | None = None
    counts: dict = field(default_factory=dict)

    @property
    def open(self) -> bool:
        return self.state == RECORDING


@dataclass
class StormPolicy:
    max_open: int = 2
    max_per_minute: int = 6
    disk_budget_bytes: int = 500 * 1024 * 1024

    def __post_init__(self):
        if self.max_open < 1 or self.max_per_minute < 1 or self.disk_budget_bytes < 1:
            raise ValueError('storm policy: max_open, max_per_minute and disk_budget_bytes '
                             'must be >= 1')


@dataclass
class Decision:
    action: str                     # 'new', 'share' or 'skip'
    why: str
    capture: Capture | None = None


def folder_bytes(folder: str) -> int:
    total = 0
    for root, _dirs, files in os.walk(folder):
        for f in files:
            try:
                total += os.lstat(os.path.join(root, f)).st_size
            except OSError:
                pass
    return total


class BlackBox:
    """Rings of every robot, the open captures and the storm policy.

    ``writer_factory(path, topics)`` opens a bag writer (``write(topic, t_ns, payload)``,
    ``flush()``, ``close()``) for ``topics`` {topic: type}; ``topic_types`` is that map.
    """

    def __init__(self, folder: str, topic_types: dict, writer_factory, *,
                 window_s: float = DEFAULT_WINDOW_S, pre_s: float = DEFAULT_WINDOW_S,
                 post_s: float = DEFAULT_POST_S, policy: StormPolicy | None = None,
                 max_messages: int = DEFAULT_MAX_MESSAGES, max_bytes: int = DEFAULT_MAX_BYTES,
                 clock=time.monotonic):
        if not 0 < pre_s <= window_s:
            raise ValueError(f'pre_s = {pre_s:g}: expected in (0, window_s = {window_s:g}]')
        if not post_s >= 0:
            raise ValueError(f'post_s = {post_s:g}: expected >= 0')
        self.folder = str(folder)
        self.topic_types = dict(topic_types)
        self.writer_factory = writer_factory
        self.window_s, self.pre_ns, self.post_ns = window_s, int(pre_s * NS), int(post_s * NS)
        self.policy = policy or StormPolicy()
        self.max_messages, self.max_bytes = max_messages, max_bytes
        self.clock = clock
        self.rings: dict[str, Ring] = {}
        self.captures: list[Capture] = []              # open ones
        self.opened_at: collections.deque = collections.deque()   # monotonic s
        self.used_bytes = folder_bytes(self.folder) if os.path.isdir(self.folder) else 0
        self.skipped = 0
        self.rejected = 0                              # payloads without a readable header

    def ring(self, robot: str) -> Ring:
        r = self.rings.get(robot)
        if r is None:
            r = self.rings[robot] = Ring(self.window_s, self.max_messages, self.max_bytes)
        return r

    # ------------------------------------------------------------------ per message
    def add(self, robot: str, topic: str, payload, t_ns: int | None = None) -> list[Capture]:
        """A message of ``robot`` (stream: t_ns from its header unless given). Returns the
        captures that closed on it."""
        ring = self.ring(robot)
        if t_ns is None:
            try:
                t_ns = header_stamp_ns(payload)
            except (ValueError, struct.error):
                self.rejected += 1                     # not a message of the graph: ignored
                return []
        ring.add(t_ns, topic, payload)
        if not self.captures:
            return []
        return self._feed(robot, t_ns, topic, payload)

    def add_global(self, topic: str, payload) -> list[Capture]:
        """A message every robot records (/diagnostics), at each robot's newest stamp."""
        closed = []
        for robot, ring in self.rings.items():
            if ring.now_ns is not None:
                closed += self.add(robot, topic, payload, ring.now_ns)
        return closed

    def _feed(self, robot, t_ns, topic, payload) -> list[Capture]:
        closed = []
        for cap in self.captures:
            if cap.robot != robot:
                continue
            if t_ns > cap.end_ns or t_ns < cap.start_ns:
                # past its post window, or before its start: the robot began a new run
                self._close(cap, COMPLETE, '' if t_ns > cap.end_ns else
                            'the run ended: stamps went back to a new run')
                closed.append(cap)
                continue
            if self.used_bytes + len(payload) + MESSAGE_OVERHEAD > \
                    self.policy.disk_budget_bytes:
                self._close(cap, TRUNCATED, 'disk budget reached')
                closed.append(cap)
                continue
            self._write(cap, t_ns, topic, payload)
        if closed:
            self.captures = [c for c in self.captures if c.open]
        return closed

    def _write(self, cap: Capture, t_ns: int, topic: str, payload) -> None:
        try:
            cap.writer.write(topic, t_ns, payload)
        except (OSError, ValueError) as exc:
            self._close(cap, FAILED, ' '.join(str(exc).split()))
            return
        n = len(payload) + MESSAGE_OVERHEAD
        cap.messages += 1
        cap.bytes += n
        self.used_bytes += n
        cap.counts[topic] = cap.counts.get(topic, 0) + 1
        cap.first_ns = t_ns if cap.first_ns is None else min(cap.first_ns, t_ns)
        cap.last_ns = t_ns if cap.last_ns is None else max(cap.last_ns, t_ns)

    # ------------------------------------------------------------------ faults
    def decide(self, robot: str) -> Decision:
        """The storm policy (module docstring) for a new fault of ``robot``."""
        for cap in self.captures:
            if cap.robot == robot:
                return Decision('share', f'shares the open capture {cap.path} (fault '
                                f'{cap.record_ids[0]})', cap)
        p = self.policy
        ring = self.ring(robot)
        need = ring.bytes + len(ring.items) * MESSAGE_OVERHEAD      # its pre window, at most
        if self.used_bytes + need > p.disk_budget_bytes:
            return Decision('skip', f'disk budget: the black box holds {self.used_bytes} '
                            f'bytes of {p.disk_budget_bytes}, the pre window needs {need}')
        if len(self.captures) >= p.max_open:
            return Decision('skip', f'{len(self.captures)} captures open (max_open '
                            f'{p.max_open})')
        now = self.clock()
        while self.opened_at and self.opened_at[0] < now - 60.0:
            self.opened_at.popleft()
        if len(self.opened_at) >= p.max_per_minute:
            return Decision('skip', f'{len(self.opened_at)} captures opened in the last '
                            f'minute (max_per_minute {p.max_per_minute})')
        return Decision('new', 'new capture')

    def capture(self, robot: str, record_id: int, detect_ns: int | None = None
                ) -> tuple[str, str, str]:
        """A new fault of ``robot`` at sample time ``detect_ns`` (default: its newest
        stamp): (bag path or '', state, why) as its record keeps them."""
        d = self.decide(robot)
        if d.action == 'share':
            d.capture.record_ids.append(record_id)
            return d.capture.path, SHARED, d.why
        if d.action == 'skip':
            self.skipped += 1
            return '', SKIPPED, d.why
        ring = self.ring(robot)
        if detect_ns is None:
            detect_ns = ring.now_ns or 0
        path = os.path.join(self.folder, f'fault_{record_id:06d}')
        try:
            os.makedirs(self.folder, exist_ok=True)
            writer = self.writer_factory(path, self.topic_types)
        except (OSError, ValueError) as exc:
            return '', FAILED, ' '.join(str(exc).split())
        cap = Capture(robot=robot, path=path, record_ids=[record_id], detect_ns=detect_ns,
                      start_ns=detect_ns - self.pre_ns, end_ns=detect_ns + self.post_ns,
                      writer=writer)
        self.opened_at.append(self.clock())
        self.captures.append(cap)
        for t_ns, topic, payload in ring.since(cap.start_ns):
            self._write(cap, t_ns, topic, payload)
            if not cap.open:
                break
        if cap.open:
            try:
                cap.writer.flush()                     # the pre window is on disk at once
            except (OSError, ValueError) as exc:
                self._close(cap, FAILED, ' '.join(str(exc).split()))
        if not cap.open:
            self.captures.remove(cap)
            return path, cap.state, cap.why
        return path, RECORDING, (f'{self.pre_ns / NS:g} s before and {self.post_ns / NS:g} s '
                                 'after the detection')

    def flush(self) -> None:
        for cap in list(self.captures):
            try:
                cap.writer.flush()
            except (OSError, ValueError) as exc:
                self._close(cap, FAILED, ' '.join(str(exc).split()))
        self.captures = [c for c in self.captures if c.open]

    def close_all(self, why: str = 'the fault manager stopped') -> list[Capture]:
        """Close every open capture (shutdown): complete bags, marked truncated."""
        closed = list(self.captures)
        for cap in closed:
            self._close(cap, TRUNCATED, why)
        self.captures = []
        return closed

    def _close(self, cap: Capture, state: str, why: str) -> None:
        if not cap.open:
            return
        cap.state, cap.why = state, why
        try:
            cap.writer.close()
        except (OSError, ValueError) as exc:
            cap.state, cap.why = FAILED, ' '.join(str(exc).split())
        if os.path.isdir(cap.path):                   # the real size replaces the estimate
            real = folder_bytes(cap.path)
            self.used_bytes += real - cap.bytes
            cap.bytes = real

    def describe(self, cap: Capture) -> str:
        """One line for the record: what the bag holds around the detection."""
        if cap.first_ns is None:
            return f'{cap.state}: empty' + (f' ({cap.why})' if cap.why else '')
        pre = (cap.detect_ns - cap.first_ns) / NS
        post = (cap.last_ns - cap.detect_ns) / NS
        text = (f'{cap.state}: {cap.messages} messages, {pre:.1f} s before and {post:.1f} s '
                f'after the detection, {cap.bytes} bytes')
        return text + (f' ({cap.why})' if cap.why else '')
