"""The fault history on disk without ROS (core.faultstore): schema version and migrations,
one transaction per change, events applied once, ids continue, a kill -9 of a writer
loses no committed record, one-line refusals of wrong files."""

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time

import pytest

from str_fault_monitor.core import faults
from str_fault_monitor.core.faults import Event, FaultBook
from str_fault_monitor.core.faultstore import SCHEMA_VERSION, FaultStore, StoreError


def ev(profile, step, detected=True, robot='str_a'):
    return Event(robot=robot, profile=profile, detected=detected, step=step, stamp=step * 0.12,
                 statistic=3.0, statistic_threshold=1.0, detail='d')


def apply(store, book, e, at=1.0):
    with store.transaction():
        if not store.add_event(e, at):
            return []
        changes = book.event(e, at)
        for ch in changes:
            store.save(ch)
            store.link_event(ch.record.id)
    return changes


def test_new_database_is_wal_versioned_with_a_migrations_row(tmp_path):
    s = FaultStore(tmp_path / 'f.sqlite')
    assert s.schema_version() == SCHEMA_VERSION
    assert [m[0] for m in s.migrations()] == list(range(1, SCHEMA_VERSION + 1))
    assert s.db.execute('PRAGMA journal_mode').fetchone()[0] == 'wal'
    s.close()
    again = FaultStore(tmp_path / 'f.sqlite')               # opening again migrates nothing
    assert len(again.migrations()) == SCHEMA_VERSION


def test_records_round_trip_events_once_history_per_change(tmp_path):
    s, book = FaultStore(tmp_path / 'f.sqlite'), FaultBook()
    (ch,) = apply(s, book, ev('fast', 373))
    rid = ch.record.id
    assert rid == 1
    assert apply(s, book, ev('fast', 373)) == []            # the same event again: ignored
    apply(s, book, ev('default', 418))
    rec = s.get(rid)
    assert rec.profiles == ['fast', 'default'] and rec.state == 'confirmed'
    assert rec.freeze['step'] == 373 and rec.freeze['statistic'] == 3.0
    assert [h['change'] for h in s.history(rid)] == ['created', 'joined', 'confirmed']
    assert [(e['profile'], e['step']) for e in s.events(rid)] == [('fast', 373),
                                                                   ('default', 418)]


def test_ids_continue_after_reopening(tmp_path):
    s, book = FaultStore(tmp_path / 'f.sqlite'), FaultBook()
    apply(s, book, ev('fast', 1))
    apply(s, book, ev('fast', 2, detected=False))
    s.close()
    s2, book2 = FaultStore(tmp_path / 'f.sqlite'), FaultBook()
    book2.load(s2.records(open_only=True))
    (ch,) = apply(s2, book2, ev('fast', 10))
    assert ch.record.id == 2


def test_a_failed_transaction_leaves_nothing(tmp_path):
    s = FaultStore(tmp_path / 'f.sqlite')
    with pytest.raises(RuntimeError):
        with s.transaction():
            s.add_event(ev('fast', 1), 0.0)
            raise RuntimeError('boom')
    assert s.db.execute('SELECT COUNT(*) FROM events').fetchone()[0] == 0


def test_operator_action_in_its_own_transaction_and_unknown_id(tmp_path):
    s, book = FaultStore(tmp_path / 'f.sqlite'), FaultBook()
    (ch,) = apply(s, book, ev('fast', 1))
    s.operate(ch.record.id, faults.acknowledge, 'ana', 'seen')
    assert s.get(1).acknowledged and s.get(1).ack_by == 'ana'
    with pytest.raises(faults.FaultError, match='no fault record 99'):
        s.operate(99, faults.acknowledge, 'ana', '')
    # the node's stale copy saving a later change keeps the acknowledgement
    book.event(ev('default', 3), 2.0)
    with s.transaction():
        s.save(faults.Change(ch.record, 'joined', ''))
    assert s.get(1).acknowledged and s.get(1).profiles == ['fast', 'default']


