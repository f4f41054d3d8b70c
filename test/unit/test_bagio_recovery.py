"""str_driver.bagio.recovery (and the readers' tolerant scan): a bag cut after its last
chunk (a killed recorder) is read whole, the user is told how to recover it, and
`recover` writes a complete bag."""

from __future__ import annotations

import pathlib

from str_driver import bagio

ROOT = pathlib.Path(__file__).resolve().parents[2]
BAGS = ROOT / 'bags'
VAL = BAGS / 'healthy_val_01'


def _cut_copy(tmp_path, name='cut'):
    """The .mcap of VAL alone (no metadata.yaml), cut after its last chunk (no summary)."""
    from mcap.reader import make_reader
    src = next(VAL.glob('*.mcap'))
    with open(src, 'rb') as fh:
        summary = make_reader(fh).get_summary()
    end = max(ci.chunk_start_offset + ci.chunk_length for ci in summary.chunk_indexes)
    d = tmp_path / name
    d.mkdir()
    (d / src.name).write_bytes(src.read_bytes()[:end + 3])     # +3: a torn next record
    return d


def test_cut_mcap_without_metadata_reads_all_samples_and_says_how_to_recover(tmp_path,
                                                                               capsys):
    d = _cut_copy(tmp_path)
    s = bagio.read_states(d)
    assert s.n == 720
    err = capsys.readouterr().err
    assert 'unfinished' in err and 'python3 -m str_driver.bagio recover' in err
    assert bagio.main(['recover', str(d), str(tmp_path / 'fixed')]) == 0
    assert bagio.read_states(tmp_path / 'fixed').n == 720
    assert (tmp_path / 'fixed' / 'metadata.yaml').exists()


def test_recover_keeps_every_message_and_never_overwrites(tmp_path, capsys):
    d = _cut_copy(tmp_path)
    before = [(m.topic, m.msgtype, m.log_time_ns, m.data) for m in bagio.read_messages(d)]
    counts = bagio.recover_bag(d, tmp_path / 'fixed')
    after = [(m.topic, m.msgtype, m.log_time_ns, m.data)
             for m in bagio.read_messages(tmp_path / 'fixed')]
    assert after == before and sum(counts.values()) == len(before)
    assert counts == {'str/state': 720, 'str/fault_injection': 1}
    capsys.readouterr()
    # an existing destination: exit 2, one line naming it, the bag left as it was
    assert bagio.main(['recover', str(d), str(tmp_path / 'fixed')]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith('error: ') and 'exists already' in err[0]
    assert [m.data for m in bagio.read_messages(tmp_path / 'fixed')] == [b[3] for b in before]
    # a source that is not a bag: exit 2, one line
    assert bagio.main(['recover', str(tmp_path / 'missing'), str(tmp_path / 'x')]) == 2
    assert 'no such bag' in capsys.readouterr().err and not (tmp_path / 'x').exists()
