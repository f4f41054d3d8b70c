"""Fuzz suite: derived corruptions of a real committed bag
(bags/healthy_val_01) and of a weights file trained on it.  Every case ends in a correct
result or a one-line error (exit 2 for the CLIs `train`, `replay`, `simulate`), never a
traceback.  Fast: hypothesis with few examples and no deadline."""

from __future__ import annotations

import os
import pathlib
import shutil
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from str_dl_estimator import train_cli
from str_dl_estimator.weights import WeightsError, load_weights
from str_driver import bagio
from str_driver.bagio import chunks

ROOT = pathlib.Path(__file__).resolve().parents[2]
VAL = ROOT / 'bags' / 'healthy_val_01'
MCAP = next(VAL.glob('*.mcap'))
FUZZ = settings(max_examples=12, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture])


@pytest.fixture(scope='module')
def raw_msgs():
    return list(bagio.read_messages(VAL))


@pytest.fixture(scope='module')
def weights_bytes(tmp_path_factory):
    d = tmp_path_factory.mktemp('fw')
    assert train_cli.main([str(VAL), '-o', str(d / 'w.npz')]) == 0
    return (d / 'w.npz').read_bytes()


def _write(dst, msgs, mutate):
    counts = {}
    with bagio.BagWriter(dst) as w:
        for m in msgs:
            i = counts[m.topic] = counts.get(m.topic, -1) + 1
            w.add_topic(m.topic, m.msgtype)
            w.write(m.topic, m.log_time_ns, mutate(m.topic, i, m.data))
    return dst


def _train_outcome(capsys, bag, out):
    """train on bag: exit 0 with weights the loader accepts, or exit 2 with one line."""
    code = train_cli.main([str(bag), '-o', str(out), '--m', '6'])
    err = [ln for ln in capsys.readouterr().err.splitlines()
           if ln.strip() and not ln.startswith('note: ')]
    if code == 0:
        load_weights(out)
        return 0
    assert code == 2 and len(err) == 1 and err[0].startswith('train: error: '), err
    return 2


@FUZZ
@given(index=st.integers(0, 719), pos=st.integers(0, 200), byte=st.integers(0, 255),
       cut=st.booleans())
def test_corrupt_state_payload(tmp_path_factory, capsys, raw_msgs, index, pos, byte, cut):
    d = tmp_path_factory.mktemp('cp')

    def mutate(topic, i, data):
        if topic != 'str/state' or i != index:
            return data
        if cut:
            return data[:pos % len(data)]
        b = bytearray(data)
        b[pos % len(b)] = byte
        return bytes(b)

    bag = _write(d / 'bag', raw_msgs, mutate)
    try:
        s = bagio.read_states(bag)
        assert s.n == 720
    except bagio.BagError as exc:
        assert '\n' not in str(exc) and str(bag) in str(exc)
    _train_outcome(capsys, bag, d / 'w.npz')


@FUZZ
@given(frac=st.floats(0.0, 1.0))
def test_cut_mcap_anywhere(tmp_path_factory, capsys, frac):
    data = MCAP.read_bytes()
    d = tmp_path_factory.mktemp('cut') / 'bag'
    d.mkdir()
    (d / MCAP.name).write_bytes(data[:int(frac * len(data))])
    try:
        s = bagio.read_states(d)
        assert 0 < s.n <= 720
        np.testing.assert_array_equal(s.X, bagio.read_states(VAL).X[:s.n])
    except bagio.BagError as exc:
        assert '\n' not in str(exc)
    _train_outcome(capsys, d, d.parent / 'w.npz')


@FUZZ
@given(row=st.integers(0, 719), col=st.integers(0, 4),
       value=st.sampled_from([np.nan, np.inf, -np.inf, 1e307, -1e300, 1e6, 10.5, 1001.0]))
def test_bad_values(tmp_path_factory, capsys, row, col, value):
    s = bagio.read_states(VAL)
    X = s.X.copy()
    X[row, col] = value
    d = tmp_path_factory.mktemp('val')
    bagio.write_run(d / 'bag', s.step, s.stamp, X[:, :2], X[:, 2:], np.zeros(s.n, int))
    with pytest.raises(bagio.BagError, match=f'step {row}'):
        bagio.read_states(d / 'bag')
    assert _train_outcome(capsys, d / 'bag', d / 'w.npz') == 2


@settings(max_examples=40, deadline=None, derandomize=True, database=None)
@given(pos=st.integers(0, 10**7), byte=st.integers(0, 255), cut=st.booleans())
def test_corrupt_weights_file(tmp_path_factory, weights_bytes, pos, byte, cut):
    b = bytearray(weights_bytes)
    if cut:
        b = b[:pos % len(b)]
    else:
        b[pos % len(b)] = byte
    p = tmp_path_factory.mktemp('wf') / 'w.npz'
    p.write_bytes(bytes(b))
    try:
        w = load_weights(p)
        assert w.n == 5
    except WeightsError as exc:
        assert '\n' not in str(exc) and str(p) in str(exc)


# ------------------------------------------------------------------ replay (installed node)

def _replay(bag):
    exe = ROOT / 'install' / 'str_driver' / 'lib' / 'str_driver' / 'replay'
    r = subprocess.run([str(exe), '--ros-args', '-p', f'bag:={bag}', '-p', 'delay:=0.0'],
                       capture_output=True, text=True, timeout=60, env=dict(os.environ))
    lines = [ln for ln in r.stderr.splitlines() if ln.strip() and not ln.startswith('note: ')]
    return r.returncode, lines


