"""Small shared ROS glue for the STR nodes: QoS of the graph, parameter declaration, main().

Every node of the project uses these so that QoS, parameter descriptors and shutdown
behave the same everywhere.
"""

from __future__ import annotations

import copy
import importlib
import os
import pathlib
import re
import signal
import sys
from typing import Any, Callable

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.exceptions import InvalidParameterTypeException, ParameterException
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile,
                       ReliabilityPolicy)

# str/state, str/estimate, str/norm_error: a recursive estimator consumes them sample by
# sample, so they are RELIABLE with a deep queue (no silent drops under a short stall).
QOS_STREAM = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                        reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)
# str/fault, str/fault_injection: latched events; a late subscriber still gets the last ones.
QOS_EVENTS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                        reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.TRANSIENT_LOCAL)
# str/fault_isolation: latched, the newest only (a late subscriber gets the final decision).
QOS_LATCHED_LAST = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                              reliability=ReliabilityPolicy.RELIABLE,
                              durability=DurabilityPolicy.TRANSIENT_LOCAL)
# str/fault: QOS_EVENTS plus a liveliness lease. Fast DDS asserts an AUTOMATIC writer while
# its process runs (quiet or not); when the process dies, a subscriber that REQUESTS
# AUTOMATIC with a lease of FAULT_LEASE_S gets its liveliness-changed callback
# (alive_count 0) within that lease. Fast DDS times the lease on the reader with the
# reader's requested lease (a reader requesting the default, infinite lease is never told),
# and a requested lease shorter than the offered one does not match, so subscribers use
# exactly QOS_FAULT (see docs/liveness.md).
# A subscriber with the plain QOS_EVENTS (default liveliness) still matches and gets the
# events, only no liveliness callback.
FAULT_LEASE_S = 1.0
QOS_FAULT = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                       reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.TRANSIENT_LOCAL,
                       liveliness=LivelinessPolicy.AUTOMATIC,
                       liveliness_lease_duration=Duration(seconds=FAULT_LEASE_S))
# str/state watched only for liveness (the monitor tells a silent driver from a silent
# estimator): the newest sample is enough, and a slow reader must never slow the driver.
QOS_LIVENESS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                          reliability=ReliabilityPolicy.BEST_EFFORT,
                          durability=DurabilityPolicy.VOLATILE)
QOS_DIAGNOSTICS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
QOS_CLOCK = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)

# diagnostic_updater task names: statuses are '<node>: <task>' (status_name)
TASK_DRIVER = 'Trunk driver'
TASK_ESTIMATOR = 'Dynamic estimator'
TASK_MONITOR = 'Fault monitor'
# default liveness contract (docs/liveness.md): stale after 7 periods (0.84 s at Ts = 0.12 s)
STALE_PERIODS = 7
STARTUP_GRACE_S = 10.0

READ_ONLY_NOTE = ' (start-up only: restart the node to change it)'


def declare(node, name: str, default: Any, description: str, *,
            min_value: float | int | None = None, max_value: float | int | None = None,
            step: float | int | None = None, read_only: bool = False,
            choices: tuple | None = None, allow_empty: bool = False) -> Any:
    """Declare a parameter with a descriptor (description, range) and return its value.

    read_only=True: a start-up-only parameter; rclpy then refuses run-time changes with
    the reason 'Trying to set a read-only parameter: <name>.'. With --help (run_node) the
    declaration is also listed in the help text.  A list parameter given as an empty list
    (``topics:=[]``: rclpy then has no value and no element type) -> ParameterError, or []
    when ``allow_empty``.
    """
    if read_only and not description.endswith(READ_ONLY_NOTE):
        description += READ_ONLY_NOTE
    desc = ParameterDescriptor(description=description, read_only=read_only)
    if choices:
        desc.additional_constraints = 'one of: ' + ', '.join(map(str, choices))
    if min_value is not None or max_value is not None:
        if isinstance(default, bool):
            pass
        elif isinstance(default, int):
            desc.integer_range = [IntegerRange(
                from_value=int(min_value if min_value is not None else -(2 ** 31)),
                to_value=int(max_value if max_value is not None else 2 ** 31 - 1),
                step=int(step or 0))]
        elif isinstance(default, float):
            desc.floating_point_range = [FloatingPointRange(
                from_value=float(min_value if min_value is not None else -1e300),
                to_value=float(max_value if max_value is not None else 1e300),
                step=float(step or 0.0))]
    value = node.declare_parameter(name, default, desc).value
    if _HELP.active:
        _HELP.params.append((name, default, value, desc))
    if isinstance(default, (list, tuple)) and (value is None or len(value) == 0):
        if allow_empty:
            return []
        raise ParameterError(f'parameter {name!r} is an empty list: expected at least one '
                             f'value (default {list(default)})')
    if choices and value not in choices:
        raise ParameterError(f'parameter {name!r} = {value!r}: expected one of {list(choices)}')
    return value


