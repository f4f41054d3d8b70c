"""Reading and writing rosbag2 bags (MCAP storage) of the STR graph, without ROS.

Bags are written and read with `rosbags` (rosbag2 format, MCAP storage), so training,
evaluation and the dataset need no running ROS graph. The str_msgs definitions are taken
from the installed package (``share/str_msgs/msg``, found through AMENT_PREFIX_PATH) or,
in a source checkout, from ``src/str_msgs``.

A bag whose recorder was killed has no MCAP summary/footer and no ``metadata.yaml``;
:func:`read_messages` then falls back to a tolerant sequential scan of the ``.mcap``
file (every complete record is read), and :func:`recover_bag` rewrites such a bag into a
complete one.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import pathlib
import re
import struct
import sys
import zlib
from typing import Iterable, Iterator

import numpy as np

from .limits import STATE_BOUNDS, first_bad_state

TOPIC_STATE = 'str/state'
TOPIC_ESTIMATE = 'str/estimate'
TOPIC_NORM_ERROR = 'str/norm_error'
TOPIC_FAULT = 'str/fault'
TOPIC_FAULT_INJECTION = 'str/fault_injection'
TOPIC_STATISTICS = 'str/statistics'

T_TRUNK_STATE = 'str_msgs/msg/TrunkState'
T_STATE_ESTIMATE = 'str_msgs/msg/StateEstimate'
T_NORM_ERROR = 'str_msgs/msg/NormError'
T_FAULT_EVENT = 'str_msgs/msg/FaultEvent'
T_FAULT_INJECTION = 'str_msgs/msg/FaultInjection'
STR_MSG_NAMES = ('TrunkState', 'StateEstimate', 'NormError', 'FaultEvent', 'FaultInjection',
                 'ProfileStatistics')

# The rosbag2 format version written (Jazzy's rosbag2 writes 9).
BAG_VERSION = 9


class BagError(ValueError):
    """A bag that cannot be read or written as asked; the message says which and why."""


def _msg_dirs() -> list[pathlib.Path]:
    dirs = []
    for prefix in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        if prefix:
            dirs.append(pathlib.Path(prefix) / 'share' / 'str_msgs' / 'msg')
    # source checkout: src/str_driver/str_driver/bagio.py -> src/str_msgs/msg
    dirs.append(pathlib.Path(__file__).resolve().parents[2] / 'str_msgs' / 'msg')
    return dirs


def str_msgs_definitions() -> dict[str, str]:
    """Return {'str_msgs/msg/Name': msg text} of every .msg in the first folder that has at
    least the STR_MSG_NAMES (a type added to str_msgs is known to the bags at once)."""
    for d in _msg_dirs():
        if all((d / f'{n}.msg').is_file() for n in STR_MSG_NAMES):
            return {f'str_msgs/msg/{f.stem}': f.read_text() for f in sorted(d.glob('*.msg'))}
    raise BagError('str_msgs message definitions not found: build the workspace '
                   '(make build) and source scripts/env.sh, or run from a source checkout')


@functools.lru_cache(maxsize=1)
def typestore():
    """rosbags typestore of ROS 2 Jazzy plus the str_msgs types."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for name, text in str_msgs_definitions().items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


# ---------------------------------------------------------------------------- QoS

def qos_profile(reliable: bool = True, transient_local: bool = False, depth: int = 10):
    """A rosbags Qos tuple for the offered_qos_profiles of a connection."""
    from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness,
                                    QosReliability, QosTime)
    zero = QosTime(0, 0)
    return Qos(QosHistory.KEEP_LAST, depth,
               QosReliability.RELIABLE if reliable else QosReliability.BEST_EFFORT,
               QosDurability.TRANSIENT_LOCAL if transient_local else QosDurability.VOLATILE,
               zero, zero, QosLiveliness.AUTOMATIC, zero, False)


# Topic -> (type, Qos kwargs), as the nodes offer them (rosutil.QOS_STREAM / QOS_EVENTS).
GRAPH_TOPICS = {
    TOPIC_STATE: (T_TRUNK_STATE, dict(reliable=True, depth=1000)),
    TOPIC_ESTIMATE: (T_STATE_ESTIMATE, dict(reliable=True, depth=1000)),
    TOPIC_NORM_ERROR: (T_NORM_ERROR, dict(reliable=True, depth=1000)),
    TOPIC_FAULT: (T_FAULT_EVENT, dict(reliable=True, transient_local=True, depth=100)),
    TOPIC_FAULT_INJECTION: (T_FAULT_INJECTION, dict(reliable=True, transient_local=True,
                                                    depth=10)),
    TOPIC_STATISTICS: ('str_msgs/msg/ProfileStatistics', dict(reliable=True, depth=1000)),
}


