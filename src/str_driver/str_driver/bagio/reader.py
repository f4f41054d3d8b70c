"""Reading bags of the STR graph: every message (:func:`read_messages`), and the run (one
recording) as the offline tools use it: the states (:func:`read_states`), the fault
injections (:func:`read_fault_injections`), both in one read (:func:`read_run`).

The generic reader is rosbags for a bag folder with ``metadata.yaml``, and a tolerant
sequential scan (the mcap library's stream reader) for a bare .mcap file, a folder
without ``metadata.yaml`` (the layout a killed recorder leaves) or a bag whose .mcap
file is cut (no MCAP footer, with its ``metadata.yaml`` kept): every complete record is
read, a truncated tail ignored, and the user told once per file on stderr how to make it a
complete bag (:mod:`.recovery`). :func:`read_run` first tries the fast path
(:mod:`.mcapscan`) and takes the generic reader, once, for anything it declines. The
replay also reads here the QoS each topic was recorded with (:func:`recorded_qos`).

Invariants:

- Same data and same errors whichever path reads a bag (tested on every committed bag).
- Every file of a bag is checked before it is read (:func:`bag_files`): a regular file
  after resolving symlinks, and the files metadata.yaml names inside the bag folder.
- Every problem is a one-line :class:`BagError` naming the bag: no such bag, not a bag,
  corrupt data, a payload that does not deserialize (topic and message index), a topic of
  the wrong type, no messages on the topic, states out of the stated bounds
  (:mod:`str_driver.limits`, unless ``allow_nan``).
- States come in arrival order, the order they were logged (log time; equal log times
  in file order, as rosbags gives them), never sorted by step: the segment rule
  (:mod:`str_driver.segments`) sees them in the order the live nodes did, so a step that
  goes backwards or repeats is a break offline as it is live; such a bag is noted once
  per process on stderr with the number of breaks it makes.  Injections sorted by step.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import struct
import sys
import zlib
from typing import Iterable, Iterator

import numpy as np

from ..limits import bad_state_rows, first_bad_state
from ..nesting import NestingError, check_yaml_nesting
from ..segments import new_runs
from ..topics import T_FAULT_INJECTION, T_TRUNK_STATE, TOPIC_FAULT_INJECTION, TOPIC_STATE
from . import chunks, mcapscan
from .common import BagError, BagMessage, norm_topic, one_line, require_regular_file, stamp_ns


def check_bag_path(path: pathlib.Path) -> None:
    """BagError unless ``path`` exists and is a .mcap file or a folder with a
    metadata.yaml or a .mcap file, every file of it (:func:`bag_files`, and the folder's
    .mcap files the fast scan reads) is a regular file inside the bag, and its MCAP files
    keep the chunk bounds of :mod:`.chunks` (checked before any reader decompresses)."""
    if not path.exists():
        raise BagError(f'{path}: no such bag')
    if path.is_dir() and not (path / 'metadata.yaml').exists() and not list(path.glob('*.mcap')):
        raise BagError(f'{path}: not a rosbag2 bag (no metadata.yaml and no .mcap file)')
    files = bag_files(path)
    if path.is_dir():
        for f in sorted(path.glob('*.mcap')):     # what the fast scan reads
            require_regular_file(f)
            files.append(f)
    for f in dict.fromkeys(files):
        if f.exists():
            chunks.check_chunks(f)


def bag_files(path: pathlib.Path) -> list[pathlib.Path]:
    """The storage files of a bag, checked before anything is read from them: the .mcap
    file itself, the folder's .mcap files, or the relative_file_paths of its
    metadata.yaml (each a plain relative name inside the folder: an absolute path or one
    with '..' would read another bag under this bag's name). Every file that exists must
    be a regular file after resolving symlinks (a FIFO or /dev/zero would block or be
    read forever); the metadata.yaml too. A metadata.yaml that does not parse, or a
    listed file that is missing, is left to rosbags, which words that error."""
    if not path.is_dir():
        require_regular_file(path)
        return [path]
    meta = path / 'metadata.yaml'
    if not meta.exists():
        files = sorted(path.glob('*.mcap'))
        for f in files:
            require_regular_file(f)
        return files
    require_regular_file(meta)
    check_metadata(meta)
    names = _metadata_file_names(meta)
    if names is None:
        return []
    files = []
    for name in names:
        rel = pathlib.PurePath(name)
        if rel.is_absolute() or '..' in rel.parts or not rel.parts:
            raise BagError(f'{meta}: relative_file_paths entry {name!r} is not a file name '
                           f'inside the bag folder (absolute or with ..); refused')
        f = path / rel
        if f.exists() or f.is_symlink():
            require_regular_file(f)
        files.append(f)
    return files


def check_metadata(meta: pathlib.Path) -> None:
    """BagError naming ``meta`` and the line when the metadata.yaml nests deeper than
    :data:`str_driver.nesting.MAX_NESTING` levels (rosbag2 writes 8: the YAML parsers
    recurse once per level and would end in RecursionError), or when it asks for
    rosbag2's file or message compression (:mod:`.chunks` bounds MCAP's own chunk
    compression only; rosbag2's is refused, never decompressed).  A metadata.yaml that
    does not parse is left to rosbags, which words that error."""
    try:
        text = meta.read_text()
        check_yaml_nesting(text)
    except NestingError as exc:
        raise BagError(f'{meta}: {exc}; not a rosbag2 metadata.yaml') from None
    except (OSError, UnicodeDecodeError):
        return
    names = mcapscan.plain_metadata_files(text)     # the writers' layout: uncompressed
    if names is not None:
        return
    try:
        import yaml
        loader = getattr(yaml, 'CSafeLoader', yaml.SafeLoader)
        info = yaml.load(text, Loader=loader)['rosbag2_bagfile_information']
        mode, fmt = (str(info.get(k) or '').strip() for k in ('compression_mode',
                                                             'compression_format'))
    except Exception:  # noqa: BLE001 - rosbags reports a bad metadata.yaml
        return
    if mode.lower() not in ('', 'none') or fmt.lower() not in ('', 'none'):
        raise BagError(f'{meta}: rosbag2 compression (compression_mode {mode or "none"!s}, '
                       f'compression_format {fmt or "none"!s}) is not supported: bags are read '
                       f'without rosbag2 compression (MCAP chunk compression, zstd or lz4, '
                       f'is read within the chunk bounds); convert it to an uncompressed '
                       f'bag first (ros2 bag convert)')


def _metadata_file_names(meta: pathlib.Path) -> list[str] | None:
    """relative_file_paths of a metadata.yaml as strings; None when it does not parse."""
    try:
        text = meta.read_text()
        names = mcapscan.plain_metadata_files(text)
        if names is None:
            import yaml
            loader = getattr(yaml, 'CSafeLoader', yaml.SafeLoader)
            names = yaml.load(text, Loader=loader)['rosbag2_bagfile_information'][
                'relative_file_paths']
        return [str(f) for f in names]
    except Exception:  # noqa: BLE001 - rosbags reports a bad metadata.yaml
        return None


def _unfinished(files: list[pathlib.Path]) -> bool:
    """True when some existing file of the bag is an MCAP file cut short: it starts with
    the MCAP magic but does not end with it (cut after its data, or its recorder killed:
    no summary / footer). A file that does not start with the magic is not MCAP: rosbags
    words that error."""
    n = len(mcapscan.MCAP_MAGIC)
    for f in files:
        try:
            with open(f, 'rb') as fh:
                if fh.read(n) != mcapscan.MCAP_MAGIC:
                    continue
                size = fh.seek(0, os.SEEK_END)
                fh.seek(max(size - n, 0))
                if size < 2 * n or fh.read() != mcapscan.MCAP_MAGIC:
                    return True
        except OSError:
            continue                        # missing / unreadable: rosbags words it
    return False


def check_mcap_magic(path: pathlib.Path) -> None:
    """BagError naming the first .mcap file of the bag that does not start with the MCAP
    magic bytes."""
    files = [path] if path.is_file() else sorted(path.glob('*.mcap'))
    for f in files:
        require_regular_file(f)
        with open(f, 'rb') as fh:
            head = fh.read(len(mcapscan.MCAP_MAGIC))
        if head != mcapscan.MCAP_MAGIC:
            raise BagError(f'{f}: not an MCAP file (bad magic bytes)')


def recorded_qos(path: pathlib.Path) -> dict[str, object]:
    """{topic (no leading '/'): rosbags Qos} from metadata.yaml, or {} when unavailable
    (no metadata.yaml, or an unfinished recording, which rosbags cannot open)."""
    if not (path.is_dir() and (path / 'metadata.yaml').exists()):
        return {}
    files = bag_files(path)
    if _unfinished(files):
        return {}
    check_bag_path(path)                  # chunk bounds: rosbags may decompress on open
    from rosbags.rosbag2 import Reader
    out = {}
    try:
        with Reader(path) as reader:
            for c in reader.connections:
                profiles = getattr(c.ext, 'offered_qos_profiles', None) or []
                if profiles:
                    out[norm_topic(c.topic)] = profiles[0]
    except Exception as exc:
        raise BagError(f'{path}: cannot open bag: {exc}') from exc
    return out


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
    check_bag_path(path)
    wanted = set(norm_topic(t) for t in topics) if topics is not None else None
    files = bag_files(path)
    if path.is_dir() and (path / 'metadata.yaml').exists() and not (
            files and all(f.is_file() for f in files) and _unfinished(files)):
        yield from _read_rosbags(path, wanted)
    else:               # no metadata.yaml, or its files cut: the tolerant scan
        for f in files:
            yield from _scan_mcap(f, wanted, path)


def _read_rosbags(path: pathlib.Path, wanted) -> Iterator[BagMessage]:
    from rosbags.rosbag2 import Reader
    try:
        reader = Reader(path)
        reader.open()
    except Exception as exc:  # rosbags raises several error types for corrupt files
        raise BagError(f'{path}: cannot open bag: {exc}') from exc
    try:
        conns = [c for c in reader.connections
                 if wanted is None or norm_topic(c.topic) in wanted]
        if not conns:  # rosbags reads every topic for an empty filter
            return
        try:
            for conn, t_ns, raw in reader.messages(connections=conns):
                yield BagMessage(norm_topic(conn.topic), conn.msgtype, int(t_ns), bytes(raw))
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
            channels[rec.id] = (norm_topic(rec.topic), schemas.get(rec.schema_id, ''))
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
                               f'{one_line(exc)})') from exc
    if not complete:
        _note_unfinished(file, count, bag or file)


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
        """Median stamp difference per step over the pairs of rows whose step advances,
        seconds (a step that goes backwards or repeats says nothing about the period)."""
        d = np.diff(self.step.astype(np.int64))
        fwd = d > 0
        if self.n < 2 or not fwd.any():
            raise BagError(f'{self.path}: fewer than 2 samples on {TOPIC_STATE} in step '
                           'order; cannot tell the sample period')
        return float(np.median(np.diff(self.stamp)[fwd] / d[fwd]))

    def gaps(self) -> list[tuple[int, int]]:
        """[(last step before, first step after)] at every break of the segment rule
        between rows (a gap, or a step that goes backwards or repeats)."""
        d = np.diff(self.step.astype(np.int64))
        return [(int(self.step[i]), int(self.step[i + 1])) for i in np.nonzero(d != 1)[0]]


def read_states(path: str | os.PathLike, topic: str = TOPIC_STATE,
                allow_nan: bool = False) -> StateSeries:
    """Read the TrunkState samples of a bag; a clear BagError when they are missing or bad."""
    topic = norm_topic(topic)
    cols = _decode_states(path, topic, read_messages(path, [topic]))
    if not cols[0].size:
        _no_states(path, topic)
    return _state_series(path, topic, *cols, allow_nan)


def _check_state_type(path, topic: str, m) -> None:
    if m.msgtype != T_TRUNK_STATE:
        raise BagError(f'{path}: topic {topic} has type {m.msgtype}, expected {T_TRUNK_STATE}')


def _no_states(path, topic: str) -> None:
    have = ', '.join(sorted(bag_topics(path))) or 'none'
    raise BagError(f'{path}: no messages on topic {topic} (topics in the bag: {have})')


def _decode_states(path, topic: str, msgs) -> tuple:
    """Columns (step (n,), stamp (n,) s, X (n, 5), frame_id, log time (n,) ns) of
    TrunkState BagMessages decoded one by one with the typestore, in order; the first
    message of another type or that does not deserialize -> BagError naming it."""
    rows, steps, stamps, logs, frame = [], [], [], [], ''
    for i, m in enumerate(msgs):
        _check_state_type(path, topic, m)
        msg = m.decode(str(path), i)
        steps.append(int(msg.step))
        stamps.append(stamp_ns(msg.header) * 1e-9)
        logs.append(m.log_time_ns)
        rows.append((msg.u1, msg.u2, msg.tip.x, msg.tip.y, msg.tip.z))
        frame = msg.header.frame_id
    return (np.asarray(steps, dtype=np.int64), np.asarray(stamps, dtype=np.float64),
            np.asarray(rows, dtype=np.float64), frame, np.asarray(logs, dtype=np.int64))


def _log_times(msgs) -> np.ndarray:
    """(n,) int64 log times of a list of BagMessages and MessageBlocks, in list order."""
    parts, single = [], []
    for m in msgs:
        if isinstance(m, mcapscan.MessageBlock):
            if single:
                parts.append(np.asarray(single, dtype=np.int64))
                single = []
            parts.append(m.log_time_ns.astype(np.int64))
        else:
            single.append(m.log_time_ns)
    if single:
        parts.append(np.asarray(single, dtype=np.int64))
    return np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)


def _state_series(path, topic: str, step: np.ndarray, stamps: np.ndarray, X: np.ndarray,
                  frame: str, log_ns: np.ndarray, allow_nan: bool) -> StateSeries:
    """The ordering and the checks of read_states on decoded columns (rows in the order
    read, log_ns (n,) their log times)."""
    if log_ns.size > 1 and np.any(np.diff(log_ns) < 0):
        # rosbags gives log-time order, the fast and tolerant scans file order: both
        # become the order logged (a stable sort keeps file order for equal log times)
        order = np.argsort(log_ns, kind='stable')
        step, X, stamps = step[order], X[order], stamps[order]
    if not allow_nan:
        # limits.py: finite, |u| <= U_BOUND_STEPS, tip inside the workspace box
        bad = first_bad_state(X)
        if bad is not None:
            n_bad = int(bad_state_rows(X).sum())
            raise BagError(f'{path}: {topic} step {int(step[bad[0]])}: {bad[1]} '
                           f'({n_bad} such sample(s))')
    _note_out_of_order(path, topic, step)
    return StateSeries(str(path), step, stamps, X, frame)


_NOTED_ORDER: set[str] = set()


def _note_out_of_order(path, topic: str, step: np.ndarray) -> None:
    """Tell the user once per bag (one line on stderr) that its steps go backwards or
    repeat somewhere and how many breaks of the segment rule that makes."""
    k = new_runs(step)
    if not k or str(path) in _NOTED_ORDER:
        return
    _NOTED_ORDER.add(str(path))
    print(f'note: {path}: {topic} steps are not in order ({k} step(s) going backwards or '
          f'repeating): read in the order logged, that makes {k} break(s) of the run '
          f'segments, where the estimator and the monitor restart as the live nodes do',
          file=sys.stderr, flush=True)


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
        got = decode_fault_injection(m.data)
        if got is None:            # not the plain layout: the typestore decodes (or words
            msg = m.decode(str(path), i)           # the error)
            got = Injection(int(msg.step), int(msg.fault), str(msg.detail),
                            stamp_ns(msg.header) * 1e-9)
        out.append(got)
    return sorted(out, key=lambda i: i.step)


def decode_fault_injection(data: bytes) -> Injection | None:
    """A FaultInjection CDR payload (little endian) without the rosbags typestore (an
    offline process that reads only bags of the plain layout never imports it); None for
    anything unexpected."""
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


def fault_onset(injections: list[Injection]) -> tuple[int | None, int]:
    """(first step with a fault active, its kind) or (None, 0) for a healthy run."""
    for inj in injections:
        if inj.fault != 0:
            return inj.step, inj.fault
    return None, 0


# ---------------------------------------------------------------------------- one pass

@dataclasses.dataclass
class RunData:
    """What the offline tools read from a bag: the states and the fault injections."""

    states: StateSeries
    injections: list


def read_run(path: str | os.PathLike, topic: str = TOPIC_STATE,
             allow_nan: bool = False, injections: bool = True) -> RunData:
    """read_states + read_fault_injections in ONE read of the bag (same results, same
    errors).

    Fast path for the common bag (:mod:`.mcapscan`: complete MCAP files with uncompressed
    chunks, the files named by ``metadata.yaml`` or the folder's .mcap files): the file
    is read once, its records walked with ``struct``, and the TrunkState payloads (CDR
    little endian, one frame_id length) decoded as columns with numpy.  Anything else
    (compressed chunks, an unfinished recording, another storage) takes the generic
    reader (:func:`read_messages`), once, for both topics.
    injections=False: the states only (read_states, fast), ``injections`` is [].
    """
    topic = norm_topic(topic)
    p = pathlib.Path(path)
    check_bag_path(p)
    msgs = mcapscan.read_fast(p)
    if msgs is None:    # generic path, one pass over both topics
        msgs = list(read_messages(p, [topic, TOPIC_FAULT_INJECTION] if injections
                                  else [topic]))
    states = [m for m in msgs if m.topic == topic]
    inj_msgs = [m for m in msgs if m.topic == TOPIC_FAULT_INJECTION] if injections else []
    for m in states:
        _check_state_type(path, topic, m)
    if not states:
        _no_states(path, topic)
    cols = mcapscan.decode_trunk_states([m.payloads if isinstance(m, mcapscan.MessageBlock)
                                         else m.data for m in states])
    cols = _decode_states(path, topic, mcapscan.expand(states)) if cols is None \
        else (*cols, _log_times(states))
    series = _state_series(path, topic, *cols, allow_nan)
    return RunData(series, _injections(path, mcapscan.expand(inj_msgs)))
