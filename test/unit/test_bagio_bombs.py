"""Decompression bombs: MCAP chunks (zstd, lz4) that declare or expand to far more than
the bounds of ``bagio.chunks`` are refused in one line naming the file, before any
reader allocates them; compressed bags within the bounds read as before.

The CLIs (evaluate, train, replay) run under a 2 GB address-space limit
(``ulimit -v 2000000``) and a timeout: a bomb that were allocated would fail them."""

from __future__ import annotations

import io
import os
import pathlib
import resource
import shutil
import struct
import subprocess
import sys

import lz4.frame
import numpy as np
import pytest
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.records import (Channel, Chunk, ChunkIndex, DataEnd, Footer, Header, Message,
                          Schema)
from mcap.writer import CompressionType, Writer
from str_dl_estimator import train_cli
from str_driver import bagio
from str_driver.bagio import chunks

ROOT = pathlib.Path(__file__).resolve().parents[2]
VAL = ROOT / 'bags' / 'healthy_val_01'
MCAP = next(VAL.glob('*.mcap'))
GiB = 2**30
ADDRESS_LIMIT = 2_000_000 * 1024          # ulimit -v 2000000 (KiB)


@pytest.fixture(scope='module')
def state_msg():
    return next(m for m in bagio.read_messages(VAL) if m.topic == 'str/state')


def _message_record(m) -> bytes:
    b = RecordBuilder()
    Message(channel_id=1, sequence=0, log_time=m.log_time_ns, publish_time=m.log_time_ns,
            data=m.data).write(b)
    return b.end()


def _compress(comp: str, head: bytes, zeros: int) -> bytes:
    """head + ``zeros`` zero bytes, compressed streaming (never held uncompressed)."""
    out = io.BytesIO()
    w = (zstandard.ZstdCompressor(level=1).stream_writer(out, closefd=False)
         if comp == 'zstd' else lz4.frame.LZ4FrameCompressor())
    z = bytes(2**24)
    if comp == 'zstd':
        w.write(head)
        for i in range(0, zeros, len(z)):
            w.write(z[:min(len(z), zeros - i)])
        w.close()
        return out.getvalue()
    parts = [w.begin(), w.compress(head)]
    for i in range(0, zeros, len(z)):
        parts.append(w.compress(z[:min(len(z), zeros - i)]))
    parts.append(w.flush())
    return b''.join(parts)


def _bomb_file(path: pathlib.Path, m, comp: str, declared: int, zeros: int,
               index_declares: int | None = None) -> pathlib.Path:
    """A valid MCAP layout (header, schema, channel, one chunk holding a real TrunkState
    record then ``zeros`` zero bytes, data end, optional chunk index, footer) whose chunk
    declares ``declared`` bytes uncompressed."""
    rec = _message_record(m)
    b = RecordBuilder()
    b.write(b'\x89MCAP0\r\n')
    Header(profile='ros2', library='bomb').write(b)
    Schema(id=1, name=m.msgtype, encoding='ros2msg', data=b'').write(b)
    Channel(id=1, topic='/str/state', message_encoding='cdr', schema_id=1,
            metadata={}).write(b)
    at = b.count
    data = _compress(comp, rec, zeros)
    Chunk(compression=comp, data=data, message_start_time=m.log_time_ns,
          message_end_time=m.log_time_ns, uncompressed_crc=0,
          uncompressed_size=declared).write(b)
    chunk_len = b.count - at
    DataEnd(data_section_crc=0).write(b)
    summary = b.count
    if index_declares is not None:
        ChunkIndex(message_start_time=m.log_time_ns, message_end_time=m.log_time_ns,
                   chunk_start_offset=at, chunk_length=chunk_len, message_index_offsets={},
                   message_index_length=0, compression=comp, compressed_size=len(data),
                   uncompressed_size=index_declares).write(b)
    Footer(summary_start=summary if index_declares is not None else 0,
           summary_offset_start=0, summary_crc=0).write(b)
    b.write(b'\x89MCAP0\r\n')
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b.end())
    return path


