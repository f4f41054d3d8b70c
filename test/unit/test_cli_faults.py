"""`faults` over a database written by the store: list / show / acknowledge / export, and
one-line errors with exit 2 (missing database, wrong schema version, unknown id)."""

import json
import sqlite3

import pytest

from str_fault_monitor.cli.faults import main
from str_fault_monitor.core.faults import Event, FaultBook
from str_fault_monitor.core.faultstore import SCHEMA_VERSION, FaultStore


@pytest.fixture
def db(tmp_path):
    path = tmp_path / 'f.sqlite'
    s, book = FaultStore(path), FaultBook()
    ctx = {'state': [1.0, 2.0, 0.01, 0.02, 0.3], 'estimate': [1.0, 2.0, 0.011, 0.02, 0.3]}
    for e in (Event('str_a', 'fast', True, 373, 44.76, 24.0, 18.7),
              Event('str_a', 'default', True, 418, 50.16, 1.1, 1.0),
              Event('str_b', 'fast', True, 10, 1.2, 30.0, 18.7),
              Event('str_b', 'fast', False, 30, 3.6)):
        with s.transaction():
            s.add_event(e, 0.0)
            for ch in book.event(e, 0.0, ctx):
                s.save(ch)
                s.link_event(ch.record.id)
    s.add_node_event(0.0, robot='str_a', node='/str_a/monitor', kind='reload',
                     transition='reload', state='active', success=0, path='/t/bad.yaml',
                     sha256='', step=417, message='reload refused: bad', stamp_ns=50 * 10 ** 9)
    s.close()
    return path


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_list_show_export(db, capsys, tmp_path):
    code, out, _ = run(capsys, '--db', str(db), 'list')
    assert code == 0 and len(out.splitlines()) == 2
    code, out, _ = run(capsys, '--db', str(db), 'list', '--json', '--robot', 'str_a')
    (rec,) = json.loads(out)
    assert rec['id'] == 1 and rec['state'] == 'confirmed' and rec['profiles'] == ['fast',
                                                                                  'default']
    code, out, _ = run(capsys, '--db', str(db), 'list', '--open', '--json')
    assert [r['id'] for r in json.loads(out)] == [1]
    code, out, _ = run(capsys, '--db', str(db), 'show', '1')
    assert code == 0 and 'freeze-frame (fast at step 373)' in out and 'statistic 24 > 18.7' in out
    assert 'confirmed at step 418: profiles agree' in out
    code, out, _ = run(capsys, '--db', str(db), 'show', '1', '--json')
    shown = json.loads(out)
    assert [e['step'] for e in shown['events']] == [373, 418] and len(shown['history']) == 3
    dest = tmp_path / 'all.json'
    assert run(capsys, '--db', str(db), 'export', '-o', str(dest))[0] == 0
    doc = json.loads(dest.read_text())
    assert doc['schema_version'] == SCHEMA_VERSION and [r['id'] for r in doc['records']] == [1, 2]
    assert [e['step'] for e in doc['node_events']] == [417]
    code, out, _ = run(capsys, '--db', str(db), 'nodes')
    assert code == 0 and '/str_a/monitor' in out and 'FAILED  reload refused: bad' in out
    (e,) = json.loads(run(capsys, '--db', str(db), 'nodes', '--json', '--robot', 'str_a')[1])
    assert e['success'] is False and e['path'] == '/t/bad.yaml'


def test_acknowledge_persists_and_refusals(db, capsys):
    code, out, _ = run(capsys, '--db', str(db), 'acknowledge', '1', '--who', 'ana', '--why',
                       'seen')
    assert code == 0 and 'ack by ana' in out
    (rec,) = json.loads(run(capsys, '--db', str(db), 'list', '--json', '--robot', 'str_a')[1])
    assert rec['acknowledged'] and rec['ack_by'] == 'ana' and rec['ack_why'] == 'seen'
    code, _, err = run(capsys, '--db', str(db), 'acknowledge', '1', '--who', 'bob')
    assert code == 2 and err.strip() == 'faults: error: fault 1 is already acknowledged by ana'
    code, _, err = run(capsys, '--db', str(db), 'acknowledge', '2', '--who', 'bob', '--clear')
    assert code == 2 and 'already cleared' in err                 # acknowledged, not cleared
    code, _, err = run(capsys, '--db', str(db), 'show', '99')
    assert code == 2 and err.strip() == f'faults: error: no fault record 99 in {db}'
    code, _, err = run(capsys, '--db', str(db), 'acknowledge', '99', '--who', 'x')
    assert code == 2 and 'no fault record 99' in err and len(err.splitlines()) == 1


def test_missing_and_wrong_version_databases(db, capsys, tmp_path):
    missing = tmp_path / 'nope.sqlite'
    code, _, err = run(capsys, '--db', str(missing), 'list')
    assert code == 2 and err.strip() == f'faults: error: fault database {missing} does not exist'
    assert not missing.exists()                                   # reading creates nothing
    c = sqlite3.connect(db)
    c.execute(f'PRAGMA user_version = {SCHEMA_VERSION + 4}')
    c.commit()
    c.close()
    for argv in (('list',), ('acknowledge', '1', '--who', 'x')):
        code, _, err = run(capsys, '--db', str(db), *argv)
        assert code == 2 and f'schema version {SCHEMA_VERSION + 4} is newer' in err
        assert len(err.splitlines()) == 1
    code, _, err = run(capsys, '--db', str(db), 'frobnicate')
    assert code == 2 and len(err.splitlines()) == 1
