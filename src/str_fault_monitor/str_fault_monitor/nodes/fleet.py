"""``fleet``: the estimator and the monitor of N robots in ONE process (a monitoring host).

    fleet --robots N --weights W.npz --thresholds T.yaml [--prefix robot_]
          [--namespaces /a,/b,...] [--params-file graph.yaml] [--pipeline direct|dds]
          [--processes K] [--executor events|single]
          [--start-state active|inactive|unconfigured] [--ros-args ...]

``--namespaces /`` runs one robot in the root namespace: the topics of the separate
``estimator`` and ``monitor`` executables, in one process (what keeps a 100 Hz robot
within a quarter of a core, ``bench/bench_keepup.py``).

Robot i gets the namespace ``/<prefix><i>`` (``robot_00``, ``robot_01``, ...; or the
names given by ``--namespaces``); in it run one :class:`str_dl_estimator.estimator_node.
EstimatorNode` and one :class:`.monitor_node.MonitorNode` -- the same classes as the
``estimator`` and ``monitor`` executables, built with ``namespace=`` and the weights /
thresholds as parameter overrides -- so robot i reads ``/<ns>/str/state`` and publishes
its estimates, norm error, statistics and fault events under ``/<ns>/`` only
(``/diagnostics`` is global, each status names its robot in ``hardware_id``).  All
nodes share one executor and one DDS participant; the executor is rclpy's
``EventsExecutor`` (``rclpy.experimental``) unless ``--executor single``: the classic
executor rebuilds its wait set over every node's entities for each callback, a cost that
grows with every robot added (docs/scale.md).

``--pipeline direct`` (the default): the estimator node calls its monitor's
``on_estimate`` with each StateEstimate right after publishing it, and tells it of every
str/state arrival (the monitor's who-is-silent watch), in the same callback: no
str/estimate subscription, no second str/state subscription, no DDS hop between them.
Everything published is unchanged (str/estimate, str/norm_error, str/statistics,
str/fault, /diagnostics: same topics, types, QoS and contents); the monitor's
rejection of bad estimates and its liveness (input_stale) run as they do over DDS.  The
two liveness checks and the two 1 Hz diagnostics timers of each robot are one steady
timer for the host (:class:`SharedTimers`; the diagnostics spread over the second).
``--pipeline dds``: the monitor subscribes to str/estimate like the separate executables,
each node with its own timers (for comparison).

``--processes K`` starts K child hosts (``python -m str_fault_monitor.nodes.fleet
--namespaces <share>``), each one DDS participant and one executor thread with a share
of the robots, so the callbacks can use K cores; SIGINT / SIGTERM are forwarded and the
exit code is the worst of theirs.

One robot's bad input never stops the others: the nodes reject bad samples themselves
(NaN, out of bounds, gaps -> restart), and an exception escaping any callback is logged
as one line and the host keeps spinning.  The same weights are loaded once per robot but
the estimator's dense lookup is shared (one copy in memory).

Both are managed (lifecycle) nodes (str_driver.managed): the host takes each to
``--start-state`` (default active: judging at once) right after building it, as their own
executables do; from there each robot's ``/<ns>/estimator`` and ``/<ns>/monitor`` answer
the lifecycle services (change_state, get_state) on their own, so one robot can be paused
(deactivate) while the others run on.

A parameters file (``--params-file``) applies to every robot's nodes when keyed
``/**/estimator:`` / ``/**/monitor:`` (or ``/**:``).  Exit 2 on bad arguments or a node
that refuses its configuration (one line), 0 on Ctrl-C.
"""

from __future__ import annotations

import argparse
import gc
import sys

PROG = "fleet"
MAX_ROBOTS = 1000
MAX_PROCESSES = 16


def robot_namespaces(robots: int, prefix: str = "robot_", names: str | None = None):
    """['/robot_00', ...] (zero-padded to the width of robots - 1) or the given names;
    ``/`` alone is the root namespace: one robot on the plain topics (str/state, ...), the
    graph of the separate executables in one process."""
    if names is not None and names.strip() == "/":
        return ["/"]
    if names:
        out = ["/" + n.strip().strip("/") for n in names.split(",") if n.strip().strip("/")]
        if len(set(out)) != len(out):
            raise ValueError(f"--namespaces: duplicate names in {names!r}")
        return out
    if not 1 <= robots <= MAX_ROBOTS:
        raise ValueError(f"--robots must be in 1..{MAX_ROBOTS}, got {robots}")
    width = max(2, len(str(robots - 1)))
    p = prefix.strip("/")
    if not p or not all(c.isalnum() or c == "_" for c in p) or p[0].isdigit():
        raise ValueError(f"--prefix {prefix!r}: letters, digits and _ only, not starting "
                         f"with a digit")
    return [f"/{p}{i:0{width}d}" for i in range(robots)]


