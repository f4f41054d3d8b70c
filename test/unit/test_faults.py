"""Fault records without ROS: the grouping rule, the states, operator actions, the status
wording with the diagnostic aggregator's stale rule (str_fault_monitor.core.faults)."""

import pytest

from str_fault_monitor.core import faults
from str_fault_monitor.core.faults import (CLEARED, CONFIRMED, DETECTED, Event, FaultBook,
                                           FaultError, Isolation)


def ev(profile, step, detected=True, robot='str_a', **kw):
    return Event(robot=robot, profile=profile, detected=detected, step=step, stamp=step * 0.12,
                 statistic=2.0, statistic_threshold=1.0, **kw)


def created(changes):
    return [c.record for c in changes if c.what == 'created']


def test_profiles_and_symptoms_of_one_fault_join_one_record():
    book = FaultBook(confirm_samples=8)
    ctx = {'state': [1, 2, 0.1, 0.2, 0.3], 'estimate': [1, 2, 0.1, 0.2, 0.31]}
    (rec,) = created(book.event(ev('fast', 373), 1.0, ctx))
    assert rec.state == DETECTED and rec.id is None and rec.severity == 'error'
    assert rec.freeze['state'] == ctx['state'] and rec.freeze['statistic'] == 2.0
    ch = book.event(ev('out_of_domain', 380), 2.0)
    assert [c.what for c in ch] == ['joined'] and rec.state == DETECTED   # a symptom
    ch = book.event(ev('default', 418), 3.0)
    assert [c.what for c in ch] == ['joined', 'confirmed'] and rec.state == CONFIRMED
    assert rec.profiles == ['fast', 'out_of_domain', 'default'] and rec.last_step == 418
    assert rec.freeze['profile'] == 'fast' and rec.freeze['step'] == 373   # frozen at detection
    # another robot's fault is another record
    (other,) = created(book.event(ev('fast', 400, robot='str_b'), 4.0))
    assert other is not rec


def test_confirmed_after_confirm_samples_still_active():
    book = FaultBook(confirm_samples=8)
    (rec,) = created(book.event(ev('fast', 100), 0.0))
    assert book.sample('str_a', 107, 0.0) == [] and rec.state == DETECTED
    (ch,) = book.sample('str_a', 108, 0.0)
    assert ch.what == 'confirmed' and rec.confirmed_step == 108
    assert book.sample('str_a', 109, 0.0) == []            # said once


def test_cleared_when_every_profile_cleared_then_a_new_record():
    book = FaultBook()
    (rec,) = created(book.event(ev('fast', 10), 0.0))
    book.event(ev('default', 12), 0.0)
    assert [c.what for c in book.event(ev('fast', 20, detected=False), 0.0)] == ['joined']
    assert rec.open and rec.active == ['default']
    (ch,) = book.event(ev('default', 30, detected=False), 0.0)
    assert ch.what == 'cleared' and rec.state == CLEARED and rec.cleared_by == 'monitor'
    (rec2,) = created(book.event(ev('fast', 40), 0.0))
    assert rec2 is not rec
    # a transient: detected -> cleared, never confirmed
    book.event(ev('fast', 41, detected=False), 0.0)
    assert rec2.state == CLEARED and rec2.confirmed_step is None


def test_input_stale_is_its_own_channel_confirmed_at_once():
    book = FaultBook()
    (trunk,) = created(book.event(ev('fast', 10), 0.0))
    (stale,) = created(book.event(ev('input_stale', 50), 0.0))
    assert stale is not trunk and stale.state == CONFIRMED and stale.kind == 'input_stale'
    assert stale.severity == 'error'


def test_out_of_domain_alone_is_a_warning_and_healthy_isolation_too():
    book = FaultBook()
    (rec,) = created(book.event(ev('out_of_domain', 10), 0.0))
    assert rec.severity == 'warning'
    book.event(ev('out_of_domain', 12, detected=False), 0.0)
    (rec,) = created(book.event(ev('fast', 20), 0.0))
    iso = Isolation('str_a', 20, 'healthy', 0.9, 36, ('healthy', 'motor'), (1.0, 9.0),
                    (1.0, 5.0), 16)
    (ch,) = book.isolation(iso, 0.0)
    assert rec.kind == 'healthy' and rec.severity == 'warning' and rec.state == DETECTED


def test_isolation_names_the_kind_confirms_and_fills_the_freeze_frame():
    book = FaultBook()
    (rec,) = created(book.event(ev('fast', 373), 0.0))
    iso = Isolation('str_a', 373, 'motor', 0.99, 389, ('healthy', 'motor'), (50.0, 3.0),
                    (9.0, 1.1), 16)
    assert [c.what for c in book.isolation(iso, 0.0)] == ['isolated', 'confirmed']
    assert rec.kind == 'motor' and rec.freeze['isolation']['scores'] == [50.0, 3.0]
    assert book.isolation(iso, 0.0) == []                  # latched again: no change
    wrong = Isolation('str_a', 999, 'tie', 0.9, 1000, (), (), (), 16)
    assert book.isolation(wrong, 0.0) == []                # no record detected there