def test_replay_refuses_corrupt_payload_and_foreign_type(tmp_path, raw_msgs):
    bad = _write(tmp_path / 'bad', raw_msgs,
                 lambda t, i, d: d[:9] if (t, i) == ('str/state', 5) else d)
    code, lines = _replay(bad)
    assert code == 2 and len(lines) == 1 and 'str/state' in lines[0] and '#5' in lines[0], lines

    foreign = tmp_path / 'foreign'
    foreign.mkdir()
    data = MCAP.read_bytes().replace(b'str_msgs/msg/TrunkState', b'this/msg/TrunkStateAbcd')
    (foreign / MCAP.name).write_bytes(data)
    code, lines = _replay(foreign)
    assert code == 2 and len(lines) == 1 and "'this' is not one of the known" in lines[0], lines


def test_replay_of_an_unfinished_bag_says_how_to_recover(tmp_path):
    d = tmp_path / 'unfinished'
    d.mkdir()
    from mcap.reader import make_reader
    with open(MCAP, 'rb') as fh:
        summary = make_reader(fh).get_summary()
    end = max(ci.chunk_start_offset + ci.chunk_length for ci in summary.chunk_indexes)
    shutil.copy(MCAP, d / MCAP.name)
    with open(d / MCAP.name, 'r+b') as fh:       # a killed recorder: no summary, no footer
        fh.truncate(end + 5)
    exe = ROOT / 'install' / 'str_driver' / 'lib' / 'str_driver' / 'replay'
    p = subprocess.Popen([str(exe), '--ros-args', '-p', f'bag:={d}', '-p', 'rate:=100.0'],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env=dict(os.environ))
    try:
        out, err = p.communicate(timeout=90)
    finally:
        if p.poll() is None:
            p.kill()
    assert 'python3 -m str_driver.bagio recover' in err, err
    assert p.returncode == 0, err


def test_simulate_fuzzed_options(tmp_path):
    for args in (['--magnitude', 'inf', '--fault', 'band'], ['--location', '99', '--fault',
                                                              'tie'], ['--amplitude', '0']):
        r = subprocess.run([sys.executable, '-m', 'str_driver.simulate_cli', '-o',
                            str(tmp_path / 'o'), *args], capture_output=True, text=True,
                           timeout=60)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1, r.stderr


# ------------------------------------------------------------------ lying npy headers

@settings(max_examples=30, deadline=None, derandomize=True, database=None)
@given(member=st.sampled_from(['wbar_values.npy', 'wbar_indices.npy', 'lattice_lower.npy',
                               'P.npy', 'state_names.npy', 'prov_window.npy']),
       shape=st.lists(st.integers(0, 2**40), min_size=0, max_size=4),
       dtype=st.sampled_from(['<f8', '<i8', '<U64', '|u1', '<c16']),
       keep=st.integers(0, 256))
def test_lying_npy_header(tmp_path_factory, weights_bytes, member, shape, dtype, keep):
    """A member whose npy header declares any shape / dtype over `keep` data bytes: loads
    (the header happens to fit the data) or one line naming the file and the member;
    never an allocation of what the header claims (the header is checked first)."""
    import io
    import zipfile
    d = tmp_path_factory.mktemp('lie')
    src = d / 'w.npz'
    src.write_bytes(weights_bytes)
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buf, {'descr': dtype, 'fortran_order': False, 'shape': tuple(shape)})
    body = buf.getvalue() + b'\x00' * keep
    p = d / 'bad.npz'
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(p, 'w') as zout:
        for info in zin.infolist():
            zout.writestr(info.filename, body if info.filename == member
                          else zin.read(info.filename))
    try:
        load_weights(p)
    except WeightsError as exc:
        assert '\n' not in str(exc) and str(p) in str(exc)


# ------------------------------------------------------------------ decompression bombs

@FUZZ
@given(comp=st.sampled_from(['zstd', 'lz4']), declared_log2=st.integers(8, 34),
       zeros_log2=st.integers(0, 31), with_meta=st.booleans())
def test_decompression_bombs(tmp_path_factory, comp, declared_log2, zeros_log2, with_meta):
    """A chunk holding a real TrunkState record then 2**zeros_log2 zero bytes, declaring
    2**declared_log2 bytes: read (a chunk within the bounds) or a one-line
    BagError naming the file, never more memory than the bounds allow."""
    from test_bagio_bombs import _bag, _message_record
    m = next(m for m in bagio.read_messages(VAL) if m.topic == 'str/state')
    rec = len(_message_record(m))
    zeros = 2**zeros_log2 if zeros_log2 else 0
    declared = 2**declared_log2
    bag = _bag(tmp_path_factory.mktemp('bomb'), m, with_meta, comp=comp,
               declared=declared, zeros=zeros)
    try:
        s = bagio.read_states(bag)
        # read only when the chunk holds no more than it declares (less is harmless:
        # the mcap library reads what is there, rosbags refuses the size mismatch)
        assert s.n == 1 and rec + zeros <= declared <= chunks.MAX_CHUNK_BYTES
    except bagio.BagError as exc:
        assert '\n' not in str(exc) and str(bag) in str(exc)