# ---------------------------------------------------------------------------- writing

class BagWriter:
    """Write a rosbag2 MCAP bag: ``with BagWriter(path) as w: w.write(topic, t_ns, msg)``.

    ``msg`` may be a rosbags message object (serialized here) or CDR bytes as received
    from a raw subscription. ``flush()`` closes the pending MCAP chunk and pushes it to
    disk, so a recorder that is killed later loses only what came after the flush.
    """

    def __init__(self, path: str | os.PathLike):
        from rosbags.rosbag2 import StoragePlugin, Writer

        self.path = pathlib.Path(path)
        if self.path.exists():
            raise BagError(f'{self.path}: exists already; refusing to overwrite a bag')
        self._writer = Writer(self.path, version=BAG_VERSION, storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        self._conns: dict[str, object] = {}
        self._types: dict[str, str] = {}
        self.counts: dict[str, int] = {}

    def add_topic(self, topic: str, msgtype: str, qos=None) -> None:
        """Declare a topic (stored fully qualified, '/str/state', as rosbag2 records it)."""
        topic = _norm_topic(topic)
        if topic in self._conns:
            return
        store = typestore()
        if msgtype not in store.fielddefs:
            raise BagError(f'{self.path}: unknown message type {msgtype!r} for topic {topic}')
        if qos is None:
            kw = GRAPH_TOPICS.get(topic, (None, {}))[1]
            qos = qos_profile(**kw)
        self._conns[topic] = self._writer.add_connection(
            '/' + topic.lstrip('/'), msgtype, typestore=store, offered_qos_profiles=[qos])
        self._types[topic] = msgtype
        self.counts[topic] = 0

    def write(self, topic: str, t_ns: int, msg) -> None:
        topic = _norm_topic(topic)
        if topic not in self._conns:
            default = GRAPH_TOPICS.get(topic)
            if default is None:
                raise BagError(f'{self.path}: topic {topic} was not added')
            self.add_topic(topic, default[0])
        if isinstance(msg, (bytes, bytearray, memoryview)):
            data = bytes(msg)
        else:
            data = typestore().serialize_cdr(msg, self._types[topic])
        self._writer.write(self._conns[topic], int(t_ns), data)
        self.counts[topic] += 1

    def flush(self) -> None:
        storage = self._writer.storage
        if storage is not None and storage.chunk.bio.tell():
            storage.close_chunk()
        if storage is not None:
            storage.bio.flush()
            os.fsync(storage.bio.fileno())

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ---------------------------------------------------------------------------- messages

def _ts():
    return typestore().types


def make_header(t_ns: int, frame_id: str = ''):
    T = _ts()
    stamp = T['builtin_interfaces/msg/Time'](sec=int(t_ns // 1_000_000_000),
                                              nanosec=int(t_ns % 1_000_000_000))
    return T['std_msgs/msg/Header'](stamp=stamp, frame_id=frame_id)


def make_trunk_state(t_ns: int, step: int, u1: float, u2: float, tip, frame_id='base'):
    T = _ts()
    point = T['geometry_msgs/msg/Point'](x=float(tip[0]), y=float(tip[1]), z=float(tip[2]))
    return T[T_TRUNK_STATE](header=make_header(t_ns, frame_id), step=int(step),
                            u1=float(u1), u2=float(u2), tip=point)


def make_fault_injection(t_ns: int, step: int, fault: int, detail: str = ''):
    T = _ts()
    return T[T_FAULT_INJECTION](header=make_header(t_ns), step=int(step),
                                fault=int(fault), detail=detail)


def stamp_ns(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


# ---------------------------------------------------------------------------- reading

@dataclasses.dataclass
class BagMessage:
    topic: str
    msgtype: str
    log_time_ns: int
    data: bytes

    def decode(self, where: str = '', index: int | None = None):
        """The rosbags message; a payload that does not deserialize -> one-line BagError
        naming the bag (``where``), the topic and the message index."""
        try:
            return typestore().deserialize_cdr(self.data, self.msgtype)
        except Exception as exc:  # noqa: BLE001 - rosbags raises several types on bad CDR
            at = f' message #{index}' if index is not None else ' a message'
            raise BagError(f'{where or "bag"}: topic {self.topic}:{at} ({self.msgtype}) '
                           f'cannot be deserialized ({type(exc).__name__}: '
                           f'{_one_line(exc)[:200]})') from None


def _check_bag_path(path: pathlib.Path) -> None:
    if not path.exists():
        raise BagError(f'{path}: no such bag')
    if path.is_dir() and not (path / 'metadata.yaml').exists() and not list(path.glob('*.mcap')):
        raise BagError(f'{path}: not a rosbag2 bag (no metadata.yaml and no .mcap file)')


def bag_topics(path: str | os.PathLike) -> dict[str, tuple[str, int]]:
    """{topic: (msgtype, count)} of a bag."""
    out: dict[str, list] = {}
    for m in read_messages(path):
        entry = out.setdefault(m.topic, [m.msgtype, 0])
        entry[1] += 1
    return {k: (v[0], v[1]) for k, v in out.items()}


def read_messages(path: str | os.PathLike,
                  topics: Iterable[str] | None = None) -> Iterator[BagMessage]:
    """Yield the messages of a bag in log-time order (optionally only some topics)."""
    path = pathlib.Path(path)
    _check_bag_path(path)
    wanted = set(_norm_topic(t) for t in topics) if topics is not None else None
    if path.is_dir() and (path / 'metadata.yaml').exists():
        yield from _read_rosbags(path, wanted)
    else:
        mcaps = [path] if path.is_file() else sorted(path.glob('*.mcap'))
        for f in mcaps:
            yield from _scan_mcap(f, wanted, path)


def _norm_topic(topic: str) -> str:
    return topic.lstrip('/')


def _read_rosbags(path: pathlib.Path, wanted) -> Iterator[BagMessage]:
    from rosbags.rosbag2 import Reader
    try:
        reader = Reader(path)
        reader.open()
    except Exception as exc:  # rosbags raises several error types for corrupt files
        raise BagError(f'{path}: cannot open bag: {exc}') from exc
    try:
        conns = [c for c in reader.connections
                 if wanted is None or _norm_topic(c.topic) in wanted]
        if not conns:  # rosbags reads every topic for an empty filter
            return
        try:
            for conn, t_ns, raw in reader.messages(connections=conns):
                yield BagMessage(_norm_topic(conn.topic), conn.msgtype, int(t_ns), bytes(raw))
        except BagError:
            raise
        except Exception as exc:
            raise BagError(f'{path}: corrupt bag data: {exc}') from exc
    finally:
        reader.close()


def _scan_mcap(file: pathlib.Path, wanted, bag: pathlib.Path | None = None
               ) -> Iterator[BagMessage]:
    """Tolerant sequential read of an MCAP file that may lack its summary (killed recorder).

    Every complete record is returned; a truncated tail is ignored.
    """
    from mcap.exceptions import McapError
    from mcap.records import Channel, Chunk, Message, Schema
    from mcap.stream_reader import StreamReader

    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, str]] = {}

    def handle(rec):
        if isinstance(rec, Schema):
            schemas[rec.id] = rec.name
        elif isinstance(rec, Channel):
            channels[rec.id] = (_norm_topic(rec.topic), schemas.get(rec.schema_id, ''))
        elif isinstance(rec, Message):
            topic, msgtype = channels[rec.channel_id]
            if wanted is None or topic in wanted:
                return BagMessage(topic, msgtype, int(rec.log_time), bytes(rec.data))
        return None

    from mcap.records import Footer

    complete, count = False, 0
    with open(file, 'rb') as fh:
        try:
            reader = StreamReader(fh, skip_magic=False, emit_chunks=False)
            for rec in reader.records:
                if isinstance(rec, Chunk):
                    continue
                if isinstance(rec, Footer):
                    complete = True
                    continue
                out = handle(rec)
                if out is not None:
                    count += 1
                    yield out
        except KeyError as exc:
            raise BagError(f'{file}: message on an undeclared channel') from exc
        except (McapError, EOFError, ValueError, OSError, struct.error, zlib.error):
            pass  # truncated or corrupt tail: keep what was read
        except Exception as exc:  # noqa: BLE001 - any other decoder failure of the tail
            if count == 0:
                raise BagError(f'{file}: not readable as MCAP ({type(exc).__name__}: '
                               f'{_one_line(exc)})') from exc
    if not complete:
        _note_unfinished(file, count, bag or file)


def _one_line(text) -> str:
    return ' '.join(str(text).split())


_NOTED: set[str] = set()


def _note_unfinished(file: pathlib.Path, count: int, bag: pathlib.Path) -> None:
    """Tell the user (once per file, one line on stderr) that a bag is unfinished and how
    to make it a complete one."""
    key = str(file)
    if key in _NOTED:
        return
    _NOTED.add(key)
    src = bag
    print(f'note: {file} is an unfinished recording (no MCAP footer: the recorder was '
          f'killed or the file was cut); read the {count} complete message(s) of the '
          f'selected topics; to write a complete bag: python3 -m str_driver.bagio recover '
          f'{src} {src}_recovered', file=sys.stderr, flush=True)


def recover_bag(src: str | os.PathLike, dst: str | os.PathLike) -> dict[str, int]:
    """Rewrite a bag (possibly truncated by a killed recorder) into a complete bag at dst."""
    src = pathlib.Path(src)
    msgs = list(read_messages(src))
    with BagWriter(dst) as w:
        for m in msgs:
            w.add_topic(m.topic, m.msgtype)
            w.write(m.topic, m.log_time_ns, m.data)
        return dict(w.counts)


# ---------------------------------------------------------------------------- STR runs

@dataclasses.dataclass
class StateSeries:
    """The str/state samples of a bag. Shapes: step (n,), stamp (n,) s, X (n, 5) u1 u2 x y z."""

    path: str
    step: np.ndarray
    stamp: np.ndarray
    X: np.ndarray
    frame_id: str

    @property
    def n(self) -> int:
        return len(self.step)

    def sample_period(self) -> float:
        """Median stamp difference per step, seconds."""
        if self.n < 2:
            raise BagError(f'{self.path}: fewer than 2 samples on {TOPIC_STATE}; '
                           'cannot tell the sample period')
        dt = np.diff(self.stamp) / np.maximum(np.diff(self.step.astype(np.int64)), 1)
        return float(np.median(dt))

    def gaps(self) -> list[tuple[int, int]]:
        """[(last step before the gap, first step after)] where steps are not consecutive."""
        d = np.diff(self.step.astype(np.int64))
        return [(int(self.step[i]), int(self.step[i + 1])) for i in np.nonzero(d != 1)[0]]


def read_states(path: str | os.PathLike, topic: str = TOPIC_STATE,
                allow_nan: bool = False) -> StateSeries:
    """Read the TrunkState samples of a bag; a clear BagError when they are missing or bad."""
    topic = _norm_topic(topic)
    rows, steps, stamps, frame = [], [], [], ''
    for i, m in enumerate(read_messages(path, [topic])):
        if m.msgtype != T_TRUNK_STATE:
            raise BagError(f'{path}: topic {topic} has type {m.msgtype}, expected {T_TRUNK_STATE}')
        msg = m.decode(str(path), i)
        steps.append(int(msg.step))
        stamps.append(stamp_ns(msg.header) * 1e-9)
        rows.append((msg.u1, msg.u2, msg.tip.x, msg.tip.y, msg.tip.z))
        frame = msg.header.frame_id
    if not rows:
        have = ', '.join(sorted(bag_topics(path))) or 'none'
        raise BagError(f'{path}: no messages on topic {topic} (topics in the bag: {have})')
    return _state_series(path, topic, np.asarray(steps, dtype=np.int64),
                         np.asarray(stamps, dtype=np.float64),
                         np.asarray(rows, dtype=np.float64), frame, allow_nan)


def _state_series(path, topic: str, step: np.ndarray, stamps: np.ndarray, X: np.ndarray,
                  frame: str, allow_nan: bool) -> StateSeries:
    """The checks and the ordering of read_states on decoded columns."""
    if not allow_nan:
        # limits.py: finite, |u| <= U_BOUND_STEPS, tip inside the workspace box
        bad = first_bad_state(X)
        if bad is not None:
            n_bad = int((~np.isfinite(X).all(axis=1)
                         | (np.abs(np.nan_to_num(X)) > np.asarray(STATE_BOUNDS)).any(axis=1))
                        .sum())
            raise BagError(f'{path}: {topic} step {int(step[bad[0]])}: {bad[1]} '
                           f'({n_bad} such sample(s))')
    order = np.argsort(step, kind='stable')
    step, X, stamp = step[order], X[order], stamps[order]
    if step.size > 1 and np.any(step[1:] == step[:-1]):      # sorted: equal neighbours
        raise BagError(f'{path}: duplicate step numbers on {topic}')
    return StateSeries(str(path), step, stamp, X, frame)


@dataclasses.dataclass
class Injection:
    step: int
    fault: int
    detail: str
    stamp: float


def read_fault_injections(path: str | os.PathLike) -> list[Injection]:
    return _injections(path, read_messages(path, [TOPIC_FAULT_INJECTION]))


def _injections(path, msgs) -> list[Injection]:
    """FaultInjection messages (read_messages items) -> Injections sorted by step."""
    out = []
    for i, m in enumerate(msgs):
        if m.msgtype != T_FAULT_INJECTION:
            raise BagError(f'{path}: topic {TOPIC_FAULT_INJECTION} has type {m.msgtype}, '
                           f'expected {T_FAULT_INJECTION}')
        got = _decode_fault_injection(m.data)
        if got is None:            # not the plain layout: the typestore decodes (or words
            msg = m.decode(str(path), i)           # the error)
            got = Injection(int(msg.step), int(msg.fault), str(msg.detail),
                            stamp_ns(msg.header) * 1e-9)
        out.append(got)
    return sorted(out, key=lambda i: i.step)


def _decode_fault_injection(data: bytes) -> Injection | None:
    """A FaultInjection CDR payload (little endian) without the rosbags typestore (whose
    import costs each offline process ~0.15 s); None for anything unexpected."""
    try:
        if len(data) < 4 or data[0] != 0 or data[1] != 1:
            return None
        b = memoryview(data)[4:]
        sec, nsec, n_frame = struct.unpack_from('<iII', b, 0)
        if n_frame < 1 or b[12 + n_frame - 1] != 0:
            return None
        o = (12 + n_frame + 3) // 4 * 4
        step, fault = struct.unpack_from('<IB', b, o)
        o = (o + 5 + 3) // 4 * 4
        n_det, = struct.unpack_from('<I', b, o)
        end = o + 4 + n_det
        if n_det < 1 or end > len(b) or b[end - 1] != 0 or len(b) - end > 3:
            return None
        detail = bytes(b[o + 4:end - 1]).decode('utf-8')
    except (struct.error, IndexError, UnicodeDecodeError):
        return None
    return Injection(int(step), int(fault), detail, (sec * 1_000_000_000 + nsec) * 1e-9)


# ---------------------------------------------------------------------------- one pass

@dataclasses.dataclass
class RunData:
    """What the offline tools read from a bag: the states and the fault injections."""

    states: StateSeries
    injections: list


@dataclasses.dataclass
class _MessageBlock:
    """Consecutive MCAP message records of one channel with payloads of one size, as
    found by the fast walker: payloads (count, size) uint8 (a view of the file's bytes)
    and their log times; ``messages()`` gives them as BagMessages."""

    topic: str
    msgtype: str
    log_time_ns: np.ndarray
    payloads: np.ndarray

    def messages(self) -> list:
        return [BagMessage(self.topic, self.msgtype, int(t), bytes(p))
                for t, p in zip(self.log_time_ns.tolist(), self.payloads)]


def _expand(items) -> list:
    """BagMessages of a walker's list (message blocks expanded)."""
    out = []
    for m in items:
        if isinstance(m, _MessageBlock):
            out.extend(m.messages())
        else:
            out.append(m)
    return out


_MIN_BLOCK = 16          # same-size records checked as one block from this many on


_MCAP_MAGIC = b'\x89MCAP0\r\n'
_REC_HEAD = struct.Struct('<BQ')          # opcode, record length
_MSG_HEAD = struct.Struct('<HIQ')         # channel id, sequence, log time
_OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x02, 0x03, 0x04, 0x05, 0x06


def read_run(path: str | os.PathLike, topic: str = TOPIC_STATE,
             allow_nan: bool = False, injections: bool = True) -> RunData:
    """read_states + read_fault_injections in ONE read of the bag (same results, same
    errors).

    Fast path for the common bag (complete MCAP files with uncompressed chunks, the
    files named by ``metadata.yaml`` read with the C YAML loader, or the folder's .mcap
    files): the file is read once, its records walked with ``struct`` (a run of records
    of one channel and one size is taken as one block, checked with numpy), and the
    TrunkState payloads (CDR little endian, one frame_id length) decoded as columns
    with numpy.  Anything else (compressed chunks, an unfinished recording, another
    storage) takes the generic reader (:func:`read_messages`), once, for both topics.
    injections=False: the states only (read_states, fast), ``injections`` is [].
    """
    topic = _norm_topic(topic)
    p = pathlib.Path(path)
    _check_bag_path(p)
    msgs = None
    files = _mcap_files(p)
    if files is not None:
        msgs = []
        for f in files:
            got = _walk_mcap(f)
            if got is None:
                msgs = None
                break
            msgs.extend(got)
    if msgs is None:    # generic path, one pass over both topics
        msgs = list(read_messages(p, [topic, TOPIC_FAULT_INJECTION] if injections
                                  else [topic]))
    states = [m for m in msgs if m.topic == topic]
    inj_msgs = [m for m in msgs if m.topic == TOPIC_FAULT_INJECTION] if injections else []
    for m in states:
        if m.msgtype != T_TRUNK_STATE:
            raise BagError(f'{path}: topic {topic} has type {m.msgtype}, expected {T_TRUNK_STATE}')
    if not states:
        have = ', '.join(sorted(bag_topics(path))) or 'none'
        raise BagError(f'{path}: no messages on topic {topic} (topics in the bag: {have})')
    cols = _decode_trunk_states([m.payloads if isinstance(m, _MessageBlock) else m.data
                                 for m in states])
    if cols is None:
        states = _expand(states)
        rows, steps, stamps = [], [], []
        for i, m in enumerate(states):
            msg = m.decode(str(path), i)
            steps.append(int(msg.step))
            stamps.append(stamp_ns(msg.header) * 1e-9)
            rows.append((msg.u1, msg.u2, msg.tip.x, msg.tip.y, msg.tip.z))
            frame = msg.header.frame_id
        cols = (np.asarray(steps, dtype=np.int64), np.asarray(stamps, dtype=np.float64),
                np.asarray(rows, dtype=np.float64), frame)
    series = _state_series(path, topic, *cols, allow_nan)
    return RunData(series, _injections(path, _expand(inj_msgs)))


def _mcap_files(path: pathlib.Path) -> list[pathlib.Path] | None:
    """The MCAP files of a bag for the fast path, None when the generic reader must
    decide (a metadata.yaml that is not plain uncompressed MCAP, or unreadable)."""
    if path.is_file():
        return [path]
    meta = path / 'metadata.yaml'
    if not meta.exists():
        return sorted(path.glob('*.mcap'))
    try:
        text = meta.read_text()
        names = _plain_metadata_files(text)
        if names is None:                   # not the writers' plain layout: parse it
            import yaml
            loader = getattr(yaml, 'CSafeLoader', yaml.SafeLoader)
            info = yaml.load(text, Loader=loader)['rosbag2_bagfile_information']
            if info.get('storage_identifier') != 'mcap' or info.get('compression_format') \
                    or info.get('compression_mode'):
                return None
            names = [str(f) for f in info['relative_file_paths']]
        files = [path / f for f in names]
    except Exception:  # noqa: BLE001 - any problem: let the generic reader report it
        return None
    return files if files and all(f.is_file() for f in files) else None


_META_KEY = re.compile(r"^  (storage_identifier|compression_format|compression_mode|"
                       r"relative_file_paths):(.*)$", re.M)
_META_FILE = re.compile(r"  - ([A-Za-z0-9_.\-]+\.mcap)\n")


def _plain_metadata_files(text: str) -> list[str] | None:
    """relative_file_paths of a metadata.yaml in the layout rosbag2 and rosbags write
    (two-space keys, uncompressed mcap, plain file names), without a YAML parse; None
    for anything else (then the YAML is parsed)."""
    if not text.startswith("rosbag2_bagfile_information:\n"):
        return None
    keys = {}
    for m in _META_KEY.finditer(text):
        if m.group(1) in keys:
            return None
        keys[m.group(1)] = m
    if len(keys) != 4 or keys["storage_identifier"].group(2).strip() != "mcap" \
            or keys["compression_format"].group(2).strip() not in ("''", '""') \
            or keys["compression_mode"].group(2).strip() not in ("''", '""') \
            or keys["relative_file_paths"].group(2).strip():
        return None
    pos, names = keys["relative_file_paths"].end() + 1, []
    while (m := _META_FILE.match(text, pos)) is not None:
        names.append(m.group(1))
        pos = m.end()
    if not names or (pos < len(text) and text[pos:pos + 3] == "  -"):
        return None
    return names


def _walk_mcap(file: pathlib.Path) -> list | None:
    """The messages of a complete MCAP file whose chunks are uncompressed, in file
    order (BagMessages, and _MessageBlocks for runs of records of one channel and one
    size); None for anything else (the generic reader handles it)."""
    try:
        buf = file.read_bytes()
    except OSError:
        return None
    if len(buf) < 16 or buf[:8] != _MCAP_MAGIC or buf[-8:] != _MCAP_MAGIC:
        return None
    unpack = struct.unpack_from
    head, mhead = _REC_HEAD.unpack_from, _MSG_HEAD.unpack_from
    arr = np.frombuffer(buf, dtype=np.uint8)
    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, str]] = {}
    out: list[BagMessage] = []
    add = out.append

    def records(lo: int, hi: int) -> bool:
        pos = lo
        while pos < hi:
            if pos + 9 > hi:
                return False
            op, ln = head(buf, pos)
            c = pos + 9
            pos = c + ln
            if pos > hi:
                return False
            if op == _OP_MESSAGE:
                S = 9 + ln                      # a run of records like this one?
                n_max = (hi - (c - 9)) // S
                if ln >= 22 and n_max >= _MIN_BLOCK:
                    run = _same_records(arr, c - 9, S, n_max)
                    if run >= _MIN_BLOCK:
                        cid, _, _ = mhead(buf, c)
                        topic, msgtype = channels[cid]
                        v = arr[c - 9:c - 9 + run * S].reshape(run, S)
                        add(_MessageBlock(topic, msgtype,
                                          np.ascontiguousarray(v[:, 15:23]).view('<u8')[:, 0],
                                          v[:, 31:]))
                        pos = c - 9 + run * S
                        continue
                cid, _, t = mhead(buf, c)
                topic, msgtype = channels[cid]
                add(BagMessage(topic, msgtype, t, buf[c + 22:pos]))
            elif op == _OP_CHUNK:
                n_c, = unpack('<I', buf, c + 28)
                if buf[c + 32:c + 32 + n_c] != b'':     # compressed: not handled here
                    return False
                r0 = c + 32 + n_c + 8
                if not records(r0, r0 + unpack('<Q', buf, c + 32 + n_c)[0]):
                    return False
            elif op == _OP_SCHEMA:
                sid, n_s = unpack('<HI', buf, c)
                schemas[sid] = buf[c + 6:c + 6 + n_s].decode()
            elif op == _OP_CHANNEL:
                cid, sid, n_t = unpack('<HHI', buf, c)
                channels[cid] = (_norm_topic(buf[c + 8:c + 8 + n_t].decode()),
                                 schemas.get(sid, ''))
            elif op == _OP_FOOTER:
                return True
        return True

    try:
        ok = records(8, len(buf) - 8)
    except (KeyError, struct.error, UnicodeDecodeError):
        return None
    return out if ok else None


