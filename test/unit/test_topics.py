"""str_driver.topics: the graph's names, pinned (nodes, bags, launch files and docs use
them), and every type of the table known to the bags' typestore."""

from __future__ import annotations

from str_driver import topics


def test_names_of_the_graph():
    assert (topics.TOPIC_STATE, topics.TOPIC_ESTIMATE, topics.TOPIC_NORM_ERROR,
            topics.TOPIC_STATISTICS, topics.TOPIC_FAULT, topics.TOPIC_FAULT_INJECTION,
            topics.TOPIC_FAULT_ISOLATION, topics.TOPIC_DIAGNOSTICS) == (
        'str/state', 'str/estimate', 'str/norm_error', 'str/statistics', 'str/fault',
        'str/fault_injection', 'str/fault_isolation', '/diagnostics')
    assert (topics.SRV_INJECT_FAULT, topics.SRV_RESET, topics.SRV_RELOAD_THRESHOLDS) == (
        'str/inject_fault', 'str/reset', 'str/reload_thresholds')
    assert (topics.TOPIC_FAULTS, topics.SRV_ACKNOWLEDGE_FAULT) == ('str/faults',
                                                                   'str/acknowledge_fault')
    assert topics.TOPIC_NODE_EVENTS == 'str/node_events'
    assert topics.LATCHED_TOPICS == {'str/fault', 'str/fault_injection'}
    assert list(topics.TOPIC_TYPES.items()) == [
        ('str/state', 'str_msgs/msg/TrunkState'),
        ('str/estimate', 'str_msgs/msg/StateEstimate'),
        ('str/norm_error', 'str_msgs/msg/NormError'),
        ('str/statistics', 'str_msgs/msg/ProfileStatistics'),
        ('str/fault', 'str_msgs/msg/FaultEvent'),
        ('str/fault_injection', 'str_msgs/msg/FaultInjection'),
        ('/diagnostics', 'diagnostic_msgs/msg/DiagnosticArray'),
    ]


def test_every_type_is_known_to_the_bags():
    from str_driver import bagio
    known = bagio.typestore().fielddefs
    types = [v for k, v in vars(topics).items() if k.startswith('T_')]
    assert len(types) == 10 and all(t in known for t in types)
    assert all(t in known for t in topics.TOPIC_TYPES.values())