class ParameterError(ValueError):
    """An invalid parameter value; the node refuses to start with this message."""


def refuse_changes_of(node, names: set[str]) -> None:
    """Make already declared start-up-only parameters read-only (prefer declare(read_only=True)).

    Sets read_only=True in their descriptors, so rclpy refuses a run-time change with
    'Trying to set a read-only parameter: <name>.' and `ros2 param describe` shows it.
    """
    for name in sorted(names):
        desc = copy.deepcopy(node.describe_parameter(name))  # not rclpy's stored object
        if desc.read_only:
            continue
        desc.read_only = True
        if not desc.description.endswith(READ_ONLY_NOTE):
            desc.description += READ_ONLY_NOTE
        node.set_descriptor(name, desc)
        if _HELP.active:
            for i, (n, default, value, _) in enumerate(_HELP.params):
                if n == name:
                    _HELP.params[i] = (n, default, value, desc)


def declare_number(node, name: str, default, description: str, **kw):
    """declare() for a float parameter that also accepts an integer (rate:=10)."""
    try:
        return float(declare(node, name, float(default), description, **kw))
    except InvalidParameterTypeException:
        if kw.get('read_only') and not description.endswith(READ_ONLY_NOTE):
            description += READ_ONLY_NOTE
        desc = ParameterDescriptor(description=description, dynamic_typing=True,
                                   read_only=bool(kw.get('read_only')))
        value = node.declare_parameter(name, float(default), desc).value
        if _HELP.active:
            _HELP.params.append((name, float(default), value, desc))
    except ParameterException as exc:
        raise ParameterError(f'parameter {name!r}: {exc}') from exc
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ParameterError(f'parameter {name!r} = {value!r}: expected a number')
    return float(value)


# The only packages whose message modules are ever imported for a type name read from a
# bag schema or from the DDS graph (a name from outside is never passed to importlib
# unless its package is one of these).
ALLOWED_MSG_PACKAGES = frozenset((
    'str_msgs', 'std_msgs', 'geometry_msgs', 'sensor_msgs', 'diagnostic_msgs',
    'rosgraph_msgs', 'builtin_interfaces', 'std_srvs', 'rcl_interfaces'))
_NAME_RE = re.compile(r'[A-Za-z][A-Za-z0-9_]*\Z')


def import_msg_type(msgtype: str):
    """'pkg/msg/Name' -> the Python message class (rosidl_runtime_py is not available).

    Only packages of ALLOWED_MSG_PACKAGES are imported; any other name -> ValueError
    before anything is imported."""
    parts = str(msgtype).split('/')
    if len(parts) != 3 or parts[1] != 'msg' or not all(_NAME_RE.match(p) for p in parts):
        raise ValueError(f'{msgtype!r} is not a message type name of the form pkg/msg/Name')
    if parts[0] not in ALLOWED_MSG_PACKAGES:
        raise ValueError(f'message package {parts[0]!r} is not one of the known packages '
                         f'({", ".join(sorted(ALLOWED_MSG_PACKAGES))})')
    module = importlib.import_module(f'{parts[0]}.{parts[1]}')
    cls = getattr(module, parts[2], None)
    if cls is None or not isinstance(cls, type):
        raise ValueError(f'{msgtype!r}: no such message in {parts[0]}')
    return cls


def steady_clock() -> Clock:
    """A monotonic clock for watchdog and diagnostics timers: they keep firing under
    use_sim_time when /clock stops (a ROS-time timer would stop with it)."""
    return Clock(clock_type=ClockType.STEADY_TIME)


