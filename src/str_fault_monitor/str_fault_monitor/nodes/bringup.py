"""`bringup`: start the STR graph (driver, estimator, monitor, fault_manager; optionally
record, isolator and live_view).

This machine has no `ros2 launch` (launch_ros is not available as wheels), so bring-up is
a small supervisor: every node runs as its own process from the install tree
(<prefix>/lib/<pkg>/<exe>, found through AMENT_PREFIX_PATH), all with one parameters
file, one namespace, and `backend` / `use_sim_time` passed through (use_sim_time never to
the driver: it is the clock source or runs on wall time). Ctrl-C (or SIGTERM) stops every
node cleanly. On a robot with `ros2 launch`, launch/str_graph.launch.py starts the same
graph (both build it with graph_nodes / node_overrides below).

When a node dies (docs/liveness.md), the others keep running and report it (the monitor
publishes input_stale on str/fault, /diagnostics goes ERROR) and:
  - respawn (default): bringup restarts the dead node after --respawn-delay seconds, as
    launch's respawn=True / respawn_delay do (a restarted recorder writes <bag>_<n>);
  - --no-respawn: bringup says that it will NOT restart it, keeps the rest running, and
    exits 1 when it is stopped;
  - a node that exits with code 2 refused its configuration (a missing file, a bad
    parameter) and would fail the same way again: bringup stops the graph (exit 1);
  - the driver exiting 0 has finished its run: bringup stops the graph (exit 0).

The estimator, monitor, isolator and fault_manager are managed (lifecycle) nodes
(str_driver.managed): each takes itself to its start_state when it starts, active by
default, so the graph comes up judging and recording (and a respawned node comes back so)
with nobody driving transitions; --start-state inactive | unconfigured starts them
configured-but-paused or unconfigured, for a lifecycle manager (`ros2 lifecycle set
/monitor activate`, the change_state services) to bring up.

    bringup --params config/graph.yaml --namespace /str_a --backend sim --fault motor
"""

from __future__ import annotations

import argparse
import os
import pathlib
import signal
import subprocess
import sys
import time

NODES = (  # (name, package, executable)
    ('driver', 'str_driver', 'driver'),
    ('estimator', 'str_dl_estimator', 'estimator'),
    ('monitor', 'str_fault_monitor', 'monitor'),
)
RECORD = ('record', 'str_driver', 'record')
ISOLATOR = ('isolator', 'str_fault_monitor', 'isolator')
LIVE_VIEW = ('live_view', 'str_fault_monitor', 'live_view')
FAULT_MANAGER = ('fault_manager', 'str_fault_monitor', 'fault_manager')
EXIT_CONFIG = 2          # a node that refused its parameters (rosutil.run_node): no respawn
# the managed (lifecycle) nodes: they take the start_state parameter (str_driver.managed)
MANAGED = frozenset({'estimator', 'monitor', 'isolator', 'fault_manager'})
START_STATES = ('active', 'inactive', 'unconfigured')     # str_driver.managed.START_STATES
RESPAWN_DELAY = 1.0      # s, default --respawn-delay (launch: respawn_delay)


def graph_nodes(*, record: bool, no_driver: bool, isolator: bool = False,
                live_view: bool = False, fault_manager: bool = True
                ) -> list[tuple[str, str, str]]:
    """(name, package, executable) of the nodes of one robot's graph, recorder first;
    the fault manager (records, history, black box) is on unless switched off."""
    nodes = [n for n in NODES if not (no_driver and n[0] == 'driver')]
    if record:
        nodes.insert(0, RECORD)
    if isolator:
        nodes.append(ISOLATOR)
    if fault_manager:
        nodes.append(FAULT_MANAGER)
    if live_view:
        nodes.append(LIVE_VIEW)
    return nodes


def parse_param(item: str) -> tuple[str, str, str]:
    """'NODE:NAME:=VALUE' -> (node, name, value text); ValueError naming the item."""
    node, _, rest = item.partition(':')
    name, sep, value = rest.partition(':=')
    if not node or not name or not sep:
        raise ValueError(f'--param {item!r}: expected NODE:NAME:=VALUE')
    return node, name, value


# BLAS threads of every node (docs/scale.md): one per node unless the user set them.
# The thread count of OpenBLAS / OpenMP / MKL is fixed when numpy is imported, so it is
# an environment variable of the node's process, not a ROS parameter.
BLAS_THREAD_VARS = ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS')