def _bag(tmp_path, m, meta: bool, **kw) -> pathlib.Path:
    d = tmp_path / 'bag'
    _bomb_file(d / MCAP.name, m, **kw)
    if meta:
        shutil.copy(VAL / 'metadata.yaml', d / 'metadata.yaml')
    return d


# (compression, declared bytes, zero bytes really inside, cause in the error)
BOMBS = {
    'zstd_declares_3GiB_and_holds_it': ('zstd', 3 * GiB, 3 * GiB, 'declares'),
    'zstd_declares_3GiB_holds_nothing': ('zstd', 3 * GiB, 0, 'declares'),
    'zstd_declares_1MiB_holds_3GiB': ('zstd', 2**20, 3 * GiB, 'decompresses to more'),
    'zstd_honest_60MiB_ratio': ('zstd', 60 * 2**20, 60 * 2**20, 'times the file size'),
    'lz4_declares_1MiB_holds_200MiB': ('lz4', 2**20, 200 * 2**20, 'decompresses to more'),
    'lz4_declares_3GiB': ('lz4', 3 * GiB, 2**20, 'declares'),
}


@pytest.mark.parametrize('meta', [False, True], ids=['bare', 'metadata'])
@pytest.mark.parametrize('name', sorted(BOMBS))
def test_bomb_refused_by_every_reader(tmp_path, state_msg, name, meta):
    comp, declared, zeros, cause = BOMBS[name]
    rec = len(_message_record(state_msg))
    bag = _bag(tmp_path, state_msg, meta, comp=comp,
               declared=declared + (rec if declared < GiB else 0), zeros=zeros)
    assert (bag / MCAP.name).stat().st_size < 2**21
    readers = [bagio.read_states, bagio.read_run, lambda p: list(bagio.read_messages(p))]
    for read in readers + ([bagio.recorded_qos] if meta else []):
        with pytest.raises(bagio.BagError) as exc:
            read(bag)
        msg = str(exc.value)
        assert '\n' not in msg and str(bag / MCAP.name) in msg and cause in msg, msg


def test_lying_chunk_index_refused(tmp_path, state_msg):
    rec = len(_message_record(state_msg))
    bag = _bag(tmp_path, state_msg, True, comp='zstd', declared=rec, zeros=0,
               index_declares=3 * GiB)
    with pytest.raises(bagio.BagError, match='chunk index at byte .* declares'):
        bagio.read_states(bag)
    bag2 = _bag(tmp_path / 'b', state_msg, True, comp='zstd', declared=rec, zeros=0,
                index_declares=rec + 1)
    with pytest.raises(bagio.BagError, match='chunk index at byte .* does not match'):
        bagio.read_states(bag2)


def test_chunk_index_hidden_where_the_footer_points_refused(tmp_path, state_msg):
    """A chunk index inside an unknown record (skipped by a walk over the records), made
    the summary by the footer: checked too (rosbags reads the summary there)."""
    rec = len(_message_record(state_msg))
    f = _bomb_file(tmp_path / 'a' / MCAP.name, state_msg, comp='zstd', declared=rec, zeros=0,
                   index_declares=rec)
    data = f.read_bytes()
    footer = len(data) - 8 - 29
    summary, = struct.unpack_from('<Q', data, footer + 9)
    index = data[summary:footer]                        # the honest chunk index record
    lying = index[:-8] + struct.pack('<Q', 3 * GiB)
    b = RecordBuilder()
    b.start_record(0x80)                                # unknown opcode: a reader skips it
    b.write(lying)
    b.finish_record()
    hidden = b.end()
    out = bytearray(data[:summary]) + hidden
    out += struct.pack('<BQQQI', 0x02, 20, summary + 9, 0, 0) + data[-8:]
    bag = tmp_path / 'b'
    bag.mkdir()
    (bag / MCAP.name).write_bytes(bytes(out))
    with pytest.raises(bagio.BagError, match='chunk index at byte .* declares'):
        bagio.read_states(bag)


def test_honest_small_compressed_chunk_reads(tmp_path, state_msg):
    """Positive control of the bomb builder: the same file with an honest chunk reads."""
    rec = len(_message_record(state_msg))
    for comp in ('zstd', 'lz4'):
        for summary in (False, True):
            bag = _bag(tmp_path / f'{comp}{summary}', state_msg, False, comp=comp,
                       declared=rec, zeros=0, index_declares=rec if summary else None)
            s = bagio.read_states(bag)
            assert s.n == 1 and s.step[0] == bagio.read_states(VAL).step[0]