def test_fill_freeze_adds_only_what_was_missing():
    book = FaultBook()
    (rec,) = created(book.event(ev('fast', 5), 0.0))
    assert 'state' not in rec.freeze
    (ch,) = book.fill_freeze(rec, {'state': [0] * 5, 'estimate': [1] * 5}, 0.0)
    assert ch.what == 'frozen' and rec.freeze['estimate'] == [1] * 5
    assert book.fill_freeze(rec, {'state': [9] * 5}, 0.0) == [] and rec.freeze['state'] == [0] * 5


def test_operator_actions():
    book = FaultBook()
    (rec,) = created(book.event(ev('fast', 5), 0.0))
    rec.id = 7
    with pytest.raises(FaultError, match='say who'):
        faults.acknowledge(rec, '  ', 'x', 1.0)
    ch = faults.acknowledge(rec, 'ana', 'seen, robot stopped', 1.0)
    assert ch.what == 'acknowledged' and rec.ack_by == 'ana' and rec.open
    with pytest.raises(FaultError, match='already acknowledged by ana'):
        faults.acknowledge(rec, 'bob', '', 2.0)
    faults.clear(rec, 'ana', 'tendon replaced', 3.0)
    assert rec.state == CLEARED and rec.cleared_by == 'ana'
    with pytest.raises(FaultError, match='already cleared'):
        faults.clear(rec, 'ana', '', 4.0)
    # the book forgets a record cleared by hand: the next DETECTED opens a new one
    book.replace(rec)
    assert created(book.event(ev('default', 9), 0.0))


def test_merge_operator_keeps_what_another_process_wrote():
    book = FaultBook()
    (rec,) = created(book.event(ev('fast', 5), 0.0))
    stored = rec.copy()
    faults.acknowledge(stored, 'cli', 'from the shell', 1.0)
    book.event(ev('default', 6), 2.0)                       # the node's copy moves on
    faults.merge_operator(rec, stored)
    assert rec.acknowledged and rec.ack_by == 'cli' and rec.profiles == ['fast', 'default']


def test_restart_groups_with_the_loaded_open_record():
    book = FaultBook()
    (rec,) = created(book.event(ev('fast', 5), 0.0))
    rec.id = 3
    again = FaultBook()
    again.load([rec.copy()])
    assert [c.what for c in again.event(ev('default', 8), 0.0)] == ['joined', 'confirmed']


def test_status_levels_follow_the_aggregator_rule():
    book = FaultBook()
    (rec,) = created(book.event(ev('fast', 5), 0.0))
    rec.id = 1
    assert faults.robot_status([], False, '')[0] == faults.OK
    assert faults.robot_status([rec], False, '')[0] == faults.ERROR_LEVEL
    faults.acknowledge(rec, 'ana', '', 0.0)
    assert faults.robot_status([rec], False, '')[0] == faults.WARN
    level, text = faults.robot_status([rec], True, 'no str/state for 4.0 s')
    assert level == faults.STALE and 'no str/state' in text
    S, E, W, OK = faults.STALE, faults.ERROR_LEVEL, faults.WARN, faults.OK
    assert faults.summary_status({'a': S, 'b': S})[0] == S          # all stale: STALE
    level, text = faults.summary_status({'a': S, 'b': OK})
    assert level == E and 'a' in text                               # one stale: ERROR
    assert faults.summary_status({'a': W, 'b': OK})[0] == W
    assert faults.summary_status({'a': OK})[0] == OK


def test_confirm_samples_must_be_positive():
    with pytest.raises(ValueError, match='confirm_samples'):
        FaultBook(confirm_samples=0)


def test_an_open_record_is_kept_however_many_records_follow_on_another_channel():
    book = FaultBook()
    (trunk,) = created(book.event(ev('fast', 1), 0.0))
    trunk.id = 1
    for k in range(20):                                    # 20 stale episodes meanwhile
        (st,) = created(book.event(ev('input_stale', 10 + 2 * k), 0.0))
        st.id = 100 + k
        book.event(ev('input_stale', 11 + 2 * k, detected=False), 0.0)
    assert trunk in book.records('str_a') and book.find(1) is trunk
    assert len(book.records('str_a')) == 9                 # the open one + the last 8


def test_a_new_run_closes_the_record_the_last_run_left_open():
    book = FaultBook(confirm_samples=8)
    (rec,) = created(book.event(ev('fast', 373), 0.0))
    book.event(ev('default', 418), 0.0)                 # the run ends with the fault active
    assert book.sample('str_a', 370, 0.0) == []         # a sample overtaken by the event
    (ch,) = book.sample('str_a', 0, 5.0)                 # the next run: step 0
    assert ch.what == 'cleared' and rec.state == CLEARED and rec.cleared_by == 'fault_manager'
    assert 'new run' in rec.clear_why and 'fast, default' in rec.clear_why and rec.active == []
    # the next run's fault is a record of its own, also when its event comes first
    (rec2,) = created(book.event(ev('fast', 373), 6.0))
    assert rec2 is not rec
    (rec3,) = created(book.event(ev('fast', 400, robot='str_b'), 0.0))
    changes = book.event(ev('fast', 5, robot='str_b'), 1.0)   # event of a new run first
    assert [c.what for c in changes] == ['cleared', 'created'] and rec3.state == CLEARED