def blas_env(environ=None) -> dict[str, str]:
    """The BLAS variables to give a node: '1' for each one the user has not set."""
    env = os.environ if environ is None else environ
    return {v: '1' for v in BLAS_THREAD_VARS if not env.get(v)}


def node_overrides(name: str, *, use_sim_time: bool = False, backend: str | None = None,
                   weights: str | None = None, thresholds: str | None = None,
                   record: str | None = None, bank: str | None = None,
                   start_state: str | None = None,
                   fault_db: str | None = None) -> dict:
    """Parameters given on top of the parameters file, for bringup (-p) and the launch file.

    use_sim_time goes to every node but the driver: the driver is the clock source in
    speed-up (publish_clock) or runs on wall time; on sim time it would wait for itself.
    start_state goes to the managed nodes (MANAGED) only; None leaves their default
    (active).
    """
    out: dict = {}
    if start_state and name in MANAGED:
        out['start_state'] = str(start_state)
    if use_sim_time and name != 'driver':
        out['use_sim_time'] = True
    if name == 'driver' and backend:
        out['backend'] = backend
    if name == 'estimator' and weights:
        out['weights'] = str(weights)
    if name in ('monitor', 'isolator') and thresholds:
        out['thresholds'] = str(thresholds)
    if name == 'isolator' and bank:
        out['bank'] = str(bank)
    if name == 'record' and record:
        out['output'] = str(record)
    if name == 'fault_manager' and fault_db:
        out['database'] = str(fault_db)
    return out


DDS_PROFILE_VARS = ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE')


def dds_profile_env(environ=None) -> dict:
    """What every node's environment gets on top of the caller's: under
    ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, and when the caller set no Fast DDS profile of
    its own, the loopback-only profile shipped in share/str_driver/config (receive sockets
    on 127.0.0.1; docs/hardening.md) -- as scripts/env.sh does, for robots without it."""
    env = os.environ if environ is None else environ
    if env.get('ROS_AUTOMATIC_DISCOVERY_RANGE') != 'LOCALHOST' or \
            any(env.get(v) for v in DDS_PROFILE_VARS):
        return {}
    for prefix in env.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        path = os.path.join(prefix, 'share', 'str_driver', 'config', 'fastdds_localhost.xml')
        if prefix and os.path.isfile(path):
            return {v: path for v in DDS_PROFILE_VARS}
    return {}


def exit_policy(name: str, returncode: int) -> str:
    """What a node's exit means, for bringup and the launch file alike:
    'finished' (the driver ended its run: stop the graph), 'refused' (exit code 2, a
    configuration error that a restart would repeat: stop the graph) or 'died' (restart
    it, or with respawn off leave it dead while the rest runs on)."""
    if name == 'driver' and returncode == 0:
        return 'finished'
    if returncode == EXIT_CONFIG:
        return 'refused'
    return 'died'


def _param_text(v) -> str:
    return ('true' if v else 'false') if isinstance(v, bool) else str(v)


def find_executable(pkg: str, exe: str) -> pathlib.Path:
    for prefix in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        if prefix:
            cand = pathlib.Path(prefix) / 'lib' / pkg / exe
            if cand.is_file() and os.access(cand, os.X_OK):
                return cand
    raise FileNotFoundError(f'executable {exe} of package {pkg} not found in '
                            'AMENT_PREFIX_PATH: build the workspace and source its setup')


