"""The installed launch file at parity with `bringup`, checked WITHOUT the launch package.

launch / launch_ros are not available as wheels here, so the test puts small stand-ins
for the few names the launch file imports into sys.modules (for this test only), runs
generate_launch_description(), performs its OpaqueFunction with the given launch
arguments, and compares every Node it creates (package, executable, namespace, parameters
file, parameter overrides, respawn) with the command line `bringup` builds for the same
options. The exit handlers are checked against bringup's policy too.
"""

from __future__ import annotations

import importlib.util
import shlex
import sys
import types

import pytest
import yaml

from conftest import INSTALL

LAUNCH_FILE = INSTALL / 'str_fault_monitor' / 'share' / 'str_fault_monitor' / 'launch' / \
    'str_graph.launch.py'


class _Action:
    def __init__(self, *args, **kwargs):
        self.args, self.kwargs = args, kwargs


def _stub_modules():
    """Stand-ins that record their constructor arguments."""
    mods = {}

    def mod(name, **attrs):
        m = types.ModuleType(name)
        for k, v in attrs.items():
            setattr(m, k, v)
        mods[name] = m
        return m

    classes = {n: type(n, (_Action,), {}) for n in (
        'LaunchDescription', 'DeclareLaunchArgument', 'OpaqueFunction', 'RegisterEventHandler',
        'EmitEvent', 'OnProcessExit', 'Shutdown', 'Node', 'LaunchConfiguration',
        'TimerAction')}
    # launch_ros' LifecycleNode is a Node (its subclass) that also follows transitions
    classes['LifecycleNode'] = type('LifecycleNode', (classes['Node'],), {})
    mod('launch', LaunchDescription=classes['LaunchDescription'])
    mod('launch.actions', **{n: classes[n] for n in (
        'DeclareLaunchArgument', 'OpaqueFunction', 'RegisterEventHandler', 'EmitEvent',
        'TimerAction')})
    mod('launch.event_handlers', OnProcessExit=classes['OnProcessExit'])
    mod('launch.events', Shutdown=classes['Shutdown'])
    mod('launch.substitutions', LaunchConfiguration=classes['LaunchConfiguration'])
    mod('launch_ros')
    mod('launch_ros.actions', Node=classes['Node'], LifecycleNode=classes['LifecycleNode'])
    return mods, classes