@pytest.mark.parametrize('comp', [CompressionType.ZSTD, CompressionType.LZ4])
def test_compressed_bags_within_bounds_read_as_before(tmp_path, comp):
    """The committed bag rewritten with zstd / lz4 chunks (small chunks: many) gives the
    same states and injections as the original."""
    d = tmp_path / 'bag'
    d.mkdir()
    msgs = list(bagio.read_messages(VAL))
    with open(d / MCAP.name, 'wb') as fh:
        w = Writer(fh, compression=comp, chunk_size=4096)
        w.start(profile='ros2', library='test')
        ids = {}
        for m in msgs:
            if m.topic not in ids:
                sid = w.register_schema(m.msgtype, 'ros2msg', b'')
                ids[m.topic] = w.register_channel('/' + m.topic, 'cdr', sid)
            w.add_message(ids[m.topic], m.log_time_ns, m.data, m.log_time_ns)
        w.finish()
    for f in [d / MCAP.name, *sorted(ROOT.glob('bags/*/*.mcap'))]:
        chunks.check_chunks(f)
    want, got = bagio.read_run(VAL), bagio.read_run(d)
    np.testing.assert_array_equal(got.states.X, want.states.X)
    np.testing.assert_array_equal(got.states.step, want.states.step)
    assert got.injections == want.injections


# ---------------------------------------------------------------------- the CLIs

def _limit():
    resource.setrlimit(resource.RLIMIT_AS, (ADDRESS_LIMIT, ADDRESS_LIMIT))


def _run(args, timeout=20):
    r = subprocess.run(args, capture_output=True, text=True, timeout=timeout,
                       env=dict(os.environ), preexec_fn=_limit)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip() and not ln.startswith('note: ')]
    return r.returncode, lines


@pytest.fixture(scope='module')
def weights(tmp_path_factory):
    out = tmp_path_factory.mktemp('w') / 'w.npz'
    assert train_cli.main([str(VAL), '-o', str(out), '--m', '6']) == 0
    return out


@pytest.mark.parametrize('meta', [False, True], ids=['bare', 'metadata'])
@pytest.mark.parametrize('name', ['zstd_declares_3GiB_and_holds_it',
                                  'zstd_declares_1MiB_holds_3GiB'])
def test_clis_exit_2_on_a_bomb_under_2GB(tmp_path, state_msg, weights, name, meta):
    comp, declared, zeros, cause = BOMBS[name]
    rec = len(_message_record(state_msg))
    bag = _bag(tmp_path, state_msg, meta, comp=comp,
               declared=declared + (rec if declared < GiB else 0), zeros=zeros)
    lib = ROOT / 'install'
    thresholds = ROOT / 'src' / 'str_fault_monitor' / 'config' / 'thresholds_example.yaml'
    runs = {
        'evaluate': [str(lib / 'str_fault_monitor/lib/str_fault_monitor/evaluate'),
                     '--weights', str(weights), '--thresholds', str(thresholds), str(bag)],
        'train': [str(lib / 'str_dl_estimator/lib/str_dl_estimator/train'), str(bag),
                  '-o', str(tmp_path / 'w.npz')],
        'replay': [str(lib / 'str_driver/lib/str_driver/replay'), '--ros-args', '-p',
                   f'bag:={bag}', '-p', 'delay:=0.0'],
    }
    for what, args in runs.items():
        code, lines = _run(args)
        assert code == 2 and len(lines) == 1, (what, code, lines)
        assert str(bag / MCAP.name) in lines[0] and cause in lines[0], (what, lines)
    assert not (tmp_path / 'w.npz').exists()


def test_the_address_limit_is_felt(tmp_path):
    """Positive control: a process under the same limit cannot allocate 3 GiB."""
    code = subprocess.run([sys.executable, '-c', 'bytearray(3 * 2**30)'],
                          capture_output=True, preexec_fn=_limit, timeout=60).returncode
    assert code != 0