def declare_hardware_id(node) -> str:
    """The `hardware_id` parameter: the robot this node serves, for /diagnostics.

    Empty (the default) = the node's namespace without the leading slash (str_a for
    /str_a), or 'str' in the root namespace.
    """
    value = declare(node, 'hardware_id', '', 'robot named in /diagnostics hardware_id; empty '
                    '= the namespace (str_a for /str_a), or str in the root namespace')
    return value or node.get_namespace().strip('/') or 'str'


def declare_liveness(node) -> tuple[int, float]:
    """The `stale_periods` and `startup_grace` parameters of a node that watches an input."""
    periods = declare(node, 'stale_periods', STALE_PERIODS, 'input is stale (diagnostics '
                      'ERROR) when no sample arrived for more than this many sample periods '
                      '(steady clock, also under use_sim_time)', min_value=1, max_value=100000)
    grace = declare_number(node, 'startup_grace', STARTUP_GRACE_S, 'seconds after start-up '
                           'before a first sample that has not come is stale',
                           min_value=0.0, max_value=3600.0)
    return periods, grace


def status_name(node, task: str) -> str:
    """diagnostic_updater's '<node>: <task>' with the fully qualified node name (without the
    leading slash), so robots in different namespaces differ: 'str_a/monitor: Fault monitor'."""
    return f'{node.get_fully_qualified_name().lstrip("/")}: {task}'


def publish_status(node, publisher, task: str, hardware_id: str, level: int, message: str,
                   values) -> None:
    """One DiagnosticStatus '<node>: <task>' on /diagnostics; values: (key, value) pairs.

    The stamp is the node clock (sim time under use_sim_time: 0 before the first /clock,
    frozen when /clock stops; the status itself is still published, by a steady timer).
    """
    st = DiagnosticStatus()
    st.name = status_name(node, task)
    st.hardware_id = hardware_id
    st.level = level if isinstance(level, bytes) else bytes([int(level)])
    st.message = message
    st.values = [KeyValue(key=k, value=str(v)) for k, v in values]
    arr = DiagnosticArray()
    arr.header.stamp = node.get_clock().now().to_msg()
    arr.status = [st]
    publisher.publish(arr)


class _Help:
    """--help state: the declarations seen while the node is built with side effects off."""
    active = False
    params: list = []


_HELP = _Help()


class _HelpDone(Exception):
    """Raised in --help mode where a node would start work (its first publisher, timer...)."""


def declared_all(node) -> None:
    """Call after a node's last declare(): with --help, the node is not built any further."""
    if _HELP.active:
        raise _HelpDone()


def _help_requested(args) -> bool:
    from rclpy.utilities import remove_ros_args
    argv = list(sys.argv if args is None else args)
    return any(a in ('-h', '--help') for a in remove_ros_args(argv)[1:])


_TYPE_NAMES = {1: 'bool', 2: 'integer', 3: 'double', 4: 'string', 5: 'byte array',
               6: 'bool array', 7: 'integer array', 8: 'double array', 9: 'string array'}


def _param_help(name, default, value, desc) -> str:
    kind = 'dynamic' if desc.dynamic_typing else _TYPE_NAMES.get(int(desc.type), '?')
    flags = [kind] + (['read-only'] if desc.read_only else [])
    line = f'  {name} ({", ".join(flags)}) default {default!r}'
    if value != default:
        line += f' (this invocation: {value!r})'
    for r in desc.integer_range:
        line += f'; range [{r.from_value}, {r.to_value}]' + (f' step {r.step}' if r.step else '')
    for r in desc.floating_point_range:
        line += f'; range [{r.from_value:g}, {r.to_value:g}]' + (
            f' step {r.step:g}' if r.step else '')
    if desc.additional_constraints:
        line += f'; {desc.additional_constraints}'
    return line + f'\n      {desc.description.removesuffix(READ_ONLY_NOTE)}'


