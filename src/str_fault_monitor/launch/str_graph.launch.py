"""ROS 2 launch file of the STR graph, for robots with an apt-installed Jazzy (`ros2 launch`).

    ros2 launch str_fault_monitor str_graph.launch.py namespace:=/str_a \\
        weights:=/path/weights.npz thresholds:=/path/thresholds.yaml backend:=firmata \\
        [record:=/path/bag] [no_driver:=true] [use_sim_time:=true] [respawn:=false] \\
        [isolator_bank:=/path/bank.json] [live_view:=true] [fault_db:=/path/faults.sqlite] \\
        [start_state:=active|inactive|unconfigured] \\
        [params:="driver:fault:=motor;monitor:clear_samples:=20"]

At parity with the `bringup` executable (what this repository's tests and demo use, since
launch is not available as wheels here): the same nodes and parameter overrides, built by
the same functions (str_fault_monitor.nodes.bringup.graph_nodes / node_overrides), the same
parameters file (config/graph.yaml, or params_file:=...), use_sim_time on every node but
the driver (the clock source), and the same policy when a node dies (docs/liveness.md):
respawn after respawn_delay s unless respawn:=false (then the rest keeps running); a node
that exits with code 2 (refused its configuration) or the driver finishing its run (exit 0)
shuts the graph down. A restarted recorder writes a new bag, <record>_<n> for its n-th
restart, as bringup's does (the recorder refuses to overwrite a bag, so a plain respawn
into the same folder would exit 2 and stop the graph): the recorder is started again by
its exit handler instead of by respawn. test/unit/test_launch_file.py checks this against
bringup.

The estimator, monitor, isolator and fault_manager are managed (lifecycle) nodes, started
as launch_ros LifecycleNode actions: launch follows their transition events, and a ChangeState event
(or `ros2 lifecycle set`) drives them. Each takes itself to its start_state when it starts
(start_state:=, bringup --start-state; default active), so the graph comes up judging,
and a respawned node comes back in the same state, with no transition to replay.
"""

import os

import yaml
from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import (DeclareLaunchArgument, EmitEvent, OpaqueFunction,
                            RegisterEventHandler, TimerAction)
from launch.event_handlers import OnProcessExit
from launch.events import Shutdown
from launch_ros.actions import LifecycleNode, Node

from str_fault_monitor.nodes.bringup import (MANAGED, RESPAWN_DELAY, blas_env,
                                             dds_profile_env, exit_policy, graph_nodes,
                                             node_overrides, parse_param)

ARGUMENTS = (  # (name, default, description)
    ('namespace', '', 'namespace of this robot, e.g. /str_a'),
    ('params_file', '', "one parameters YAML for all nodes ('' = the shipped "
                        'share/str_fault_monitor/config/graph.yaml)'),
    ('backend', '', "driver backend sim | firmata ('' = the parameters file's)"),
    ('use_sim_time', 'false', 'estimator, monitor and record follow /clock (never the driver)'),
    ('weights', '', "estimator weights .npz ('' = the parameters file's)"),
    ('thresholds', '', "monitor thresholds YAML ('' = the parameters file's)"),
    ('record', '', "also record the graph to this bag folder ('' = no recorder)"),
    ('no_driver', 'false', 'start estimator and monitor only (e.g. to consume a replayed bag)'),
    ('respawn', 'true', 'restart a node that dies (false: leave it dead, the rest runs on)'),
    ('respawn_delay', str(RESPAWN_DELAY), 'seconds before a dead node is restarted'),
    ('isolator_bank', '', "also start the isolator with this mode bank ('' = no isolator)"),
    ('live_view', 'false', 'also start live_view (Foxglove WebSocket)'),
    ('fault_manager', 'true', 'start the fault manager (records, history, black box)'),
    ('fault_db', '', "the fault manager's SQLite database ('' = its parameter, "
                     '$ROS_HOME/str_faults.sqlite)'),
    ('start_state', '', "lifecycle state of estimator, monitor, isolator and fault_manager "
                        "at start: active | inactive | unconfigured ('' = active, their "
                        'default)'),
    ('params', '', "extra parameters, 'NODE:NAME:=VALUE' separated by ';' "
                   '(bringup -p NODE:NAME:=VALUE)'),
)


def _true(text: str) -> bool:
    return text.strip().lower() in ('true', '1', 'yes')


def _graph(context):
    cfg = {name: context.launch_configurations.get(name, default)
           for name, default, _ in ARGUMENTS}
    cfg['params_file'] = cfg['params_file'] or os.path.join(
        get_package_share_directory('str_fault_monitor'), 'config', 'graph.yaml')
    cfg['extra'] = {}
    for item in filter(None, (t.strip() for t in cfg['params'].split(';'))):
        node, key, value = parse_param(item)
        cfg['extra'].setdefault(node, {})[key] = yaml.safe_load(value)  # as ROS reads -p
    actions = []
    for name, pkg, exe in graph_nodes(record=bool(cfg['record']),
                                      no_driver=_true(cfg['no_driver']),
                                      isolator=bool(cfg['isolator_bank']),
                                      live_view=_true(cfg['live_view']),
                                      fault_manager=_true(cfg['fault_manager'])):
        actions += _started(cfg, name, pkg, exe, restarts=0)
    return actions


def _started(cfg, name, pkg, exe, restarts):
    """The Node of one graph member (its ``restarts``-th start) and its exit handler."""
    respawn = _true(cfg['respawn'])
    record = cfg['record'] or None
    if record and restarts:
        record = f'{record}_{restarts}'        # a new bag: the recorder never overwrites
    overrides = node_overrides(name, use_sim_time=_true(cfg['use_sim_time']),
                               backend=cfg['backend'] or None,
                               weights=cfg['weights'] or None,
                               thresholds=cfg['thresholds'] or None, record=record,
                               bank=cfg['isolator_bank'] or None,
                               start_state=cfg['start_state'] or None,
                               fault_db=cfg['fault_db'] or None)
    overrides.update(cfg['extra'].get(name, {}))
    action = LifecycleNode if name in MANAGED else Node
    node = action(package=pkg, executable=exe, name=name, namespace=cfg['namespace'],
                parameters=[cfg['params_file']] + ([overrides] if overrides else []),
                output='screen', respawn=respawn and name != 'record',
                respawn_delay=float(cfg['respawn_delay']),
                additional_env={**blas_env(), **dds_profile_env()})
    return [node, RegisterEventHandler(OnProcessExit(
        target_action=node, on_exit=_on_exit(cfg, name, pkg, exe, restarts)))]


def _on_exit(cfg, name, pkg, exe, restarts):
    def handler(event, context):
        policy = exit_policy(name, event.returncode)
        if policy == 'finished':
            return [EmitEvent(event=Shutdown(reason='driver finished its run'))]
        if policy == 'refused':
            return [EmitEvent(event=Shutdown(
                reason=f'{name} refused its configuration (exit code {event.returncode})'))]
        shutting_down = bool(getattr(context, 'is_shutdown', False))
        if name == 'record' and _true(cfg['respawn']) and not shutting_down:
            return [TimerAction(period=float(cfg['respawn_delay']),
                                actions=_started(cfg, name, pkg, exe, restarts + 1))]
        return None    # 'died': respawn (or, with respawn:=false, the rest keeps running)
    return handler


def generate_launch_description():
    return LaunchDescription(
        [DeclareLaunchArgument(name, default_value=default, description=text)
         for name, default, text in ARGUMENTS] + [OpaqueFunction(function=_graph)])
