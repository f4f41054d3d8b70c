"""Batch paths of the offline tools: the single-pass bag reader equals the two readers,
evaluate gives the same output with any number of jobs.  (The detector's run equals its
per-sample update: test_detector.py.)"""

import json
import pathlib
import shutil
import subprocess

import numpy as np
import pytest

from str_driver import bagio

from test_launch_file import launch_file  # noqa: F401 - the fixture

BAGS = pathlib.Path(__file__).resolve().parents[2] / 'bags'
ALL_BAGS = sorted(p for p in BAGS.iterdir() if (p / 'metadata.yaml').exists())


def test_committed_bags_found():
    assert len(ALL_BAGS) == 33


@pytest.mark.parametrize('bag', ALL_BAGS, ids=lambda p: p.name)
def test_read_run_equals_the_two_readers(bag):
    run = bagio.read_run(bag)
    s, inj = bagio.read_states(bag), bagio.read_fault_injections(bag)
    for f in ('step', 'stamp', 'X'):
        a, b = getattr(run.states, f), getattr(s, f)
        assert a.dtype == b.dtype and np.array_equal(a, b), f
    assert (run.states.frame_id, run.states.path) == (s.frame_id, s.path)
    assert run.injections == inj


def test_read_run_other_layouts_take_the_generic_reader(tmp_path, capfd):
    src = BAGS / 'tie_trial1'
    ref_s, ref_i = bagio.read_states(src), bagio.read_fault_injections(src)
    # the .mcap file alone, and a folder without metadata.yaml
    mcap = next(src.glob('*.mcap'))
    run = bagio.read_run(mcap)
    assert np.array_equal(run.states.X, ref_s.X) and run.injections == ref_i
    bare = tmp_path / 'bare'
    bare.mkdir()
    shutil.copy(mcap, bare / mcap.name)
    assert np.array_equal(bagio.read_run(bare).states.step, ref_s.step)
    # an unfinished recording (no footer): the tolerant generic scan, with its note
    cut = tmp_path / 'cut'
    cut.mkdir()
    data = mcap.read_bytes()
    (cut / 'cut.mcap').write_bytes(data[:len(data) * 2 // 3])
    # (the committed bags are one chunk: cut inside it, no message is complete -- the
    # same one-line error as read_states)
    with pytest.raises(bagio.BagError) as a:
        bagio.read_run(cut)
    assert capfd.readouterr().err.count('unfinished recording') == 1
    with pytest.raises(bagio.BagError) as b:
        bagio.read_states(cut)
    assert str(a.value) == str(b.value) and 'no messages on topic str/state' in str(a.value)
    # the same one-line errors
    with pytest.raises(bagio.BagError, match='no such bag'):
        bagio.read_run(tmp_path / 'missing')
    with pytest.raises(bagio.BagError, match='no messages on topic str/nothing'):
        bagio.read_run(src, topic='str/nothing')


def test_evaluate_jobs_identical_and_in_input_order(model, capsys):
    from str_fault_monitor.cli import evaluate as evaluate_cli

    bags = [str(BAGS / b) for b in ('motor_trial2', 'healthy_val_15', 'tie_trial1',
                                    'healthy_val_12', 'weight_trial3')]
    args = ['--weights', str(model[0]), '--thresholds', str(model[1]), '--json', *bags]
    outs = []
    for jobs in ('1', '2', '3'):
        assert evaluate_cli.main(args + ['--jobs', jobs]) == 0
        outs.append(capsys.readouterr().out)
    assert outs[0] == outs[1] == outs[2]
    assert [json.loads(line)['bag'] for line in outs[0].splitlines()] == bags
    assert evaluate_cli.main(args + ['--jobs', '0']) == 2
    err = capsys.readouterr().err.strip()
    assert err == 'evaluate: error: --jobs must be >= 1, got 0'
    # a bad bag in a worker: the same one-line error as with --jobs 1
    errs = []
    for jobs in ('1', '2'):
        assert evaluate_cli.main(args[:-5] + [bags[0], str(BAGS / 'README.md'),
                                              '--jobs', jobs]) == 2
        errs.append(capsys.readouterr().err)
    assert errs[0] == errs[1] and errs[0].count('\n') == 1 and 'README.md' in errs[0]


def test_progress_line(capsys):
    from str_fault_monitor.offline.parallel import Progress

    p = Progress('evaluate', 3, enabled=True)
    p.update(1, 720)                    # the first second: nothing
    assert capsys.readouterr().err == ''
    p.t0 -= 2.0                         # as if the run had lasted 2 s
    p.update(3, 720)
    p.close()
    err = capsys.readouterr().err
    assert err.startswith('\revaluate: 3/3 bags, 1,440 samples') and err.endswith('\n')
    q = Progress('evaluate', 3, enabled=False)
    q.t0 -= 2.0
    q.update(3, 720)
    q.close()
    assert capsys.readouterr().err == ''


def test_blas_threads_one_per_process_unless_set(launch_file, monkeypatch):  # noqa: F811
    from str_fault_monitor.nodes import bringup

    from test_launch_file import _perform

    ones = {v: '1' for v in bringup.BLAS_THREAD_VARS}
    assert bringup.blas_env({}) == ones
    assert bringup.blas_env({'OPENBLAS_NUM_THREADS': '4'}) == {'OMP_NUM_THREADS': '1',
                                                              'MKL_NUM_THREADS': '1'}
    for v in bringup.BLAS_THREAD_VARS:
        monkeypatch.delenv(v, raising=False)
    module, classes = launch_file
    _, nodes, _ = _perform(module, classes)
    assert nodes and all(n.kwargs['additional_env'] == ones for n in nodes)
    monkeypatch.setenv('OPENBLAS_NUM_THREADS', '3')
    _, nodes, _ = _perform(module, classes)
    assert all('OPENBLAS_NUM_THREADS' not in n.kwargs['additional_env'] for n in nodes)
    # scripts/env.sh: 1 unless the user set it
    root = BAGS.parent
    script = (f'unset OPENBLAS_NUM_THREADS OMP_NUM_THREADS MKL_NUM_THREADS; {{}} '
              f'source {root}/scripts/env.sh; '
              f'echo $OPENBLAS_NUM_THREADS $OMP_NUM_THREADS $MKL_NUM_THREADS')
    out = subprocess.run(['bash', '-c', script.format('')], capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == ['1', '1', '1']
    out = subprocess.run(['bash', '-c', script.format('export OMP_NUM_THREADS=2;')],
                         capture_output=True, text=True, check=True).stdout.split()
    assert out == ['1', '2', '1']


def test_plain_metadata_reader_equals_yaml(tmp_path):
    """The metadata.yaml shortcut of the fast reader gives the YAML's file list on every
    committed bag, and declines (None: the YAML is parsed) anything else."""
    import yaml
    from str_driver.bagio import _plain_metadata_files
    for b in ALL_BAGS:
        text = (b / 'metadata.yaml').read_text()
        info = yaml.safe_load(text)['rosbag2_bagfile_information']
        assert _plain_metadata_files(text) == info['relative_file_paths']
    text = (ALL_BAGS[0] / 'metadata.yaml').read_text()
    name = yaml.safe_load(text)['rosbag2_bagfile_information']['relative_file_paths'][0]
    for bad in (text.replace("compression_format: ''", 'compression_format: zstd'),
                text.replace('storage_identifier: mcap', 'storage_identifier: sqlite3'),
                text.replace(f'  - {name}\n', f"  - '{name}'\n"),
                text.replace(f'  - {name}\n', f'  - {name}\n  - other dir/x.mcap\n'),
                text.replace('  relative_file_paths:', '  relative_file_paths: []\n  x:'),
                '# comment\n' + text, text + "  storage_identifier: mcap\n"):
        assert bad != text
        assert _plain_metadata_files(bad) is None


def test_fault_injection_decoder_equals_the_typestore():
    """The FaultInjection CDR decoder of the fast reader == rosbags' on every committed
    injection (and on details of every length mod 4, non-ASCII, empty); anything it
    does not recognise (big endian, cut, bad lengths) is left to the typestore."""
    from str_driver.bagio import (T_FAULT_INJECTION, TOPIC_FAULT_INJECTION, Injection,
                                  _decode_fault_injection, read_messages, stamp_ns, typestore)
    ts = typestore()

    def ref(data):
        m = ts.deserialize_cdr(data, T_FAULT_INJECTION)
        return Injection(int(m.step), int(m.fault), str(m.detail), stamp_ns(m.header) * 1e-9)
    payloads = [m.data for b in ALL_BAGS for m in read_messages(b, [TOPIC_FAULT_INJECTION])]
    assert len(payloads) >= 24
    cls = ts.types[T_FAULT_INJECTION]
    hdr = ts.types['std_msgs/msg/Header']
    tm = ts.types['builtin_interfaces/msg/Time']
    for det in ('', 'x', 'ab', 'abc', 'abcd', 'mass 0.05 kg; öπ', 'a' * 301):
        for frame in ('', 'w', 'world'):
            msg = cls(header=hdr(stamp=tm(sec=12, nanosec=345), frame_id=frame), step=77,
                      fault=3, detail=det)
            payloads.append(bytes(ts.serialize_cdr(msg, T_FAULT_INJECTION)))
    for data in payloads:
        assert _decode_fault_injection(data) == ref(data)
    good = payloads[0]
    be = bytes(ts.serialize_cdr(ts.deserialize_cdr(good, T_FAULT_INJECTION), T_FAULT_INJECTION,
                                little_endian=False))
    for bad in (be, good[:-6], good[:10], b'', good[:-1] + b'x', good + b'\0' * 8):
        assert _decode_fault_injection(bad) is None


def test_read_run_message_blocks_split_by_channel_and_size(tmp_path):
    """The fast walker's blocks (runs of records of one channel and one size) end at a
    record of another channel with the same size, at a payload of another size (a
    longer frame_id) and at the fault injections: read_run equals the generic reader."""
    from str_driver.bagio import (T_TRUNK_STATE, TOPIC_FAULT_INJECTION, TOPIC_STATE,
                                  BagWriter, make_fault_injection, make_trunk_state)
    bag = tmp_path / 'mixed'
    rng = np.random.default_rng(3)
    with BagWriter(bag) as w:
        w.add_topic(TOPIC_STATE, T_TRUNK_STATE)
        w.add_topic('/other/str/state', T_TRUNK_STATE)
        w.add_topic(TOPIC_FAULT_INJECTION, 'str_msgs/msg/FaultInjection')
        k = 0
        for run in (40, 1, 17, 15, 3, 60, 16):
            for _ in range(run):
                t = 1_000_000 + k * 120_000_000
                frame = 'base' if k % 50 != 7 else 'a_longer_frame'
                w.write(TOPIC_STATE, t, make_trunk_state(t, k, *rng.normal(size=2),
                                                         rng.normal(size=3), frame))
                k += 1
            w.write('/other/str/state', t + 1, make_trunk_state(t + 1, 9000 + k, 0.0, 0.0,
                                                                np.zeros(3), 'base'))
            if run == 3:
                w.write(TOPIC_FAULT_INJECTION, t + 2, make_fault_injection(t + 2, k, 2, 'b'))
    items = bagio._walk_mcap(next(bag.glob('*.mcap')))
    assert sum(isinstance(m, bagio._MessageBlock) for m in items) >= 3   # the fast path ran
    run = bagio.read_run(bag)
    s, inj = bagio.read_states(bag), bagio.read_fault_injections(bag)
    assert np.array_equal(run.states.step, s.step) and np.array_equal(run.states.X, s.X)
    assert np.array_equal(run.states.stamp, s.stamp) and run.injections == inj
    assert run.states.n == 152 and len(inj) == 1
    other = bagio.read_run(bag, topic='/other/str/state')
    assert other.states.n == 7 and np.all(other.states.step >= 9000)