@pytest.fixture
def launch_file(monkeypatch):
    assert LAUNCH_FILE.is_file(), f'{LAUNCH_FILE} not installed: run make build'
    mods, classes = _stub_modules()
    for name, m in mods.items():
        monkeypatch.setitem(sys.modules, name, m)
    spec = importlib.util.spec_from_file_location('str_graph_launch', LAUNCH_FILE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module, classes


def _perform(module, classes, **arguments):
    """The Node actions (and event handlers) for these launch arguments."""
    ld = module.generate_launch_description()
    entities = ld.args[0]
    declared = {e.args[0]: e.kwargs['default_value'] for e in entities
                if isinstance(e, classes['DeclareLaunchArgument'])}
    unknown = set(arguments) - set(declared)
    assert not unknown, f'launch file does not declare {unknown}'
    opaque = [e for e in entities if isinstance(e, classes['OpaqueFunction'])]
    assert len(opaque) == 1
    ctx = types.SimpleNamespace(launch_configurations={**declared, **arguments})
    actions = opaque[0].kwargs['function'](ctx)
    nodes = [a for a in actions if isinstance(a, classes['Node'])]
    handlers = [a.args[0] for a in actions if isinstance(a, classes['RegisterEventHandler'])]
    return declared, nodes, handlers


def _bringup_graph(cli: list[str]):
    """{name: (exe path, namespace, params file, {param: value})} as bringup starts them."""
    from str_fault_monitor.nodes import bringup

    args = bringup.build_parser().parse_args(cli)
    graph = bringup.Graph(args)
    out = {}
    for name, pkg, exe in bringup.graph_nodes(record=bool(args.record),
                                              no_driver=args.no_driver,
                                              isolator=bool(args.isolator),
                                              live_view=args.live_view,
                                              fault_manager=args.fault_manager):
        argv = graph.argv(name, pkg, exe)
        ns, params, over = '', None, {}
        i = argv.index('--ros-args') + 1
        while i < len(argv):
            flag, value = argv[i], argv[i + 1]
            if flag == '-r' and value.startswith('__ns:='):
                ns = value.split(':=', 1)[1]
            elif flag == '--params-file':
                params = value
            elif flag == '-p':
                key, text = value.split(':=', 1)
                over[key] = yaml.safe_load(text)
            else:
                raise AssertionError(f'unexpected bringup argument {flag} {value}')
            i += 2
        out[name] = (pkg, exe, ns, params, over)
    return args, out


def _launch_graph(nodes):
    out = {}
    for n in nodes:
        kw = n.kwargs
        params = kw['parameters']
        over = {}
        for extra in params[1:]:
            over.update(extra)
        out[kw['name']] = (kw['package'], kw['executable'], kw['namespace'], params[0], over)
    return out


CASES = [
    # (bringup command line, the same options as launch arguments)
    ([], {}),
    (['--namespace', '/str_a', '--use-sim-time', '--weights', '/w.npz', '--thresholds',
      '/t.yaml', '--backend', 'firmata'],
     dict(namespace='/str_a', use_sim_time='true', weights='/w.npz', thresholds='/t.yaml',
          backend='firmata')),
    (['--record', '/bags/run1', '--use-sim-time'], dict(record='/bags/run1', use_sim_time='true')),
    (['--no-driver', '--use-sim-time', '--params', '/my/graph.yaml'],
     dict(no_driver='true', use_sim_time='true', params_file='/my/graph.yaml')),
    (['--no-respawn', '--respawn-delay', '2.5'], dict(respawn='false', respawn_delay='2.5')),
    (['--isolator', '/bank.json', '--thresholds', '/t.yaml', '--live-view'],
     dict(isolator_bank='/bank.json', thresholds='/t.yaml', live_view='true')),
    (['-p', 'driver:fault:=motor', '-p', 'monitor:clear_samples:=20', '-p',
      'driver:speedup:=2.5', '-p', 'monitor:latch:=true'],
     dict(params='driver:fault:=motor; monitor:clear_samples:=20;driver:speedup:=2.5;'
                 'monitor:latch:=true')),
    (['--start-state', 'inactive', '--isolator', '/bank.json', '--record', '/bags/r'],
     dict(start_state='inactive', isolator_bank='/bank.json', record='/bags/r')),
    (['--fault-db', '/data/faults.sqlite'], dict(fault_db='/data/faults.sqlite')),
    (['--no-fault-manager'], dict(fault_manager='false')),
]


@pytest.mark.parametrize('cli, arguments', CASES, ids=lambda v: shlex.join(v) if
                         isinstance(v, list) else None)
def test_launch_file_starts_what_bringup_starts(launch_file, cli, arguments):
    module, classes = launch_file
    _, nodes, handlers = _perform(module, classes, **arguments)
    args, expected = _bringup_graph(cli)
    got = _launch_graph(nodes)
    assert set(got) == set(expected)
    for name in expected:
        pkg, exe, ns, params, over = expected[name]
        # bringup runs <prefix>/lib/<pkg>/<exe>; launch names package and executable
        assert got[name][:2] == (pkg, exe), name
        assert got[name][2] == ns, name
        assert got[name][3] == params, f'{name}: parameters file'
        assert got[name][4] == over, f'{name}: parameter overrides'
    for n in nodes:
        # the recorder is restarted by its exit handler (a new bag), not by respawn
        assert n.kwargs['respawn'] is (args.respawn and n.kwargs['name'] != 'record')
        assert n.kwargs['respawn_delay'] == args.respawn_delay
    assert len(handlers) == len(nodes)


def test_sim_time_never_on_the_driver_and_options_exist(launch_file):
    module, classes = launch_file
    declared, nodes, _ = _perform(module, classes, use_sim_time='true', record='/b')
    for arg in ('namespace', 'params_file', 'use_sim_time', 'record', 'no_driver', 'respawn',
                'respawn_delay', 'weights', 'thresholds', 'backend'):
        assert arg in declared
    by_name = _launch_graph(nodes)
    assert set(by_name) == {'driver', 'estimator', 'monitor', 'record', 'fault_manager'}
    assert 'use_sim_time' not in by_name['driver'][4]
    assert all(by_name[n][4].get('use_sim_time') is True
               for n in ('estimator', 'monitor', 'record'))
    assert by_name['record'][4]['output'] == '/b'
    # the default parameters file is the installed graph.yaml, as for bringup
    assert by_name['driver'][3].endswith('share/str_fault_monitor/config/graph.yaml')
    _, nodes, _ = _perform(module, classes, no_driver='true')
    assert {n.kwargs['name'] for n in nodes} == {'estimator', 'monitor', 'fault_manager'}


def test_managed_nodes_are_lifecycle_nodes_and_take_the_start_state(launch_file):
    """estimator, monitor, isolator, fault_manager start as LifecycleNode actions (launch
    follows their transitions); start_state goes to them only, and by default to none of them
    (their own default: active)."""
    module, classes = launch_file
    _, nodes, _ = _perform(module, classes, isolator_bank='/bank.json', record='/b')
    kinds = {n.kwargs['name']: type(n).__name__ for n in nodes}
    assert kinds == {'record': 'Node', 'driver': 'Node', 'estimator': 'LifecycleNode',
                     'monitor': 'LifecycleNode', 'isolator': 'LifecycleNode',
                     'fault_manager': 'LifecycleNode'}
    assert all('start_state' not in _launch_graph(nodes)[n][4] for n in kinds)
    _, nodes, _ = _perform(module, classes, isolator_bank='/bank.json',
                           start_state='unconfigured')
    over = _launch_graph(nodes)
    assert {n for n in over if over[n][4].get('start_state') == 'unconfigured'} == \
        {'estimator', 'monitor', 'isolator', 'fault_manager'}
    assert 'start_state' not in over['driver'][4]


@pytest.mark.parametrize('name, rc, shuts_down', [
    ('driver', 0, True),        # finished its run
    ('monitor', 2, True),       # refused its configuration: a respawn would fail again
    ('driver', 2, True),
    ('estimator', -9, False),   # killed: respawn (or leave dead), the rest runs on
    ('monitor', 1, False),
    ('estimator', 0, False),
])
def test_exit_handlers_follow_bringups_policy(launch_file, name, rc, shuts_down):
    from str_fault_monitor.nodes.bringup import exit_policy

    module, classes = launch_file
    _, nodes, handlers = _perform(module, classes)
    i = [n.kwargs['name'] for n in nodes].index(name)
    assert handlers[i].kwargs['target_action'] is nodes[i]
    out = handlers[i].kwargs['on_exit'](types.SimpleNamespace(returncode=rc), None)
    emitted = [a for a in (out or []) if isinstance(a, classes['EmitEvent'])]
    assert bool(emitted) is shuts_down
    if emitted:
        assert isinstance(emitted[0].kwargs['event'], classes['Shutdown'])
    assert (exit_policy(name, rc) != 'died') is shuts_down


@pytest.mark.parametrize('respawn', ['true', 'false'])
def test_a_dead_recorder_restarts_into_a_new_bag_as_with_bringup(launch_file, respawn):
    from str_fault_monitor.nodes import bringup

    module, classes = launch_file
    _, nodes, handlers = _perform(module, classes, record='/bags/run', respawn=respawn,
                                  respawn_delay='2.5')
    i = [n.kwargs['name'] for n in nodes].index('record')
    cli = ['--record', '/bags/run'] + (['--no-respawn'] if respawn == 'false' else [])
    graph = bringup.Graph(bringup.build_parser().parse_args(cli))
    for restart in (1, 2):
        out = handlers[i].kwargs['on_exit'](types.SimpleNamespace(returncode=-9), None)
        if respawn == 'false':
            assert out is None                   # left dead; the rest keeps running
            return
        (timer,) = out
        assert isinstance(timer, classes['TimerAction']) and timer.kwargs['period'] == 2.5
        new = [a for a in timer.kwargs['actions'] if isinstance(a, classes['Node'])]
        handlers = [a.args[0] for a in timer.kwargs['actions']
                    if isinstance(a, classes['RegisterEventHandler'])]
        assert len(new) == 1 and len(handlers) == 1 and new[0].kwargs['respawn'] is False
        i = 0
        argv = graph.argv('record', 'str_driver', 'record', restarts=restart)
        assert f'output:=/bags/run_{restart}' in argv
        assert _launch_graph(new)['record'][4]['output'] == f'/bags/run_{restart}'
    # no restart while the launch shuts down (the recorder exits with the graph)
    assert handlers[0].kwargs['on_exit'](types.SimpleNamespace(returncode=0),
                                         types.SimpleNamespace(is_shutdown=True)) is None
    # a recorder that refuses its configuration still stops the graph
    out = handlers[0].kwargs['on_exit'](types.SimpleNamespace(returncode=2), None)
    assert isinstance(out[0], classes['EmitEvent'])