def test_wrong_files_are_refused_in_one_line(tmp_path):
    with pytest.raises(StoreError, match='does not exist'):
        FaultStore(tmp_path / 'missing.sqlite', migrate=False)
    junk = tmp_path / 'junk.sqlite'
    junk.write_bytes(b'this is not sqlite at all' * 100)
    with pytest.raises(StoreError, match='junk.sqlite: file is not a database'):
        FaultStore(junk)
    other = tmp_path / 'other.sqlite'
    sqlite3.connect(other).execute('CREATE TABLE t (x)').connection.commit()
    before = other.read_bytes()
    with pytest.raises(StoreError, match='not a fault database'):
        FaultStore(other)
    assert other.read_bytes() == before              # refused before anything is written
    newer = tmp_path / 'newer.sqlite'
    FaultStore(newer).close()
    c = sqlite3.connect(newer)
    c.execute(f'PRAGMA user_version = {SCHEMA_VERSION + 1}')
    c.commit()
    c.close()
    with pytest.raises(StoreError, match=f'schema version {SCHEMA_VERSION + 1} is newer'):
        FaultStore(newer)
    old = tmp_path / 'old.sqlite'
    FaultStore(old).close()
    c = sqlite3.connect(old)
    c.execute('PRAGMA user_version = 0')
    c.commit()
    c.close()
    with pytest.raises(StoreError, match='not a fault database|schema version 0'):
        FaultStore(old, migrate=False)
    for e in (StoreError,):
        assert issubclass(e, ValueError)


WRITER = r'''
import sys, time
from str_fault_monitor.core.faults import Event, FaultBook
from str_fault_monitor.core.faultstore import FaultStore
s, book = FaultStore(sys.argv[1]), FaultBook()
for k in range(100000):
    for detected in (True, False):
        e = Event('str_a', 'fast', detected, k, k * 0.12)
        with s.transaction():
            s.add_event(e, time.time())
            for ch in book.event(e, time.time()):
                s.save(ch)
        if detected:
            print(ch.record.id, flush=True)
'''


def test_kill_9_of_a_writer_loses_no_committed_record(tmp_path):
    db = tmp_path / 'f.sqlite'
    p = subprocess.Popen([sys.executable, '-c', WRITER, str(db)], stdout=subprocess.PIPE,
                         text=True, env={**os.environ})
    seen = []
    end = time.monotonic() + 30
    while len(seen) < 40 and time.monotonic() < end:
        seen.append(int(p.stdout.readline()))
    os.kill(p.pid, signal.SIGKILL)
    p.wait(10)
    assert len(seen) == 40, 'the writer did not get going'
    s = FaultStore(db)
    ids = [r.id for r in s.records()]
    # every id the writer saw committed is there, once, and the ids are 1..n without a hole
    assert set(seen) <= set(ids) and ids == list(range(1, len(ids) + 1))
    assert all(json.loads(json.dumps(r.as_dict())) for r in s.records())
    n = len(ids)
    book = FaultBook()
    (ch,) = apply(s, book, ev('fast', 10 ** 6))
    assert ch.record.id == n + 1                             # ids continue after the kill


def test_two_writers_share_one_database_keyed_by_robot(tmp_path):
    """Two managers (or a manager and the `faults` command) on one file: ids unique, each
    robot's records apart, an acknowledgement by one seen by the other."""
    a, b = FaultStore(tmp_path / 'f.sqlite'), FaultStore(tmp_path / 'f.sqlite')
    ba, bb = FaultBook(), FaultBook()
    for k in range(5):
        apply(a, ba, ev('fast', 10 * k, robot='r1'))
        apply(b, bb, ev('fast', 10 * k, robot='r2'))
        apply(a, ba, ev('fast', 10 * k + 1, detected=False, robot='r1'))
        apply(b, bb, ev('fast', 10 * k + 1, detected=False, robot='r2'))
    assert [r.id for r in a.records()] == list(range(1, 11))
    assert [r.id for r in a.records(robot='r2', newest=2)] == [8, 10]
    assert {r.robot for r in b.records(robot='r1')} == {'r1'} and len(b.records(robot='r2')) == 5
    a.changed_elsewhere()                          # b's commits so far
    assert not a.changed_elsewhere()
    b.operate(2, faults.acknowledge, 'ana', '')
    assert a.changed_elsewhere() and a.get(2).ack_by == 'ana'


def test_node_events_stored_once(tmp_path):
    s = FaultStore(tmp_path / 'f.sqlite')
    e = dict(robot='str_a', node='/str_a/monitor', kind='reload', transition='reload',
             state='active', success=1, path='/t.yaml', sha256='ab' * 8, step=99,
             message='thresholds reloaded', stamp_ns=12 * 10 ** 9)
    assert s.add_node_event(1.0, **e) and not s.add_node_event(2.0, **e)   # latched again
    assert s.add_node_event(3.0, **{**e, 'stamp_ns': 13 * 10 ** 9, 'success': 0})
    rows = s.node_events('str_a')
    assert [r['success'] for r in rows] == [True, False] and rows[0]['sha256'] == 'ab' * 8
    assert s.node_events('other') == []
