"""`bringup`: start the STR graph (driver, estimator, monitor and optionally record).

This machine has no `ros2 launch` (launch_ros is not available as wheels), so bring-up is
a small supervisor: every node runs as its own process from the install tree
(<prefix>/lib/<pkg>/<exe>, found through AMENT_PREFIX_PATH), all with one parameters
file, one namespace, and `backend` / `use_sim_time` passed through. Ctrl-C (or SIGTERM)
stops every node cleanly; a node that dies is reported and the graph is stopped with a
non-zero exit code. On a robot with `ros2 launch`, launch/str_graph.launch.py starts the
same graph.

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
    p.add_argument('-p', '--param', action='append', default=[], metavar='NODE:NAME:=VALUE',
                   help='extra parameter for one node, e.g. driver:fault:=motor (repeatable)')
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

    def argv(self, name, pkg, exe) -> list[str]:
        a = self.args
        argv = [str(find_executable(pkg, exe)), '--ros-args']
        if a.namespace:
            argv += ['-r', f'__ns:={a.namespace}']
        if a.params:
            argv += ['--params-file', a.params]
        if a.use_sim_time and name != 'driver':
            # the driver is the clock source in speed-up (publish_clock) or runs on wall time
            argv += ['-p', 'use_sim_time:=true']
        if name == 'driver' and a.backend:
            argv += ['-p', f'backend:={a.backend}']
        if name == 'estimator' and a.weights:
            argv += ['-p', f'weights:={a.weights}']
        if name == 'monitor' and a.thresholds:
            argv += ['-p', f'thresholds:={a.thresholds}']
        if name == 'record' and a.record:
            argv += ['-p', f'output:={a.record}']
        for item in a.param:
            node, _, rest = item.partition(':')
            if not rest or ':=' not in rest:
                raise ValueError(f'--param {item!r}: expected NODE:NAME:=VALUE')
            if node == name:
                argv += ['-p', rest]
        return argv

    def start(self):
        nodes = [n for n in NODES if not (self.args.no_driver and n[0] == 'driver')]
        if self.args.record:
            nodes.insert(0, RECORD)
        # consumers first, so they are subscribed when the driver starts sampling
        for name, pkg, exe in sorted(nodes, key=lambda n: n[0] == 'driver'):
            # own process group: a terminal's Ctrl-C reaches bringup only, which then stops
            # each node once, in order (driver first, recorder last)
            self.procs[name] = subprocess.Popen(self.argv(name, pkg, exe),
                                                start_new_session=True,
                                                preexec_fn=_die_with_parent)
            print(f'[bringup] started {name} (pid {self.procs[name].pid})', flush=True)

    def supervise(self) -> int:
        """Wait until the driver finishes, a node dies, or we are told to stop."""
        while True:
            for name, p in self.procs.items():
                rc = p.poll()
                if rc is None:
                    continue
                if name == 'driver' and rc == 0:
                    print('[bringup] driver finished its run; stopping the graph', flush=True)
                    return 0
                print(f'[bringup] ERROR: node {name} died with exit code {rc}; '
                      'stopping the graph', file=sys.stderr, flush=True)
                return 1 if rc >= 0 else 128 - rc
            time.sleep(0.1)

    def stop(self, grace: float = 10.0):
        # driver first (no new samples), then the consumers, the recorder last
        order = sorted(self.procs, key=lambda n: {'driver': 0, 'record': 2}.get(n, 1))
        for name in order:
            p = self.procs[name]
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(grace)
                except subprocess.TimeoutExpired:
                    print(f'[bringup] {name} did not stop in {grace}s; killing it',
                          file=sys.stderr, flush=True)
                    p.kill()
                    p.wait(5)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.params and not os.path.isfile(args.params):
        print(f'bringup: error: parameters file {args.params} does not exist', file=sys.stderr)
        return 2
    graph = Graph(args)
    stopping = {'flag': False}

    def _on_signal(signum, frame):
        stopping['flag'] = True
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _on_signal)
    code = 0
    try:
        graph.start()
        code = graph.supervise()
    except KeyboardInterrupt:
        print('[bringup] stopping the graph', flush=True)
    except (FileNotFoundError, ValueError) as exc:
        print(f'bringup: error: {exc}', file=sys.stderr)
        code = 2
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        graph.stop()
    return code


if __name__ == '__main__':
    sys.exit(main())