class SharedTimers:
    """One steady timer for every node of the host instead of two per node (direct mode).

    Each node has a liveness check (``check_input``, every ``check_timer`` period: 0.05 s
    by default) and 1 Hz diagnostics (``publish_diagnostics``).  Per node that is 21
    wake-ups a second, 2,100 for 50 robots (100 nodes), each a wake-up of the idle host.
    Here one timer ticks at the shortest check period, calls every node's
    ``check_input`` and the ``publish_diagnostics`` of the nodes in this tick's slot:
    node i publishes in slot i mod S, S = round(diagnostics period / tick), so each node
    still publishes once a second and the publications are spread over the second (no
    burst of 100 at once).  An exception of one node is logged and the others go on.
    """

    def __init__(self, nodes, log):
        self.nodes = list(nodes)
        self.log = log
        self.errors = 0
        periods = [n.check_timer.timer_period_ns for n in self.nodes]
        self.tick_ns = min(periods)
        diag_ns = min(n.diag_timer.timer_period_ns for n in self.nodes)
        self.slots = max(1, round(diag_ns / self.tick_ns))
        self.k = 0
        for n in self.nodes:
            n.destroy_timer(n.check_timer)
            n.destroy_timer(n.diag_timer)
            n.check_timer = n.diag_timer = None

    def start(self, owner, clock):
        self.timer = owner.create_timer(self.tick_ns * 1e-9, self.tick, clock=clock)
        return self

    def _call(self, fn):
        try:
            fn()
        except Exception as exc:  # noqa: BLE001 - one robot must not stop the others
            self.errors += 1
            self.log.error(f"fleet: {getattr(fn, '__qualname__', fn)} raised "
                           f"{type(exc).__name__}: {' '.join(str(exc).split())[:300]} "
                           f"(error {self.errors}); the other robots continue")

    def tick(self):
        slot = self.k % self.slots
        self.k += 1
        for i, n in enumerate(self.nodes):
            self._call(n.check_input)
            if i % self.slots == slot:
                self._call(n.publish_diagnostics)


def shares(namespaces, k: int):
    """The namespaces split into k contiguous shares of sizes differing by at most one
    (fewer shares when there are fewer robots)."""
    k = max(1, min(k, len(namespaces)))
    q, r = divmod(len(namespaces), k)
    out, a = [], 0
    for i in range(k):
        b = a + q + (1 if i < r else 0)
        out.append(namespaces[a:b])
        a = b
    return out


