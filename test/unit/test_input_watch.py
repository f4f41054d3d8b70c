"""str_driver.liveness.InputWatch: the liveness contract without ROS (times are given)."""

import pytest

from str_driver.liveness import InputWatch

TS = 0.12


def test_stale_after_the_limit_and_cleared_by_the_next_sample():
    w = InputWatch(TS, 7, grace=10.0, now=0.0)
    assert w.limit == pytest.approx(0.84)
    t = 0.0
    for k in range(5):
        t = 1.0 + k * TS
        assert w.sample(k, t) is None
        assert w.poll(t) is None
    last = t
    assert w.poll(last + 0.84) is None            # exactly at the limit: not yet late
    assert not w.stale
    ch = w.poll(last + 0.85)
    assert ch is not None and ch.kind == 'DETECTED'
    assert ch.silent_s == pytest.approx(0.85) and ch.limit_s == pytest.approx(0.84)
    assert ch.last_step == 4 and w.stale and w.stale_events == 1
    assert w.poll(last + 2.0) is None             # reported once
    back = w.sample(5, last + 3.0)
    assert back is not None and back.kind == 'CLEARED'
    assert back.silent_s == pytest.approx(3.0) and back.last_step == 4
    assert not w.stale and w.sample(6, last + 3.1) is None


def test_no_first_sample_is_stale_after_the_grace_only():
    w = InputWatch(TS, 7, grace=10.0, now=100.0)
    assert w.poll(105.0) is None                  # far beyond 7 periods, but within grace
    assert w.current_limit() == 10.0
    ch = w.poll(110.5)
    assert ch.kind == 'DETECTED' and ch.last_step is None
    assert ch.silent_s == pytest.approx(10.5) and ch.limit_s == 10.0
    assert 'since start' in w.describe('str/state', 110.5)
    assert w.sample(0, 111.0).kind == 'CLEARED'
    assert w.current_limit() == pytest.approx(0.84)   # from now on: periods


def test_gaps_count_lost_samples_and_new_runs_lose_nothing():
    w = InputWatch(TS, 7, grace=1.0, now=0.0)
    for i, step in enumerate([0, 1, 2, 5, 6, 10, 0, 1, 1]):
        w.sample(step, 0.01 * i)
    assert (w.gaps, w.lost, w.new_runs, w.samples) == (2, 2 + 3, 2, 9)
    assert w.take_period() == (2, 5)
    assert w.take_period() == (0, 0)              # per period, totals stay
    w.sample(4, 0.2)
    assert w.take_period() == (1, 2) and (w.gaps, w.lost) == (3, 7)


def test_describe_names_topic_duration_and_limit():
    w = InputWatch(TS, 7, grace=10.0, now=0.0)
    w.sample(41, 1.0)
    text = w.describe('str/estimate', 2.5)
    assert text == ('no sample on str/estimate for 1.50 s after step 41 '
                    '(limit 7 periods x 0.12 s = 0.84 s)')


@pytest.mark.parametrize('kw, word', [
    (dict(period=0.0, stale_periods=7, grace=1.0), 'period'),
    (dict(period=TS, stale_periods=-1, grace=1.0), 'stale_periods'),
    (dict(period=TS, stale_periods=7, grace=float('nan')), 'grace'),
    (dict(period=float('inf'), stale_periods=7, grace=1.0), 'period'),
])
def test_bad_arguments_are_refused_with_their_name(kw, word):
    with pytest.raises(ValueError, match=word):
        InputWatch(now=0.0, **kw)


def test_flowing_for_restarts_after_a_silence():
    w = InputWatch(TS, 7, grace=10.0, now=0.0)
    assert w.flowing_for(0.5) == 0.0              # nothing yet
    for k in range(10):
        w.sample(k, 1.0 + k * TS)
    assert w.flowing_for(2.0) == pytest.approx(1.0)
    assert w.flowing_for(5.0) == 0.0              # overdue: not flowing
    w.sample(10, 6.0)                             # back after a silence > limit
    w.sample(11, 6.1)
    assert w.flowing_for(6.2) == pytest.approx(0.2)


def test_one_bogus_step_is_a_new_run_not_billions_of_lost_samples():
    w = InputWatch(TS, 7, grace=1.0, now=0.0)
    for k, step in enumerate([0, 1, 2, 4294967295, 3, 4, 5]):
        w.sample(step, now=k * TS)
    assert (w.gaps, w.lost) == (0, 0)             # the jump and the way back: two new runs
    assert w.new_runs == 2
    assert w.take_period() == (0, 0)
    # a gap up to MAX_GAP_S of samples is still lost data
    from str_driver.liveness import MAX_GAP_S
    n = int(MAX_GAP_S / TS)
    w.sample(5 + n + 1, now=10.0)
    assert (w.gaps, w.lost) == (1, n)
