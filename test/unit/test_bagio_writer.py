"""str_driver.bagio.writer: BagWriter refuses what it cannot write in one line, records
the graph's topics with the QoS the nodes offer, and write_run writes a run as the driver
publishes it. Expectations are written here by hand."""

from __future__ import annotations

import numpy as np
import pytest
from str_driver import bagio


def test_graph_topics_and_their_bag_qos():
    assert bagio.GRAPH_TOPICS == {
        'str/state': ('str_msgs/msg/TrunkState', dict(reliable=True, depth=1000)),
        'str/estimate': ('str_msgs/msg/StateEstimate', dict(reliable=True, depth=1000)),
        'str/norm_error': ('str_msgs/msg/NormError', dict(reliable=True, depth=1000)),
        'str/fault': ('str_msgs/msg/FaultEvent',
                      dict(reliable=True, transient_local=True, depth=100)),
        'str/fault_injection': ('str_msgs/msg/FaultInjection',
                                dict(reliable=True, transient_local=True, depth=10)),
        'str/statistics': ('str_msgs/msg/ProfileStatistics', dict(reliable=True, depth=1000)),
    }


def test_writer_refusals_are_one_line(tmp_path):
    (tmp_path / 'old').mkdir()
    with pytest.raises(bagio.BagError, match='exists already; refusing to overwrite'):
        bagio.BagWriter(tmp_path / 'old')
    with bagio.BagWriter(tmp_path / 'b') as w:
        with pytest.raises(bagio.BagError, match="unknown message type 'x/msg/Nope'"):
            w.add_topic('a', 'x/msg/Nope')
        with pytest.raises(bagio.BagError, match='topic other was not added'):
            w.write('/other', 0, b'')


def test_graph_topic_added_on_first_write_with_its_qos(tmp_path):
    from rosbags.interfaces import QosDurability
    from rosbags.rosbag2 import Reader
    bag = tmp_path / 'b'
    with bagio.BagWriter(bag) as w:
        w.write('/str/fault_injection', 5, bagio.make_fault_injection(5, 0, 0))
        w.write('str/state', 6, bagio.make_trunk_state(6, 0, 1.0, 2.0, (0.1, 0.2, 0.3)))
        assert w.counts == {'str/fault_injection': 1, 'str/state': 1}
    with Reader(bag) as r:
        conns = {c.topic: c for c in r.connections}
    assert set(conns) == {'/str/fault_injection', '/str/state'}      # stored qualified
    inj = conns['/str/fault_injection'].ext.offered_qos_profiles[0]
    state = conns['/str/state'].ext.offered_qos_profiles[0]
    assert inj.durability == QosDurability.TRANSIENT_LOCAL and inj.depth == 10
    assert state.durability == QosDurability.VOLATILE and state.depth == 1000


def test_write_run_injection_at_start_and_at_every_change(tmp_path):
    n = 8
    fault = np.array([0, 0, 2, 2, 2, 0, 4, 4])
    tip = np.arange(3 * n, dtype=float).reshape(n, 3) * 1e-3
    u = np.arange(2 * n, dtype=float).reshape(n, 2)
    bag = tmp_path / 'run'
    bagio.write_run(bag, np.arange(10, 10 + n), np.arange(n) * 0.12, u, tip, fault,
                    details={2: 'band'}, frame_id='w')
    s = bagio.read_states(bag)
    assert list(s.step) == list(range(10, 18)) and s.frame_id == 'w'
    np.testing.assert_array_equal(s.X, np.hstack([u, tip]))
    np.testing.assert_array_equal(s.stamp, np.round(np.arange(n) * 0.12 * 1e9) * 1e-9)
    inj = [(i.step, i.fault, i.detail) for i in bagio.read_fault_injections(bag)]
    assert inj == [(10, 0, ''), (12, 2, 'band'), (15, 0, ''), (16, 4, '')]
    assert bagio.fault_onset(bagio.read_fault_injections(bag)) == (12, 2)


def test_metadata_says_jazzy_in_both_copies(tmp_path):
    """metadata.yaml and the MCAP file's copy of it name the distro of the message
    definitions (rosbags would write its own name); the bag reads on every path."""
    from mcap.reader import make_reader
    from str_driver.bagio import mcapscan

    bag = tmp_path / 'b'
    bagio.write_run(bag, np.arange(20), np.arange(20) * 0.12, np.zeros((20, 2)),
                    np.full((20, 3), 0.1), np.zeros(20, int))
    meta = (bag / 'metadata.yaml').read_text()
    assert '\n  ros_distro: jazzy\n' in meta and 'rosbags' not in meta
    assert bagio.ROS_DISTRO == 'jazzy'
    with open(bag / 'b.mcap', 'rb') as fh:
        records = list(make_reader(fh).iter_metadata())
    copy = [r.metadata['serialized_metadata'] for r in records if r.name == 'rosbag2']
    assert len(copy) == 1 and 'ros_distro: jazzy' in copy[0] and 'rosbags' not in copy[0]
    assert mcapscan.plain_metadata_files(meta) == ['b.mcap']      # the fast path's layout
    fast, generic = bagio.read_run(bag).states, bagio.read_states(bag)
    assert fast.n == generic.n == 20 and np.array_equal(fast.X, generic.X)


def test_write_run_adds_the_stated_start_exactly(tmp_path):
    start = 1_735_689_600 * 10**9
    bag = tmp_path / 'b'
    bagio.write_run(bag, np.arange(50), np.arange(50) * 0.12, np.zeros((50, 2)),
                    np.full((50, 3), 0.1), np.zeros(50, int), start_ns=start)
    msgs = [m for m in bagio.read_messages(bag) if m.topic == 'str/state']
    assert [m.log_time_ns for m in msgs] == [start + k * 120_000_000 for k in range(50)]
    stamps = [bagio.stamp_ns(m.decode().header) for m in msgs]
    assert stamps == [m.log_time_ns for m in msgs]
    inj = bagio.read_fault_injections(bag)
    assert inj[0].stamp == start * 1e-9


def test_simulate_starts_at_its_stated_time(tmp_path, capsys):
    import yaml
    from str_driver import simulate_cli

    for argv, start in (([], simulate_cli.SIM_START_TIME), (['--start-time', '0'], 0.0),
                        (['--start-time', '1e9'], 1e9)):
        bag = tmp_path / f'sim_{start:.0f}'
        assert simulate_cli.main(['-o', str(bag), '--loops', '1', *argv]) == 0
        s = bagio.read_states(bag)
        assert s.stamp[0] == pytest.approx(start, abs=1e-6) and s.n == 120
        info = yaml.safe_load((bag / 'metadata.yaml').read_text())
        info = info['rosbag2_bagfile_information']
        assert info['starting_time']['nanoseconds_since_epoch'] == int(start * 1e9)
        assert info['ros_distro'] == 'jazzy'
    assert simulate_cli.SIM_START_TIME > 0
    for bad in ('-1', 'nan', '2147483600'):       # the last: the run would end past 2**31 s
        assert simulate_cli.main(['-o', str(tmp_path / 'x'), '--start-time', bad]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and '--start-time' in err[0], err
