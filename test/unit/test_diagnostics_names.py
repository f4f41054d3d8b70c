"""Diagnostics names: diagnostic_updater's '<node>: <task>' form, and the shipped
diagnostic_aggregator analyzers match every node's task (in any namespace)."""

import yaml

from conftest import INSTALL

AGGREGATOR = INSTALL / 'str_fault_monitor' / 'share' / 'str_fault_monitor' / 'config' / \
    'diagnostic_aggregator.yaml'


def test_aggregator_yaml_is_installed_and_groups_every_task():
    from str_driver.rosutil import TASK_DRIVER, TASK_ESTIMATOR, TASK_MONITOR

    doc = yaml.safe_load(AGGREGATOR.read_text())
    params = doc['analyzers']['ros__parameters']
    assert params['path'] == 'STR'
    analyzers = {k: v for k, v in params.items() if isinstance(v, dict)}
    assert all(a['type'] == 'diagnostic_aggregator/GenericAnalyzer'
               for a in analyzers.values())
    for task in (TASK_DRIVER, TASK_ESTIMATOR, TASK_MONITOR):
        for name in (f'driver: {task}', f'str_a/monitor: {task}', f'fleet/str_b/x: {task}'):
            hits = [k for k, a in analyzers.items()
                    if any(c in name for c in a.get('contains', []))]
            assert len(hits) == 1, (name, hits)


def test_aggregator_groups_the_fault_managers_statuses():
    doc = yaml.safe_load(AGGREGATOR.read_text())
    analyzers = {k: v for k, v in doc['analyzers']['ros__parameters'].items()
                 if isinstance(v, dict)}
    for name in ('fault_manager: Fault manager', 'fault_manager: Fault manager str_a',
                 'fleet/fault_manager: Fault manager robot_00'):
        hits = [k for k, a in analyzers.items() if any(c in name for c in a['contains'])]
        assert hits == ['fault_manager'], (name, hits)