def _same_records(arr: np.ndarray, p0: int, S: int, n_max: int) -> int:
    """How many records from byte p0 on have the first one's opcode, length (so size S)
    and channel id: rows of S bytes compared with numpy."""
    v = arr[p0:p0 + n_max * S].reshape(n_max, S)
    ok = (v[:, :11] == v[0, :11]).all(axis=1)      # opcode, record length, channel id
    return n_max if ok.all() else int(np.argmin(ok))


def _decode_trunk_states(payloads: list) -> tuple | None:
    """Columns (step (n,), stamp (n,) s, X (n, 5), frame_id) of TrunkState CDR payloads,
    vectorised; None unless every payload is little-endian CDR of one length with one
    frame_id length (then the per-message decoder is used)."""
    if not payloads:
        return None
    size = payloads[0].shape[1] if isinstance(payloads[0], np.ndarray) else len(payloads[0])
    if size < 16:
        return None
    parts = []
    for d in payloads:                 # bytes, or (count, size) blocks of the fast walker
        if isinstance(d, np.ndarray):
            if d.shape[1] != size:
                return None
            parts.append(d)
        else:
            if len(d) != size:
                return None
            parts.append(np.frombuffer(d, dtype=np.uint8).reshape(1, size))
    raw = parts[0] if len(parts) == 1 else np.concatenate(parts)
    if not (np.all(raw[:, 0] == 0) and np.all(raw[:, 1] == 1)):   # CDR_LE encapsulation
        return None
    body = raw[:, 4:]

    def col(off, dtype, width):
        return np.ascontiguousarray(body[:, off:off + width]).view(dtype)[:, 0]

    n_frame = col(8, '<u4', 4)
    if not np.all(n_frame == n_frame[0]) or n_frame[0] < 1:
        return None
    L = int(n_frame[0])                          # includes the terminating NUL
    o_step = (12 + L + 3) // 4 * 4
    o_u = (o_step + 4 + 7) // 8 * 8
    if o_u + 40 != size - 4:
        return None
    sec = col(0, '<i4', 4).astype(np.int64)
    nsec = col(4, '<u4', 4).astype(np.int64)
    stamp = (sec * 1_000_000_000 + nsec).astype(np.float64) * 1e-9
    step = col(o_step, '<u4', 4).astype(np.int64)
    X = np.ascontiguousarray(body[:, o_u:o_u + 40]).view('<f8').astype(np.float64)
    frame = bytes(body[-1, 12:12 + L - 1]).decode('utf-8', errors='replace')
    return step, stamp, X, frame


