"""Bounds on what the compressed chunks of an MCAP file may expand to, checked before
any reader (rosbags, the mcap library) decompresses them: a decompression bomb is
refused in one line naming the file, never allocated.

Invariants (a file that breaks one is refused with a :class:`BagError`):

- every chunk (and every chunk index of the summary) declares at most
  :data:`MAX_CHUNK_BYTES` uncompressed;
- the declared uncompressed sizes of a file's chunks sum to at most
  :data:`MAX_RATIO` times the file's size (at least :data:`RATIO_FLOOR_BYTES`);
- every chunk index agrees with the chunk it points to (compression, sizes), because
  rosbags decompresses a chunk with the sizes of its index;
- a zstd or lz4 chunk decompresses (streamed, the output counted and dropped) to no more
  than it declares, so a lying header cannot make a reader allocate more.

The records are walked from the start and, when the footer names one, from the summary
start (rosbags reads the chunk indexes there). Only complete records are checked: a
truncated tail is left to the readers, which stop there. Anything else malformed is also
left to the readers, which word the error.
"""

from __future__ import annotations

import os
import pathlib
import stat
import struct

from .common import BagError

MAX_CHUNK_BYTES = 64 * 2**20     # the writers close a chunk at ~1 MiB (rosbags) / 768 KiB
MAX_RATIO = 100                  # real recordings compress ~3x with zstd, ~2x with lz4
RATIO_FLOOR_BYTES = 2**20        # a small file may always hold 1 MiB of chunks

_OP_FOOTER, _OP_CHUNK, _OP_CHUNK_INDEX = 0x02, 0x06, 0x08
_REC_HEAD = struct.Struct('<BQ')
_PIECE = 2**20                   # bytes of decompressed output looked at per step


def check_chunks(file: pathlib.Path) -> None:
    """BagError (one line naming ``file``) when a chunk of this MCAP file breaks a bound
    of the module docstring; nothing for a file that is not a regular file."""
    try:
        st = os.stat(file)
    except OSError:
        return
    if not stat.S_ISREG(st.st_mode):
        return
    size = st.st_size
    chunks: dict[int, tuple[str, int, int, int]] = {}    # offset -> comp, csize, usize, data
    indexes: list[tuple[int, int, str, int, int]] = []
    total = 0
    with open(file, 'rb') as fh:

        def walk(pos: int, hi: int) -> None:
            """Check the records from byte pos to hi (a record that overruns hi ends it)."""
            nonlocal total
            while pos + 9 <= hi:
                fh.seek(pos)
                op, ln = _REC_HEAD.unpack(fh.read(9))
                end = pos + 9 + ln
                if end > hi:
                    return
                if op in (_OP_CHUNK, _OP_CHUNK_INDEX) and pos not in seen:
                    seen.add(pos)
                    rec = _parse(op, fh.read(min(ln, 2**20)), pos)
                    if rec is None and op == _OP_CHUNK_INDEX:   # rosbags would follow it
                        raise BagError(f'{file}: MCAP chunk index at byte {pos} is malformed')
                    if rec is not None:
                        comp, csize, usize = rec[1:4]
                        if usize > MAX_CHUNK_BYTES:
                            what = 'chunk' if op == _OP_CHUNK else 'chunk index'
                            raise BagError(f'{file}: MCAP {what} at byte {pos} declares '
                                           f'{usize} bytes uncompressed (more than '
                                           f'{MAX_CHUNK_BYTES}): refused as a '
                                           'decompression bomb')
                        if op == _OP_CHUNK:
                            total += usize
                            chunks[pos] = (comp, csize, usize, rec[4])
                        else:
                            indexes.append((pos, rec[0], comp, csize, usize))
                pos = end

        seen: set[int] = set()
        walk(8, size)
        # the summary where the footer says it is (rosbags reads the chunk indexes there,
        # wherever that is): its chunk indexes are checked too
        if size >= 8 + 29 + 8:
            fh.seek(size - 8 - 29)
            tail = fh.read(29 + 8)
            op, ln = _REC_HEAD.unpack_from(tail)
            if op == _OP_FOOTER and ln == 20 and tail[-8:] == b'\x89MCAP0\r\n':
                start, = struct.unpack_from('<Q', tail, 9)
                if 8 <= start < size - 8 - 29:
                    walk(start, size - 8 - 29)
        limit = max(MAX_RATIO * size, RATIO_FLOOR_BYTES)
        if total > limit:
            raise BagError(f'{file}: MCAP chunks declare {total} bytes uncompressed, more '
                           f'than {MAX_RATIO} times the file size ({size} bytes): refused as '
                           'a decompression bomb')
        for at, offset, comp, csize, usize in indexes:
            got = chunks.get(offset)
            if got is None or got[:3] != (comp, csize, usize):
                raise BagError(f'{file}: MCAP chunk index at byte {at} does not match a '
                               f'chunk at byte {offset} (compression, sizes)')
        for at, (comp, csize, usize, data_at) in chunks.items():
            if comp in ('zstd', 'lz4'):
                fh.seek(data_at)
                if _expands_beyond(fh.read(csize), comp, usize):
                    raise BagError(f'{file}: MCAP {comp} chunk at byte {at} decompresses to '
                                   f'more than the {usize} bytes it declares: refused as a '
                                   'decompression bomb')


def _parse(op: int, body: bytes, pos: int) -> tuple | None:
    """(chunk offset, compression, compressed size, uncompressed size, data offset) of a
    chunk or chunk index record; None when its head is malformed (the readers say so)."""
    try:
        if op == _OP_CHUNK:
            usize, = struct.unpack_from('<Q', body, 16)
            n_c, = struct.unpack_from('<I', body, 28)
            comp = body[32:32 + n_c].decode()
            if len(comp) != n_c:
                return None
            csize, = struct.unpack_from('<Q', body, 32 + n_c)
            return pos, comp, csize, usize, pos + 9 + 40 + n_c
        offset, = struct.unpack_from('<Q', body, 16)
        n_map, = struct.unpack_from('<I', body, 32)
        o = 36 + n_map + 8
        n_c, = struct.unpack_from('<I', body, o)
        comp = body[o + 4:o + 4 + n_c].decode()
        if len(comp) != n_c:
            return None
        csize, usize = struct.unpack_from('<QQ', body, o + 4 + n_c)
        return offset, comp, csize, usize, 0
    except (struct.error, UnicodeDecodeError):
        return None


def _expands_beyond(data: bytes, comp: str, limit: int) -> bool:
    """Whether ``data`` decompresses (every frame) to more than ``limit`` bytes; the output
    is produced in pieces of :data:`_PIECE` bytes and dropped. Corrupt data: False (the
    reader reports it; it cannot produce more than was counted here)."""
    n = 0
    try:
        if comp == 'zstd':
            import zstandard
            reader = zstandard.ZstdDecompressor().stream_reader(data, read_across_frames=True)
            while piece := reader.read(_PIECE):
                n += len(piece)
                if n > limit:
                    return True
            return False
        import lz4.frame
        rest = data
        while rest:
            d = lz4.frame.LZ4FrameDecompressor()
            n += len(d.decompress(rest, max_length=_PIECE))
            while n <= limit and not d.eof and not d.needs_input:
                n += len(d.decompress(b'', max_length=_PIECE))
            if n > limit:
                return True
            if not d.eof:
                return False
            rest = d.unused_data
        return False
    except Exception:  # noqa: BLE001 - corrupt data: the readers word the error
        return n > limit