def default_params_file() -> str:
    for prefix in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        cand = pathlib.Path(prefix) / 'share' / 'str_fault_monitor' / 'config' / 'graph.yaml'
        if cand.is_file():
            return str(cand)
    return ''


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog='bringup', description=__doc__.split('\n\n')[0])
    p.add_argument('--params', default=default_params_file(),
                   help='one ROS parameters YAML for all nodes (default: the shipped '
                        'share/str_fault_monitor/config/graph.yaml)')
    p.add_argument('--namespace', default='', help='namespace of this robot, e.g. /str_a')
    p.add_argument('--backend', choices=('sim', 'firmata'), default=None,
                   help='driver backend (overrides the parameters file)')
    p.add_argument('--use-sim-time', action='store_true',
                   help='all nodes follow /clock (replayed bags, or the driver in speed-up)')
    p.add_argument('--weights', default=None, help='estimator weights .npz (overrides)')
    p.add_argument('--thresholds', default=None, help='monitor thresholds YAML (overrides)')
    p.add_argument('--record', default=None, metavar='BAG',
                   help='also record the graph to this bag folder')
    p.add_argument('--no-driver', action='store_true',
                   help='start estimator and monitor only (e.g. to consume a replayed bag)')
    p.add_argument('--isolator', default=None, metavar='BANK.json',
                   help='also start the isolator with this mode bank (train --mode ... --bank)')
    p.add_argument('--live-view', action='store_true',
                   help='also start live_view (Foxglove WebSocket, docs/live_view.md)')
    p.add_argument('--start-state', choices=START_STATES, default=None,
                   help='lifecycle state the estimator, monitor, isolator and fault manager '
                        'take at start '
                        '(default: active, judging at once; inactive / unconfigured: for a '
                        'lifecycle manager to activate them)')
    p.add_argument('--fault-db', default=None, metavar='FILE',
                   help="the fault manager's SQLite database (default: its parameter, "
                        '$ROS_HOME/str_faults.sqlite; docs/fault_management.md)')
    p.add_argument('--no-fault-manager', dest='fault_manager', action='store_false',
                   help='do not start the fault manager')
    p.add_argument('-p', '--param', action='append', default=[], metavar='NODE:NAME:=VALUE',
                   help='extra parameter for one node, e.g. driver:fault:=motor (repeatable)')
    p.add_argument('--no-respawn', dest='respawn', action='store_false',
                   help='do not restart a node that dies: say so, keep the rest running '
                        '(they report the dead one), exit 1 when stopped')
    p.add_argument('--respawn-delay', type=float, default=RESPAWN_DELAY, metavar='S',
                   help=f'seconds before a dead node is restarted (default {RESPAWN_DELAY:g})')
    return p