def _show_help(factory, args) -> int:
    """Build the node with every action that starts work disabled; print its parameters.

    declare() records each declaration; the node is stopped at declared_all(), at its first
    publisher / subscription / timer / service / client / action (created after rclpy's own
    Node.__init__), or at a validation error of the defaults, whichever comes first. No
    spin, no callback, no file written by the node.
    """
    from rclpy.node import Node

    _HELP.active, _HELP.params = True, []
    original_init = Node.__init__
    guarded = ('create_publisher', 'create_subscription', 'create_timer', 'create_service',
               'create_client', 'create_guard_condition', 'create_rate')
    originals = {m: getattr(Node, m) for m in guarded}

    def init(self, *a, **kw):
        original_init(self, *a, **kw)
        self._str_help_armed = True

    def guard(method):
        def wrapper(self, *a, **kw):
            if getattr(self, '_str_help_armed', False):
                raise _HelpDone()
            return originals[method](self, *a, **kw)
        return wrapper

    Node.__init__ = init
    for m in guarded:
        setattr(Node, m, guard(m))
    stopped_by = None
    node = None
    module = sys.modules.get(getattr(factory, '__module__', ''), None)
    argv = list(sys.argv if args is None else args)
    prog = pathlib.Path(argv[0]).name if argv else _name(None, factory)
    try:
        rclpy.init(args=args)
        try:
            node = factory()
        except _HelpDone:
            pass
        except (ParameterError, ParameterException, ValueError, FileNotFoundError) as exc:
            stopped_by = exc
    finally:
        Node.__init__ = original_init
        for m, f in originals.items():
            setattr(Node, m, f)
        _HELP.active = False
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    doc = (getattr(module, '__doc__', None) or '').strip().split('\n\n')[0]
    lines = [f'usage: {prog} [--help] [--ros-args [-p NAME:=VALUE]... [--params-file FILE] '
             '[-r __ns:=/NAMESPACE]]']
    if doc:
        lines += ['', ' '.join(doc.split())]
    lines += ['', f'parameters of node {_name(None, factory)}:']
    lines += [_param_help(*p) for p in _HELP.params]
    if stopped_by is not None:
        lines += ['', f'note: with these values the node would not start: '
                      f'{" ".join(str(stopped_by).split())}']
    print('\n'.join(lines), flush=True)
    return 0


class RosArgsError(ValueError):
    """The --ros-args part of a command line is refused by rcl (one line)."""


_RCL_TRAILER = re.compile(r",? at /\S+:\d+")


def ros_args_message(exc) -> str:
    """One line for rcl's RCLInvalidROSArgsError: the params file (when that is what rcl
    could not read or parse) and rcl's cause, without rcl's source locations."""
    text = str(exc)
    m = re.search(r"Couldn't parse params file: '--params-file (.*?)'\. Error: (.*)", text,
                  re.S)
    if m:
        cause = " ".join(_RCL_TRAILER.sub("", m.group(2)).split()).rstrip(".")
        return (f"params file {m.group(1)!r}: not a readable ROS 2 parameters file "
                f"({cause}; expected '<node name>: {{ros__parameters: {{...}}}}')")
    return f"invalid ROS arguments ({' '.join(_RCL_TRAILER.sub('', text).split())})"


def check_ros_args(argv) -> None:
    """RosArgsError (one line naming the file and the cause) when rcl refuses the ROS
    arguments of argv (argv[0] is the program), e.g. a --params-file that is not a
    parameters file; rcl parses them the same way rclpy.init does, without a context."""
    from rclpy.impl.implementation_singleton import rclpy_implementation as impl
    from rclpy.utilities import remove_ros_args
    try:
        remove_ros_args(list(argv))
    except impl.RCLInvalidROSArgsError as exc:
        raise RosArgsError(ros_args_message(exc)) from None


EXECUTORS = ('events', 'single')
EXECUTOR_ENV = 'STR_EXECUTOR'
"""Environment variable that overrides a node main's executor (events | single)."""


def make_executor(kind: str = 'events', context=None):
    """The rclpy executor of a node's process: ``events`` = rclpy.experimental's
    EventsExecutor (callbacks dispatched per ready entity; the classic executor rebuilds
    its wait set over every entity of the node -- parameter, lifecycle and user services,
    timers, event handlers -- for each callback, which is most of a 100 Hz node's CPU), or
    ``single`` = SingleThreadedExecutor. ``events`` falls back to ``single`` in an rclpy
    without it. A ValueError names an unknown kind."""
    from rclpy.executors import SingleThreadedExecutor
    if kind not in EXECUTORS:
        raise ValueError(f'executor {kind!r}: expected one of {", ".join(EXECUTORS)}')
    if kind == 'events':
        try:
            from rclpy.experimental import EventsExecutor
        except ImportError:
            pass
        else:
            return EventsExecutor(context=context)
    return SingleThreadedExecutor(context=context)


