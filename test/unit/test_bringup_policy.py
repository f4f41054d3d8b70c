"""bringup's graph and exit policy as pure functions (the launch file uses the same)."""

import pytest

from str_fault_monitor.nodes import bringup


@pytest.mark.parametrize('name, rc, policy', [
    ('driver', 0, 'finished'), ('driver', 2, 'refused'), ('monitor', 2, 'refused'),
    ('monitor', 0, 'died'), ('estimator', 1, 'died'), ('driver', -9, 'died'),
    ('record', -15, 'died'),
])
def test_exit_policy(name, rc, policy):
    assert bringup.exit_policy(name, rc) == policy


def test_sim_time_goes_to_every_node_but_the_driver():
    for name in ('estimator', 'monitor', 'record'):
        assert bringup.node_overrides(name, use_sim_time=True)['use_sim_time'] is True
    assert 'use_sim_time' not in bringup.node_overrides('driver', use_sim_time=True)
    assert bringup.node_overrides('estimator') == {}


def test_graph_nodes_record_first_and_no_driver():
    assert [n for n, _, _ in bringup.graph_nodes(record=True, no_driver=False)] == \
        ['record', 'driver', 'estimator', 'monitor', 'fault_manager']
    assert [n for n, _, _ in bringup.graph_nodes(record=False, no_driver=True,
                                                 fault_manager=False)] == ['estimator', 'monitor']


def test_fault_manager_on_by_default_with_its_database():
    a = bringup.build_parser().parse_args(['--fault-db', '/data/faults.sqlite'])
    assert a.fault_manager is True
    argv = bringup.Graph(a).argv('fault_manager', 'str_fault_monitor', 'fault_manager')
    assert 'database:=/data/faults.sqlite' in argv
    assert bringup.build_parser().parse_args(['--no-fault-manager']).fault_manager is False


def test_a_restarted_recorder_writes_a_new_bag():
    args = bringup.build_parser().parse_args(['--record', '/bags/run'])
    g = bringup.Graph(args)
    first = g.argv('record', 'str_driver', 'record')
    again = g.argv('record', 'str_driver', 'record', restarts=2)
    assert 'output:=/bags/run' in first and 'output:=/bags/run_2' in again


def test_respawn_defaults_and_no_respawn():
    a = bringup.build_parser().parse_args([])
    assert a.respawn is True and a.respawn_delay == bringup.RESPAWN_DELAY == 1.0
    assert bringup.build_parser().parse_args(['--no-respawn']).respawn is False
    assert bringup.main(['--respawn-delay', '-1']) == 2


def test_dds_profile_env_only_under_localhost_and_never_over_the_users(tmp_path):
    """bringup and the launch file give the nodes the loopback-only Fast DDS profile under
    LOCALHOST when the caller set none (robots without scripts/env.sh)."""
    from str_fault_monitor.nodes.bringup import dds_profile_env

    share = tmp_path / 'share' / 'str_driver' / 'config'
    share.mkdir(parents=True)
    (share / 'fastdds_localhost.xml').write_text('<profiles/>')
    base = {'AMENT_PREFIX_PATH': f'/nonexistent:{tmp_path}'}
    env = dds_profile_env({**base, 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'})
    assert env == {'FASTRTPS_DEFAULT_PROFILES_FILE': str(share / 'fastdds_localhost.xml'),
                   'FASTDDS_DEFAULT_PROFILES_FILE': str(share / 'fastdds_localhost.xml')}
    assert dds_profile_env({**base, 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET'}) == {}
    assert dds_profile_env({**base, 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
                            'FASTRTPS_DEFAULT_PROFILES_FILE': '/mine.xml'}) == {}


def test_start_state_goes_to_the_managed_nodes_only():
    assert bringup.MANAGED == {'estimator', 'monitor', 'isolator', 'fault_manager'}
    for name in ('estimator', 'monitor', 'isolator', 'fault_manager'):
        assert bringup.node_overrides(name, start_state='inactive') == \
            {'start_state': 'inactive'}
    for name in ('driver', 'record', 'live_view'):
        assert bringup.node_overrides(name, start_state='inactive') == {}
    assert bringup.build_parser().parse_args([]).start_state is None      # the nodes' own
    args = bringup.build_parser().parse_args(['--start-state', 'unconfigured'])
    argv = bringup.Graph(args).argv('monitor', 'str_fault_monitor', 'monitor')
    assert 'start_state:=unconfigured' in argv
    with pytest.raises(SystemExit):
        bringup.build_parser().parse_args(['--start-state', 'paused'])