def _die_with_parent():
    """Linux: the node is killed if bringup itself dies abnormally (e.g. by SIGKILL; a normal
    stop goes through Graph.stop and SIGINT), so no node is left running on its own. SIGKILL,
    not SIGTERM: this is the emergency path, and it must not depend on the node's handlers
    (a recorder then loses at most its last flush period, as after any kill)."""
    try:
        import ctypes
        ctypes.CDLL('libc.so.6', use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


class Graph:
    """The supervised processes of one robot's graph."""

    def __init__(self, args):
        self.args = args
        self.procs: dict[str, subprocess.Popen] = {}
        self.specs: dict[str, tuple[str, str, str]] = {}
        self.restart_at: dict[str, float] = {}      # dead nodes waiting for their respawn
        self.respawns: dict[str, int] = {}
        self.dead: set[str] = set()                 # died and not restarted (--no-respawn)

    def argv(self, name, pkg, exe, restarts: int = 0) -> list[str]:
        a = self.args
        argv = [str(find_executable(pkg, exe)), '--ros-args']
        if a.namespace:
            argv += ['-r', f'__ns:={a.namespace}']
        if a.params:
            argv += ['--params-file', a.params]
        record = a.record if not (a.record and restarts) else f'{a.record}_{restarts}'
        for key, value in node_overrides(name, use_sim_time=a.use_sim_time, backend=a.backend,
                                         weights=a.weights, thresholds=a.thresholds,
                                         record=record, bank=a.isolator,
                                         start_state=a.start_state,
                                         fault_db=a.fault_db).items():
            argv += ['-p', f'{key}:={_param_text(value)}']
        for item in a.param:
            node, key, value = parse_param(item)
            if node == name:
                argv += ['-p', f'{key}:={value}']
        return argv

    def start(self):
        nodes = graph_nodes(record=bool(self.args.record), no_driver=self.args.no_driver,
                            isolator=bool(self.args.isolator), live_view=self.args.live_view,
                            fault_manager=self.args.fault_manager)
        # consumers first, so they are subscribed when the driver starts sampling
        for spec in sorted(nodes, key=lambda n: n[0] == 'driver'):
            self._spawn(spec)

    def _spawn(self, spec):
        name, pkg, exe = spec
        self.specs[name] = spec
        restarts = self.respawns.get(name, 0)
        # own process group: a terminal's Ctrl-C reaches bringup only, which then stops
        # each node once, in order (driver first, recorder last)
        self.procs[name] = subprocess.Popen(self.argv(name, pkg, exe, restarts),
                                            start_new_session=True,
                                            env={**os.environ, **blas_env(),
                                                 **dds_profile_env()},
                                            preexec_fn=_die_with_parent)
        again = f' again (respawn {restarts})' if restarts else ''
        print(f'[bringup] started {name}{again} (pid {self.procs[name].pid})', flush=True)

    def supervise(self) -> int:
        """Wait until the driver finishes, a node refuses its configuration, or we are told
        to stop; restart (or, with --no-respawn, leave dead) any other node that dies."""
        a = self.args
        while True:
            now = time.monotonic()
            for name, due in list(self.restart_at.items()):
                if now >= due:
                    del self.restart_at[name]
                    self._spawn(self.specs[name])
            for name, p in self.procs.items():
                if name in self.restart_at or name in self.dead:
                    continue
                rc = p.poll()
                if rc is None:
                    continue
                policy = exit_policy(name, rc)
                if policy == 'finished':
                    print('[bringup] driver finished its run; stopping the graph', flush=True)
                    return 1 if self.dead else 0
                how = (f'was killed by signal {signal.Signals(-rc).name}' if rc < 0
                       else f'died with exit code {rc}')
                if policy == 'refused':
                    print(f'[bringup] ERROR: node {name} {how} (it refused its '
                          'configuration and would fail again); stopping the graph',
                          file=sys.stderr, flush=True)
                    return 1
                if a.respawn:
                    self.respawns[name] = self.respawns.get(name, 0) + 1
                    self.restart_at[name] = now + a.respawn_delay
                    print(f'[bringup] ERROR: node {name} {how}; the rest of the graph keeps '
                          f'running; restarting {name} in {a.respawn_delay:g} s (respawn '
                          f'{self.respawns[name]})', file=sys.stderr, flush=True)
                else:
                    self.dead.add(name)
                    print(f'[bringup] ERROR: node {name} {how}; NOT restarting it '
                          '(--no-respawn); the rest of the graph keeps running and reports '
                          'it; Ctrl-C to stop', file=sys.stderr, flush=True)
                    if len(self.dead) == len(self.procs):
                        print('[bringup] every node is dead; stopping', file=sys.stderr,
                              flush=True)
                        return 1
            time.sleep(0.1)

    def stop(self, grace: float = 10.0):
        """Driver first (no new samples), then estimator and monitor together (so neither
        outlives the other long enough to report it as a dead input), the recorder last."""
        self.restart_at.clear()
        stages = [[n for n in self.procs if n == 'driver'],
                  [n for n in self.procs if n not in ('driver', 'record')],
                  [n for n in self.procs if n == 'record']]
        for names in stages:
            running = [n for n in names if self.procs[n].poll() is None]
            for name in running:
                self.procs[name].send_signal(signal.SIGINT)
            end = time.monotonic() + grace
            for name in running:
                p = self.procs[name]
                try:
                    p.wait(max(0.0, end - time.monotonic()))
                except subprocess.TimeoutExpired:
                    print(f'[bringup] {name} did not stop in {grace}s; killing it',
                          file=sys.stderr, flush=True)
                    p.kill()
                    p.wait(5)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if not (args.respawn_delay >= 0):
        print(f'bringup: error: --respawn-delay {args.respawn_delay:g}: expected >= 0 s',
              file=sys.stderr)
        return 2
    if args.params and not os.path.isfile(args.params):
        print(f'bringup: error: parameters file {args.params} does not exist', file=sys.stderr)
        return 2
    graph = Graph(args)
    stopping = {'flag': False}

    def _on_signal(signum, frame):
        stopping['flag'] = True
        raise KeyboardInterrupt

    # SIGINT too, explicitly: a shell that starts a job in the background hands it SIGINT
    # ignored, and an ignored signal stays ignored across exec (the nodes would inherit it)
    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)
    code = 0
    try:
        graph.start()
        code = graph.supervise()
    except KeyboardInterrupt:
        print('[bringup] stopping the graph', flush=True)
        code = 1 if graph.dead else 0
    except (FileNotFoundError, ValueError) as exc:
        print(f'bringup: error: {exc}', file=sys.stderr)
        code = 2
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        graph.stop()
    return code


if __name__ == '__main__':
    sys.exit(main())