def fault_onset(injections: list[Injection]) -> tuple[int | None, int]:
    """(first step with a fault active, its kind) or (None, 0) for a healthy run."""
    for inj in injections:
        if inj.fault != 0:
            return inj.step, inj.fault
    return None, 0


def write_run(path, step, stamp, u, tip, fault, details: dict[int, str] | None = None,
              frame_id: str = 'base') -> None:
    """Write a run (arrays, e.g. a simulator SimRun) as str/state + str/fault_injection.

    step (n,), stamp (n,) seconds, u (n, 2), tip (n, 3) metres, fault (n,) active kind.
    A FaultInjection is written at the first sample and at every change of `fault`, as
    the driver node publishes them.
    """
    details = details or {}
    with BagWriter(path) as w:
        w.add_topic(TOPIC_STATE, T_TRUNK_STATE)
        w.add_topic(TOPIC_FAULT_INJECTION, T_FAULT_INJECTION)
        prev = None
        for k in range(len(step)):
            t_ns = int(round(float(stamp[k]) * 1e9))
            if prev is None or int(fault[k]) != prev:
                prev = int(fault[k])
                w.write(TOPIC_FAULT_INJECTION, t_ns,
                        make_fault_injection(t_ns, int(step[k]), prev, details.get(prev, '')))
            w.write(TOPIC_STATE, t_ns,
                    make_trunk_state(t_ns, int(step[k]), u[k, 0], u[k, 1], tip[k], frame_id))



def main(argv=None) -> int:
    """``python3 -m str_driver.bagio recover SRC DST``: rewrite an unfinished bag."""
    import argparse

    ap = argparse.ArgumentParser(prog='python3 -m str_driver.bagio',
                                 description='bag utilities of the STR project')
    sub = ap.add_subparsers(dest='cmd', required=True)
    rec = sub.add_parser('recover', help='rewrite an unfinished (killed recorder) bag into a '
                         'complete rosbag2 MCAP bag')
    rec.add_argument('src')
    rec.add_argument('dst', help='new bag folder (must not exist)')
    args = ap.parse_args(argv)
    try:
        counts = recover_bag(args.src, args.dst)
    except (BagError, OSError) as exc:
        print(f'error: {_one_line(exc)}', file=sys.stderr)
        return 2
    print(f'recovered {sum(counts.values())} message(s) into {args.dst}: ' +
          ', '.join(f'{t} {c}' for t, c in sorted(counts.items())))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
