"""The black box without ROS (core.blackbox): header stamps read from CDR bytes, the ring's
time window and bounds, captures with their pre and post windows written by bagio's writer
and read back with rosbags and mcap, and the storm policy."""

import pathlib

import pytest

from str_driver import bagio
from str_driver.topics import T_DIAGNOSTICS, T_STATE_ESTIMATE, T_TRUNK_STATE
from str_fault_monitor.core import blackbox
from str_fault_monitor.core.blackbox import NS, BlackBox, Ring, StormPolicy

TOPICS = {'str/state': T_TRUNK_STATE, 'str/estimate': T_STATE_ESTIMATE,
          '/diagnostics': T_DIAGNOSTICS}
TS = 0.12


def state_cdr(step, t_s=None, frame_id='base'):
    t_ns = int(round((step * TS if t_s is None else t_s) * NS))
    msg = bagio.make_trunk_state(t_ns, step, 1.0, -1.0, (0.01, 0.02, 0.3), frame_id)
    return bytes(bagio.typestore().serialize_cdr(msg, T_TRUNK_STATE))


def estimate_cdr(step, frame_id=''):
    T = bagio.typestore().types
    import numpy as np
    msg = T[T_STATE_ESTIMATE](header=bagio.make_header(int(step * TS * NS), frame_id),
                              step=step, estimate=np.zeros(5), error=np.zeros(5),
                              in_domain=True, state=np.arange(5.0),
                              one_step_error=np.zeros(5), one_step_valid=True, domain_mass=1.0)
    return bytes(bagio.typestore().serialize_cdr(msg, T_STATE_ESTIMATE))


def diag_cdr():
    T = bagio.typestore().types
    msg = T[T_DIAGNOSTICS](header=bagio.make_header(0), status=[])
    return bytes(bagio.typestore().serialize_cdr(msg, T_DIAGNOSTICS))


@pytest.mark.parametrize('frame_id', ['', 'b', 'base', 'tracker_frame_x'])
def test_header_stamp_and_step_read_from_cdr(frame_id):
    for step in (0, 1, 373, 2 ** 31):
        cdr = state_cdr(step, t_s=12.5, frame_id=frame_id)
        assert blackbox.header_stamp_ns(cdr) == 12_500_000_000
        assert blackbox.header_step(cdr) == step
        assert blackbox.header_step(estimate_cdr(step, frame_id)) == step
    with pytest.raises(ValueError):
        blackbox.header_stamp_ns(b'\x00\x00\x00\x00' + b'\x00' * 12)   # big endian


def test_ring_keeps_the_window_and_its_bounds():
    r = Ring(window_s=3.0, max_messages=1000, max_bytes=10 ** 6)
    for k in range(100):
        r.add(int(k * TS * NS), 'str/state', b'x' * 10)
    ts = [t for t, _, _ in r.items]
    assert ts[-1] - ts[0] <= 3 * NS and ts[0] >= ts[-1] - 3 * NS and len(ts) == 26
    assert r.bytes == 260
    small = Ring(window_s=1000.0, max_messages=10, max_bytes=55)
    for k in range(100):
        small.add(k, 'str/state', b'y' * 10)
    assert len(small.items) == 5 and small.bytes <= 55 and small.dropped == 95
    r.add(0, 'str/state', b'z')                       # time went back by more than a window
    assert len(r.items) == 1 and r.now_ns == 0


class FakeWriter:
    def __init__(self, path, topics):
        self.path, self.topics, self.msgs, self.closed, self.flushes = path, topics, [], False, 0

    def write(self, topic, t_ns, payload):
        self.msgs.append((topic, t_ns))

    def flush(self):
        self.flushes += 1

    def close(self):
        self.closed = True


def feed(bb, robot, steps):
    closed = []
    for k in steps:
        closed += bb.add(robot, 'str/state', state_cdr(k))
        closed += bb.add(robot, 'str/estimate', estimate_cdr(k))
    return closed


def test_capture_has_pre_and_post_windows_and_closes(tmp_path):
    writers = []

    def factory(path, topics):
        writers.append(FakeWriter(path, topics))
        return writers[-1]

    bb = BlackBox(str(tmp_path), TOPICS, factory, window_s=30.0, pre_s=30.0, post_s=30.0)
    feed(bb, 'a', range(0, 400))                      # 48 s
    bb.add_global('/diagnostics', diag_cdr())
    path, state, why = bb.capture('a', 7, int(round(399 * TS * NS)))
    assert path.endswith('fault_000007') and state == 'recording'
    w = writers[0]
    first = min(t for _, t in w.msgs)
    assert (399 * TS * NS - first) / NS == pytest.approx(30.0, abs=TS)
    assert ('/diagnostics', int(round(399 * TS * NS))) in w.msgs   # the newest sample stamp
    closed = feed(bb, 'a', range(400, 700))
    assert [c.record_ids for c in closed] == [[7]] and w.closed
    last = max(t for _, t in w.msgs)
    assert (last - 399 * TS * NS) / NS == pytest.approx(30.0, abs=TS)
    assert 'complete' in bb.describe(closed[0]) and bb.captures == []


