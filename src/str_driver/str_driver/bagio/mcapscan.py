"""Fast reading of the common bag: the MCAP records walked with ``struct`` and the
TrunkState payloads decoded as numpy columns.

The bags the project writes (rosbag2 and rosbags, uncompressed MCAP chunks, one
``metadata.yaml`` in the writers' layout) are read here without rosbags: the file is read
once, its records walked with precompiled ``struct`` s, and a block of consecutive
records of one channel and one size is taken as one :class:`MessageBlock` (checked with
numpy, payloads kept as a view of the file's bytes).

Invariants:

- Every function here either gives exactly what the generic reader
  (:func:`.reader.read_messages`, rosbags / the mcap library) gives, or declines with
  None: anything it does not recognise (compressed chunks, an unfinished recording,
  another storage, a metadata.yaml in another layout, an unexpected payload) is left to
  the generic reader, which also words every error.
- Messages come in file order, a block's messages in record order.
"""

from __future__ import annotations

import dataclasses
import pathlib
import re
import struct

import numpy as np

from .common import BagMessage, norm_topic

_MIN_BLOCK = 16          # same-size records checked as one block from this many on

MCAP_MAGIC = b'\x89MCAP0\r\n'
_REC_HEAD = struct.Struct('<BQ')          # opcode, record length
_MSG_HEAD = struct.Struct('<HIQ')         # channel id, sequence, log time
_OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x02, 0x03, 0x04, 0x05, 0x06


@dataclasses.dataclass
class MessageBlock:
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


def expand(items) -> list:
    """BagMessages of a walker's list (message blocks expanded)."""
    out = []
    for m in items:
        if isinstance(m, MessageBlock):
            out.extend(m.messages())
        else:
            out.append(m)
    return out


def read_fast(path: pathlib.Path) -> list | None:
    """Every message of a bag (folder or .mcap file) in file order, as BagMessages and
    MessageBlocks; None when the generic reader must read it."""
    files = mcap_files(path)
    if files is None:
        return None
    msgs = []
    for f in files:
        got = walk_mcap(f)
        if got is None:
            return None
        msgs.extend(got)
    return msgs


def mcap_files(path: pathlib.Path) -> list[pathlib.Path] | None:
    """The MCAP files of a bag for the fast path, None when the generic reader must
    decide (a metadata.yaml that is not plain uncompressed MCAP, or unreadable)."""
    if path.is_file():
        return [path]
    meta = path / 'metadata.yaml'
    if not meta.exists():
        return sorted(path.glob('*.mcap'))
    try:
        text = meta.read_text()
        names = plain_metadata_files(text)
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


def plain_metadata_files(text: str) -> list[str] | None:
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


def walk_mcap(file: pathlib.Path) -> list | None:
    """The messages of a complete MCAP file whose chunks are uncompressed, in file
    order (BagMessages, and MessageBlocks for blocks of records of one channel and one
    size); None for anything else (the generic reader handles it)."""
    try:
        buf = file.read_bytes()
    except OSError:
        return None
    if len(buf) < 16 or buf[:8] != MCAP_MAGIC or buf[-8:] != MCAP_MAGIC:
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
                S = 9 + ln                      # a block of records like this one?
                n_max = (hi - (c - 9)) // S
                if ln >= 22 and n_max >= _MIN_BLOCK:
                    n_same = _same_records(arr, c - 9, S, n_max)
                    if n_same >= _MIN_BLOCK:
                        cid, _, _ = mhead(buf, c)
                        topic, msgtype = channels[cid]
                        v = arr[c - 9:c - 9 + n_same * S].reshape(n_same, S)
                        add(MessageBlock(topic, msgtype,
                                         np.ascontiguousarray(v[:, 15:23]).view('<u8')[:, 0],
                                         v[:, 31:]))
                        pos = c - 9 + n_same * S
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
                channels[cid] = (norm_topic(buf[c + 8:c + 8 + n_t].decode()),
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


def decode_trunk_states(payloads: list) -> tuple | None:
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
