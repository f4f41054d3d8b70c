"""str_driver.bagio.reader: read_messages, read_states, read_fault_injections and
read_run give the same data and the same one-line errors on every path (rosbags, the
tolerant scan, the fast MCAP path); bad states and payloads are refused naming the bag,
the topic and the step or message index."""

from __future__ import annotations

import pathlib
import shutil

import numpy as np
import pytest
from str_driver import bagio

ROOT = pathlib.Path(__file__).resolve().parents[2]
BAGS = ROOT / 'bags'
VAL = BAGS / 'healthy_val_01'
ALL_BAGS = sorted(p for p in BAGS.iterdir() if (p / 'metadata.yaml').exists())


def test_read_states_refuses_out_of_bound_tip_naming_bag_field_step(tmp_path):
    s = bagio.read_states(VAL)
    X = s.X.copy()
    X[300, 2] = 1e300
    bag = tmp_path / 'big'
    bagio.write_run(bag, s.step, s.stamp, X[:, :2], X[:, 2:], np.zeros(s.n, int))
    with pytest.raises(bagio.BagError) as e:
        bagio.read_states(bag)
    msg = str(e.value)
    assert str(bag) in msg and 'step 300' in msg and 'tip.x' in msg and '\n' not in msg


@pytest.mark.parametrize('where', [(5, 6), (599, 0), (0, 599)])
def test_read_states_keeps_duplicate_steps_in_arrival_order(tmp_path, where, capfd):
    """A repeated step is a break of the segment rule, as live: kept where it was
    logged, never sorted away or refused; the bag is noted once with its breaks."""
    s = bagio.read_states(VAL)
    step = s.step.copy()
    step[where[0]] = step[where[1]]                 # in the middle, last, first
    bag = tmp_path / 'dup'
    bagio.write_run(bag, step, s.stamp, s.X[:, :2], s.X[:, 2:], np.zeros(s.n, int))
    capfd.readouterr()
    for read in (lambda: bagio.read_states(bag), lambda: bagio.read_run(bag).states):
        got = read()
        assert np.array_equal(got.step, step) and np.array_equal(got.X, s.X)
    err = capfd.readouterr().err.splitlines()
    notes = [ln for ln in err if 'not in order' in ln]
    assert len(notes) == 1 and str(bag) in notes[0] and '1 break(s)' in notes[0], err


def _rewrite(src, dst, mutate):
    """Copy a bag message by message (raw CDR), mutate(topic, index, data) -> data."""
    counts = {}
    with bagio.BagWriter(dst) as w:
        for m in bagio.read_messages(src):
            i = counts[m.topic] = counts.get(m.topic, -1) + 1
            w.add_topic(m.topic, m.msgtype)
            w.write(m.topic, m.log_time_ns, mutate(m.topic, i, m.data))
    return dst


def test_undeserializable_payload_names_bag_topic_index(tmp_path):
    bag = _rewrite(VAL, tmp_path / 'bad', lambda t, i, d: d[:20] if
                   (t, i) == ('str/state', 123) else d)
    with pytest.raises(bagio.BagError) as e:
        bagio.read_states(bag)
    msg = str(e.value)
    assert 'str/state' in msg and '#123' in msg and str(bag) in msg and '\n' not in msg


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


def test_fault_injection_decoder_equals_the_typestore():
    """The FaultInjection CDR decoder of the fast reader == rosbags' on every committed
    injection (and on details of every length mod 4, non-ASCII, empty); anything it
    does not recognise (big endian, cut, bad lengths) is left to the typestore."""
    from str_driver.bagio import (T_FAULT_INJECTION, TOPIC_FAULT_INJECTION, Injection,
                                  read_messages, stamp_ns, typestore)
    from str_driver.bagio.reader import decode_fault_injection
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
        assert decode_fault_injection(data) == ref(data)
    good = payloads[0]
    be = bytes(ts.serialize_cdr(ts.deserialize_cdr(good, T_FAULT_INJECTION), T_FAULT_INJECTION,
                                little_endian=False))
    for bad in (be, good[:-6], good[:10], b'', good[:-1] + b'x', good + b'\0' * 8):
        assert decode_fault_injection(bad) is None


def test_mcap_magic_checked_naming_the_file(tmp_path):
    bagio.check_mcap_magic(VAL)                                   # committed bag: fine
    bare = tmp_path / 'bare'
    bare.mkdir()
    shutil.copy(next(VAL.glob('*.mcap')), bare / 'a.mcap')
    (bare / 'b.mcap').write_bytes(b'\x89MCAP1\r\n' + b'\0' * 64)
    with pytest.raises(bagio.BagError) as e:
        bagio.check_mcap_magic(bare)
    assert str(e.value) == f'{bare / "b.mcap"}: not an MCAP file (bad magic bytes)'


def test_recorded_qos_of_a_bag_with_metadata_only():
    from rosbags.interfaces import QosDurability
    qos = bagio.recorded_qos(VAL)
    assert set(qos) == {'str/state', 'str/fault_injection'}
    assert (qos['str/state'].durability, qos['str/state'].depth) == (QosDurability.VOLATILE,
                                                                      1000)
    assert (qos['str/fault_injection'].durability,
            qos['str/fault_injection'].depth) == (QosDurability.TRANSIENT_LOCAL, 10)
    assert bagio.recorded_qos(next(VAL.glob('*.mcap'))) == {}     # no metadata.yaml


def test_bad_states_counted_first_named_and_allowed_on_request(tmp_path):
    s = bagio.read_states(VAL)
    X = s.X.copy()
    X[40, 3] = np.nan                 # first bad row: named
    X[41, 0] = np.inf
    X[500, 1] = -1000.5               # |u2| > 1000 steps
    X[501, 4] = 10.0                  # on the bound: fine
    bag = tmp_path / 'bad'
    bagio.write_run(bag, s.step, s.stamp, X[:, :2], X[:, 2:], np.zeros(s.n, int))
    for read in (bagio.read_states, lambda b: bagio.read_run(b).states):
        with pytest.raises(bagio.BagError) as e:
            read(bag)
        assert str(e.value) == (f'{bag}: str/state step 40: tip.y = nan is NaN or infinite '
                                '(3 such sample(s))')
    got = bagio.read_states(bag, allow_nan=True)
    np.testing.assert_array_equal(got.X, X)