def test_storm_policy_share_open_rate_disk(tmp_path):
    clock = [0.0]
    bb = BlackBox(str(tmp_path), TOPICS, FakeWriter, window_s=5.0, pre_s=5.0, post_s=5.0,
                  policy=StormPolicy(max_open=1, max_per_minute=2, disk_budget_bytes=10 ** 9),
                  clock=lambda: clock[0])
    feed(bb, 'a', range(50))
    feed(bb, 'b', range(50))
    assert bb.capture('a', 1)[1] == 'recording'
    path, state, why = bb.capture('a', 2)             # same robot, capture open: shares it
    assert state == 'shared' and path.endswith('fault_000001') and 'fault 1' in why
    assert bb.capture('b', 3)[1:] == ('skipped', '1 captures open (max_open 1)')
    feed(bb, 'a', range(50, 100))                     # capture 1 closes after its 5 s
    assert bb.captures == []
    assert bb.capture('b', 4)[1] == 'recording'
    feed(bb, 'b', range(50, 100))
    state, why = bb.capture('a', 5)[1:]
    assert state == 'skipped' and 'max_per_minute 2' in why
    clock[0] = 61.0
    assert bb.capture('a', 6)[1] == 'recording'       # a minute later: allowed again


def test_disk_budget_stops_new_bags_and_truncates_an_open_one(tmp_path):
    bb = BlackBox(str(tmp_path), TOPICS, FakeWriter, window_s=5.0, pre_s=5.0, post_s=60.0,
                  policy=StormPolicy(max_open=4, max_per_minute=100, disk_budget_bytes=20_000))
    feed(bb, 'a', range(50))
    assert bb.capture('a', 1)[1] == 'recording'
    closed = feed(bb, 'a', range(50, 200))
    assert [c.state for c in closed] == ['truncated'] and bb.used_bytes <= 20_000
    state, why = bb.capture('a', 2)[1:]
    assert state == 'skipped' and 'disk budget' in why


def test_a_real_bag_is_read_by_rosbags_and_mcap(tmp_path):
    def factory(path, topics):
        w = bagio.BagWriter(path)
        for t, ty in topics.items():
            w.add_topic(t, ty)
        return w

    bb = BlackBox(str(tmp_path / 'bb'), TOPICS, factory, window_s=3.0, pre_s=3.0, post_s=2.0)
    feed(bb, 'a', range(100))
    bb.add_global('/diagnostics', diag_cdr())
    path = bb.capture('a', 12)[0]
    assert list(bagio.read_states(path).step) == list(range(74, 100))   # flushed at once
    closed = feed(bb, 'a', range(100, 150))
    assert closed and closed[0].state == 'complete'
    states = bagio.read_states(path)                  # rosbags (metadata.yaml + mcap)
    assert states.step[0] == 99 - 25 and states.step[-1] >= 99 + 16    # detection: step 99
    from mcap.reader import make_reader
    (mcap_file,) = pathlib.Path(path).glob('*.mcap')
    with open(mcap_file, 'rb') as f:
        topics = {ch.topic for _, ch, _ in make_reader(f).iter_messages()}
    assert topics == {'/str/state', '/str/estimate', '/diagnostics'}
    assert bb.used_bytes == blackbox.folder_bytes(str(tmp_path / 'bb'))


def test_close_all_and_a_failing_writer(tmp_path):
    class Broken(FakeWriter):
        def write(self, topic, t_ns, payload):
            raise OSError(28, 'No space left on device')

    bb = BlackBox(str(tmp_path), TOPICS, Broken, window_s=5.0, pre_s=5.0, post_s=5.0)
    feed(bb, 'a', range(10))
    path, state, why = bb.capture('a', 1)
    assert state == 'failed' and 'No space left' in why and bb.captures == []
    bb2 = BlackBox(str(tmp_path), TOPICS, FakeWriter, window_s=5.0, pre_s=5.0, post_s=50.0)
    feed(bb2, 'a', range(10))
    bb2.capture('a', 2)
    (cap,) = bb2.close_all()
    assert cap.state == 'truncated' and cap.writer.closed


def test_bad_windows_refused(tmp_path):
    with pytest.raises(ValueError, match='pre_s'):
        BlackBox(str(tmp_path), TOPICS, FakeWriter, window_s=5.0, pre_s=6.0)
    with pytest.raises(ValueError, match='storm policy'):
        StormPolicy(max_open=0)


def test_bad_payloads_are_ignored_and_a_new_run_ends_a_capture(tmp_path):
    bb = BlackBox(str(tmp_path), TOPICS, FakeWriter, window_s=5.0, pre_s=5.0, post_s=50.0)
    assert bb.add('a', 'str/state', b'\x00\x01') == [] and bb.rejected == 1
    with pytest.raises(ValueError, match='too short'):
        blackbox.header_step(b'\x00\x01\x00\x00' + b'\x00' * 10)
    feed(bb, 'a', range(100, 150))
    bb.capture('a', 1)
    closed = feed(bb, 'a', range(0, 3))               # stamps back to 0: a new run
    assert [c.state for c in closed] == ['complete'] and 'new run' in closed[0].why
