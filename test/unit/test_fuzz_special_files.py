"""Bags made of the wrong kind of file, run through the installed command-line tools under a
memory bound (``ulimit -v``) and a timeout: a .mcap that is cut with its metadata.yaml
kept (read and recovered), a .mcap that is a symlink to /dev/zero or a FIFO (refused
before reading, every layout), and a metadata.yaml whose relative_file_paths leave the bag
folder (refused). Every refusal is one line naming the file and the cause, exit 2."""

from __future__ import annotations

import os
import pathlib
import shutil
import struct
import subprocess
import sys

import pytest
from str_driver import bagio

pytest_plugins = ['offline_fixtures']     # wfile, thfile (session)

ROOT = pathlib.Path(__file__).resolve().parents[2]
VAL = ROOT / 'bags' / 'healthy_val_01'
OTHER = ROOT / 'bags' / 'healthy_val_02'
MCAP = next(VAL.glob('*.mcap'))
TRAIN = ROOT / 'install' / 'str_dl_estimator' / 'lib' / 'str_dl_estimator' / 'train'
EVALUATE = ROOT / 'install' / 'str_fault_monitor' / 'lib' / 'str_fault_monitor' / 'evaluate'
REPLAY = ROOT / 'install' / 'str_driver' / 'lib' / 'str_driver' / 'replay'
MEM_KB = 2_000_000           # 2 GB of virtual memory for every command here
TIMEOUT_S = 120              # a normal run of these commands on a 720-sample bag: seconds


def _run(args, timeout=TIMEOUT_S):
    """(exit code, stderr lines without notes) of a command under ``ulimit -v MEM_KB``;
    a hang fails the test through the timeout."""
    r = subprocess.run(['bash', '-c', f'ulimit -v {MEM_KB}; exec "$@"', 'bounded', *map(str, args)],
                       capture_output=True, text=True, timeout=timeout, env=dict(os.environ))
    lines = [ln for ln in r.stderr.splitlines() if ln.strip() and not ln.startswith('note: ')]
    return r.returncode, lines, r.stderr


def _train(bag, out):
    return _run([TRAIN, bag, '-o', out, '--m', '6'])


def _evaluate(wfile, thfile, bag):
    return _run([EVALUATE, '--weights', wfile, '--thresholds', thfile, bag, '--json'])


def _data_end(buf: bytes) -> int:
    """Offset of the DataEnd record (the end of the data section) of an MCAP file."""
    pos = 8
    while True:
        op, ln = struct.unpack_from('<BQ', buf, pos)
        if op == 0x0F:
            return pos
        pos += 9 + ln


# ------------------------------------------------------------------ cut, metadata.yaml kept

@pytest.mark.parametrize('extra', [0, 5])       # cut exactly after the data / in a record
def test_cut_mcap_with_metadata_is_read_and_recovered(tmp_path, capsys, extra):
    d = tmp_path / 'cut'
    shutil.copytree(VAL, d)
    buf = MCAP.read_bytes()
    (d / MCAP.name).write_bytes(buf[:_data_end(buf) + extra])
    assert (d / 'metadata.yaml').exists()
    whole = bagio.read_run(VAL)
    got = bagio.read_run(d)                         # read_run: the fast path declines it
    assert (got.states.step == whole.states.step).all()
    assert (got.states.X == whole.states.X).all()
    assert got.injections == whole.injections
    assert bagio.read_states(d).n == 720
    err = capsys.readouterr().err
    assert 'unfinished recording' in err and f'recover {d} ' in err
    assert [m.data for m in bagio.read_messages(d)] == [m.data for m in bagio.read_messages(VAL)]
    assert bagio.recorded_qos(d) == {}              # rosbags cannot open it: the defaults

    code, lines, _ = _run([sys.executable, '-m', 'str_driver.bagio', 'recover', d,
                           tmp_path / 'fixed'])
    assert code == 0, lines
    assert bagio.read_states(tmp_path / 'fixed').n == 720
    code, lines, err = _train(d, tmp_path / 'w.npz')
    assert code == 0 and 'unfinished recording' in err, lines


# ------------------------------------------------------------------ special files

def _special(kind: str, target: pathlib.Path) -> None:
    if kind == 'dev_zero':
        target.symlink_to('/dev/zero')
    elif kind == 'fifo':
        os.mkfifo(target)
    elif kind == 'fifo_link':
        os.mkfifo(target.with_name('real_fifo'))
        target.symlink_to(target.with_name('real_fifo'))
    else:
        target.mkdir()


def _layout(tmp_path, kind: str, layout: str) -> tuple[pathlib.Path, pathlib.Path]:
    """(bag to pass, the special file in it)."""
    d = tmp_path / 'bag'
    d.mkdir()
    if layout == 'with_metadata':
        shutil.copy(VAL / 'metadata.yaml', d / 'metadata.yaml')
    f = d / MCAP.name
    _special(kind, f)
    return (f if layout == 'file' else d), f