def spin(node, executor) -> None:
    """Run ``node``'s callbacks until the context shuts down.

    spin_once in a loop rather than executor.spin(): EventsExecutor.spin() of this rclpy
    does not return when a callback raises (SystemExit of a node that finished) or on
    Ctrl-C; spin_once passes both on (KeyboardInterrupt, SystemExit, and
    ExternalShutdownException on SIGTERM), as rclpy.spin does with the classic executor.
    Returns when the context was shut down.
    """
    executor.add_node(node)
    try:
        while rclpy.ok(context=node.context):
            try:
                executor.spin_once(timeout_sec=0.5)
            except RuntimeError:
                # a SIGTERM that shuts the context down between the ok() check and the
                # classic executor's wait set ("context is not valid"): a shutdown too
                if rclpy.ok(context=node.context):
                    raise
    finally:
        executor.remove_node(node)


def _name(node, factory) -> str:
    """The node's name for an error line, also when it failed before it existed."""
    if node is not None:
        return node.get_name()
    return getattr(factory, '__name__', 'node').removesuffix('Node').lower()


def run_node(factory: Callable[[], Any], args=None, executor: str = 'single') -> int:
    """The Jazzy main(): init, build the node, spin, clean shutdown on Ctrl-C.

    A node stops itself by raising SystemExit(code) from a callback.

    ``executor`` (make_executor: events | single) is the node main's choice; the environment
    variable STR_EXECUTOR (events | single) overrides it, e.g. to compare the two or to
    fall back to the classic executor. An unknown value there: one line, exit 2.

    A ParameterError or another ValueError raised while building the node is printed as
    one clear line and gives exit code 2; so are ROS arguments rcl refuses (a --params-file
    that is not a parameters file), checked before anything starts.

    `-h` / `--help` (before --ros-args) prints the node's parameters (name, type, default,
    range, description; see _show_help) and exits 0 without starting the node's work.
    """
    try:
        check_ros_args(sys.argv if args is None else args)
    except RosArgsError as exc:
        print(f'[{_name(None, factory)}] error: {exc}', file=sys.stderr, flush=True)
        return 2
    if _help_requested(args):
        return _show_help(factory, args)
    kind = os.environ.get(EXECUTOR_ENV) or executor
    if kind not in EXECUTORS:
        print(f'[{_name(None, factory)}] error: environment {EXECUTOR_ENV}={kind!r}: expected '
              f'one of {", ".join(EXECUTORS)}', file=sys.stderr, flush=True)
        return 2
    rclpy.init(args=args)
    node = ex = None
    code = 0
    try:
        ex = make_executor(kind)
        node = factory()
        # a managed node (str_driver.managed) takes itself to its start_state first; a
        # configure that fails there raises its one line as a ParameterError (exit 2)
        start = getattr(node, 'start_lifecycle', None)
        if start is not None:
            start()
        spin(node, ex)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except SystemExit as exc:  # a node that finished its job (e.g. the driver after N loops)
        code = int(exc.code or 0)
    except (ParameterError, ParameterException, ValueError, FileNotFoundError) as exc:
        print(f'[{_name(node, factory)}] error: {exc}', file=sys.stderr, flush=True)
        code = 2
    except RuntimeError as exc:  # e.g. HardwareError: a lost or missing device
        print(f'[{_name(node, factory)}] error: {exc}', file=sys.stderr, flush=True)
        code = 1
    finally:
        # a second Ctrl-C (a terminal signals the whole process group, a supervisor may
        # forward one more) must not interrupt the cleanup
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        if node is not None:
            closer = getattr(node, 'close', None)
            if closer:
                closer()
            node.destroy_node()
        if ex is not None:
            ex.shutdown()
        rclpy.try_shutdown()
    code = max(code, getattr(node, 'exit_code', 0) or 0)
    return code