def _die_with_parent():
    """In a child host, before exec: SIGTERM when the parent dies (Linux prctl)."""
    import ctypes
    import signal
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def run_processes(args, namespaces, ros) -> int:
    """--processes K: one child host per share of the robots; Ctrl-C / SIGTERM are
    forwarded; exit code the worst of the children's (2 if any refused its arguments)."""
    import signal
    import subprocess

    base = [sys.executable, "-m", "str_fault_monitor.nodes.fleet", "--weights", args.weights,
            "--thresholds", args.thresholds, "--pipeline", args.pipeline,
            "--executor", args.executor, "--start-state", args.start_state]
    if args.params_file:
        base += ["--params-file", args.params_file]
    children = []

    def forward(signum, _frame):
        for c in children:
            if c.poll() is None:
                c.send_signal(signum)

    old = {sig: signal.signal(sig, forward) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        for share in shares(namespaces, args.processes):
            names = ",".join(ns.strip("/") for ns in share)
            # a session of their own: a Ctrl-C of the terminal's process group reaches
            # them once, forwarded by this process; they die with it (SIGTERM) if it is
            # killed outright
            children.append(subprocess.Popen(base + ["--namespaces", names] + list(ros),
                                             start_new_session=True,
                                             preexec_fn=_die_with_parent))
        codes = []
        for c in children:
            while True:
                try:
                    codes.append(c.wait())
                    break
                except KeyboardInterrupt:      # a second Ctrl-C: keep waiting
                    forward(signal.SIGINT, None)
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)
        for c in children:
            if c.poll() is None:
                c.kill()
                c.wait()
    # a child stopped by the forwarded SIGINT exits 0; by a signal it did not handle < 0
    return 2 if 2 in codes else max((abs(c) for c in codes), default=0)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=(
        "Estimator and monitor of N namespaced robots in one process."))
    p.add_argument("--robots", type=int, default=1, help="number of robots (default 1)")
    p.add_argument("--prefix", default="robot_", help="namespace prefix (default robot_)")
    p.add_argument("--namespaces", default=None,
                   help="comma-separated namespaces instead of --robots/--prefix")
    p.add_argument("--weights", required=True, help="averaged weights .npz (every robot)")
    p.add_argument("--thresholds", required=True, help="thresholds YAML (every robot)")
    p.add_argument("--params-file", default=None, help="ROS parameters YAML for the nodes")
    p.add_argument("--pipeline", choices=("direct", "dds"), default="direct",
                   help="direct (default): each robot's estimator hands its StateEstimate "
                        "(and the str/state arrivals) to the monitor in the same callback, "
                        "no DDS hop between them; str/estimate is still published. dds: the "
                        "monitor subscribes to str/estimate (and str/state) like the "
                        "separate executables")
    p.add_argument("--processes", type=int, default=1,
                   help="split the robots over this many host processes (1..16, default 1): "
                        "this one starts K children (`fleet --namespaces <share>`, same "
                        "other arguments), forwards SIGINT / SIGTERM to them and exits with "
                        "the worst of their codes; each child is one DDS participant and one "
                        "executor thread, so the robots' callbacks can run on K cores")
    p.add_argument("--executor", choices=("events", "single"), default="events",
                   help="rclpy executor: events (rclpy.experimental.EventsExecutor, cost "
                        "per callback independent of the number of nodes; default) or "
                        "single (SingleThreadedExecutor, rebuilds its wait set over every "
                        "node's entities for each callback)")
    p.add_argument("--start-state", choices=("active", "inactive", "unconfigured"),
                   default="active",
                   help="lifecycle state every estimator and monitor takes at start "
                        "(default active; inactive / unconfigured: for a lifecycle manager "
                        "to bring them up through their change_state services)")
    return p


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if "--ros-args" in argv:
        i = argv.index("--ros-args")
        own, ros = argv[:i], argv[i:]
    else:
        own, ros = argv, []
    args = build_parser().parse_args(own)
    try:
        namespaces = robot_namespaces(args.robots, args.prefix, args.namespaces)
    except ValueError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    if namespaces == ["/"] and args.processes != 1:
        print(f"{PROG}: error: --namespaces / is one robot in the root namespace: it runs "
              f"in one process (--processes 1), got --processes {args.processes}",
              file=sys.stderr)
        return 2
    if not 1 <= args.processes <= MAX_PROCESSES:
        print(f"{PROG}: error: --processes must be in 1..{MAX_PROCESSES}, got "
              f"{args.processes}", file=sys.stderr)
        return 2
    from str_driver.rosutil import RosArgsError, check_ros_args
    try:                    # every process would refuse them: one line here instead
        check_ros_args([PROG] + (ros or ["--ros-args"]) +
                       (["--params-file", args.params_file] if args.params_file else []))
    except RosArgsError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    if args.processes > 1:
        return run_processes(args, namespaces, ros)
    if args.params_file:
        ros = (ros or ["--ros-args"]) + ["--params-file", args.params_file]

    import rclpy
    from rclpy.exceptions import ParameterException
    from rclpy.executors import ExternalShutdownException
    from rclpy.parameter import Parameter

    from str_dl_estimator.estimator_node import EstimatorNode
    from str_driver.rosutil import ParameterError, make_executor
    from .monitor_node import MonitorNode

    rclpy.init(args=["fleet"] + ros)
    nodes, code = [], 0
    executor = make_executor(args.executor)     # events: the classic one without it
    try:
        for ns in namespaces:
            # the root namespace keeps the nodes' own hardware_id (as the executables do)
            hw = [] if ns == "/" else [Parameter("hardware_id", value=ns.strip("/"))]
            start = Parameter("start_state", value=args.start_state)
            direct = args.pipeline == "direct"
            est = EstimatorNode(namespace=ns, parameter_overrides=[
                Parameter("weights", value=args.weights), *hw, start])
            nodes.append(est)
            mon = MonitorNode(direct=direct, namespace=ns, parameter_overrides=[
                Parameter("thresholds", value=args.thresholds), *hw, start])
            nodes.append(mon)
            if direct:
                est.state_hook, est.estimate_hook = mon.state_arrived, mon.on_estimate
            # to start_state, as their executables' run_node does (a bad file: exit 2)
            est.start_lifecycle()
            mon.start_lifecycle()
        log = nodes[0].get_logger()
        if args.pipeline == "direct":
            from str_driver.rosutil import steady_clock
            SharedTimers(nodes, log).start(nodes[0], steady_clock())
        for n in nodes:
            executor.add_node(n)
        # the start-up objects (nodes, weights, thresholds) are never garbage: frozen out
        # of the cyclic collector's reach, a full collection in the sample path does not
        # walk them
        gc.collect()
        gc.freeze()
        log.info(f"fleet: {len(namespaces)} robot(s): {', '.join(namespaces[:5])}"
                 f"{' ...' if len(namespaces) > 5 else ''}")
        errors = 0
        while rclpy.ok():
            try:
                executor.spin_once(timeout_sec=0.5)
            except (KeyboardInterrupt, ExternalShutdownException):
                break
            except SystemExit:
                raise
            except Exception as exc:  # noqa: BLE001 - one robot must not stop the others
                errors += 1
                log.error(f"fleet: a callback raised {type(exc).__name__}: "
                          f"{' '.join(str(exc).split())[:300]} (error {errors}); the other "
                          f"robots continue")
    except KeyboardInterrupt:
        pass
    except (ParameterError, ParameterException, ValueError, FileNotFoundError) as exc:
        print(f"{PROG}: error: {' '.join(str(exc).split())}", file=sys.stderr, flush=True)
        code = 2
    finally:
        for n in nodes:
            closer = getattr(n, "close", None)
            if closer:
                closer()
            executor.remove_node(n)
            n.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