@pytest.mark.parametrize('kind', ['dev_zero', 'fifo', 'fifo_link'])
@pytest.mark.parametrize('layout', ['file', 'no_metadata', 'with_metadata'])
def test_special_file_refused_before_reading_by_train(tmp_path, kind, layout):
    bag, f = _layout(tmp_path, kind, layout)
    code, lines, _ = _train(bag, tmp_path / 'w.npz')
    assert code == 2 and len(lines) == 1, lines
    assert str(f) in lines[0] and 'not a regular file' in lines[0], lines
    assert ('FIFO' if 'fifo' in kind else 'character device') in lines[0], lines
    assert not (tmp_path / 'w.npz').exists()


def test_special_file_refused_by_every_reader(tmp_path):
    bag, f = _layout(tmp_path, 'fifo', 'no_metadata')
    for read in (bagio.read_run, bagio.read_states, bagio.read_fault_injections,
                 lambda p: list(bagio.read_messages(p)), bagio.check_mcap_magic,
                 bagio.bag_topics):
        with pytest.raises(bagio.BagError, match='not a regular file'):
            read(bag)
    assert bagio.recorded_qos(bag) == {}   # no metadata.yaml: nothing of the file is read
    (bag / 'metadata.yaml').write_text((VAL / 'metadata.yaml').read_text())
    with pytest.raises(bagio.BagError, match='not a regular file'):
        bagio.recorded_qos(bag)
    os.unlink(bag / 'metadata.yaml')       # a metadata.yaml that is a FIFO: refused too
    os.unlink(f)
    shutil.copy(MCAP, f)
    os.mkfifo(bag / 'metadata.yaml')
    with pytest.raises(bagio.BagError, match=r'metadata\.yaml: not a regular file'):
        bagio.read_run(bag)


def test_special_file_refused_by_replay_and_recover(tmp_path):
    bag, f = _layout(tmp_path, 'fifo', 'with_metadata')
    code, lines, _ = _run([REPLAY, '--ros-args', '-p', f'bag:={bag}', '-p', 'delay:=0.0'])
    assert code == 2 and len(lines) == 1 and str(f) in lines[0], lines
    assert 'not a regular file' in lines[0], lines
    code, lines, _ = _run([sys.executable, '-m', 'str_driver.bagio', 'recover', bag,
                           tmp_path / 'fixed'])
    assert code == 2 and len(lines) == 1 and str(f) in lines[0], lines
    assert not (tmp_path / 'fixed').exists()


# ------------------------------------------------------------------ relative_file_paths

@pytest.mark.parametrize('entry', ['abs', 'dotdot', 'abs_same_name'])
def test_metadata_path_outside_the_bag_refused(tmp_path, capsys, entry):
    other = tmp_path / 'other'
    shutil.copytree(OTHER, other)
    d = tmp_path / 'bag'
    shutil.copytree(VAL, d)
    other_mcap = next(other.glob('*.mcap'))
    if entry == 'abs_same_name':            # the name of this bag's own file, elsewhere
        other_mcap = other_mcap.rename(other / MCAP.name)
    name = {'abs': str(other_mcap), 'abs_same_name': str(other_mcap),
            'dotdot': f'../other/{other_mcap.name}'}[entry]
    meta = d / 'metadata.yaml'
    meta.write_text(meta.read_text().replace(f'  - {MCAP.name}\n', f'  - {name}\n'))
    assert name in meta.read_text()
    for read in (bagio.read_run, bagio.read_states, lambda p: list(bagio.read_messages(p))):
        with pytest.raises(bagio.BagError, match='relative_file_paths') as exc:
            read(d)
        assert str(meta) in str(exc.value) and '\n' not in str(exc.value)
    code, lines, _ = _train(d, tmp_path / 'w.npz')
    assert code == 2 and len(lines) == 1 and str(meta) in lines[0], lines
    assert 'relative_file_paths' in lines[0] and name in lines[0], lines


def test_evaluate_on_each_bad_bag(tmp_path, wfile, thfile):
    """evaluate (installed, bounded): a cut bag with metadata.yaml is evaluated with the
    note; a FIFO and a metadata.yaml pointing at another bag are refused, exit 2."""
    cut = tmp_path / 'cut'
    shutil.copytree(VAL, cut)
    buf = MCAP.read_bytes()
    (cut / MCAP.name).write_bytes(buf[:_data_end(buf)])
    code, lines, err = _evaluate(wfile, thfile, cut)
    assert code == 0 and 'unfinished recording' in err, err
    code, lines, _ = _evaluate(wfile, thfile, VAL)
    assert code == 0, lines

    fifo = tmp_path / 'fifo'
    shutil.copytree(VAL, fifo)
    os.unlink(fifo / MCAP.name)
    os.mkfifo(fifo / MCAP.name)
    code, lines, _ = _evaluate(wfile, thfile, fifo)
    assert code == 2 and len(lines) == 1 and str(fifo / MCAP.name) in lines[0], lines
    assert 'not a regular file' in lines[0], lines

    moved = tmp_path / 'moved'
    shutil.copytree(VAL, moved)
    meta = moved / 'metadata.yaml'
    other = next(OTHER.glob('*.mcap'))
    meta.write_text(meta.read_text().replace(f'  - {MCAP.name}\n', f'  - {other}\n'))
    code, lines, _ = _evaluate(wfile, thfile, moved)
    assert code == 2 and len(lines) == 1 and str(meta) in lines[0], lines
    assert 'relative_file_paths' in lines[0], lines
