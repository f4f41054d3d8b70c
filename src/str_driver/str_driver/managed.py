"""Managed (lifecycle) nodes of the STR graph: the one wiring the estimator, the monitor and
the isolator share (rclpy.lifecycle; lifecycle_msgs services), for any later node too.

    unconfigured --configure--> inactive --activate--> active
         ^ <-------cleanup------ |  ^ <--deactivate---- |
         +---- shutdown from any of the three ----> finalized

* configure: the node loads and checks its files (weights, thresholds, mode bank) and
  creates its topics and services (``configure_node``). A bad file fails it with one line
  naming the file and the cause; the node stays unconfigured, and a later configure reads
  the file again.
* activate: the work starts (``activate_node``): estimating, judging, isolating. The input
  watch starts afresh, with its start-up grace, so a pause is never taken for a silent
  input (no ``input_stale`` while inactive, nor at the moment of activation).
* deactivate: the work pauses (``deactivate_node``), e.g. while the robot homes: samples
  that arrive are dropped and counted, nothing is judged, nothing goes stale; /diagnostics
  (WARN, ``lifecycle_state: inactive``) and the log say so. Topics and services stay.
* cleanup: releases what configure built (``cleanup_node``); shutdown: the same, then
  finalized (the process keeps spinning until it is stopped, as rclpy's nodes do).

Start-up: parameter ``start_state`` (active | inactive | unconfigured, default active).
Right after the node is built, :meth:`ManagedNode.start_lifecycle` (called by
``rosutil.run_node`` and by ``fleet``) takes it there itself, so ``ros2 run``, ``bringup``,
the launch file, ``fleet`` and a respawned node come up judging without a lifecycle
manager, and any manager (launch's ChangeState events, ``ros2 lifecycle set``, a test, the
fault manager) drives it from there through ``<node>/change_state``. A configure that
fails at start-up is the node refusing its configuration: ``start_lifecycle`` raises the
one line as a ParameterError, so run_node prints it and exits 2, as before.

Every transition, failed or not, is one log line and one ``str_msgs/NodeEvent`` on
``str/node_events`` (RELIABLE + TRANSIENT_LOCAL, depth 100: a late subscriber, such as the
fault manager's history, still gets them); nodes add their own (the monitor's reloads)
through :meth:`ManagedNode.publish_node_event`. After each transition the node's
``publish_diagnostics`` runs at once, so /diagnostics shows the new state.

The per-sample gate is one attribute, :attr:`ManagedNode.judging` (True only while
active): plain publishers stay usable in every state, so /diagnostics keeps reporting
while inactive (rclpy's LifecyclePublisher would drop those too).
"""

from __future__ import annotations

from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
from str_msgs.msg import NodeEvent

from .rosutil import QOS_EVENTS, ParameterError, declare
from .topics import TOPIC_NODE_EVENTS

UNCONFIGURED, INACTIVE, ACTIVE, FINALIZED = 'unconfigured', 'inactive', 'active', 'finalized'
START_STATES = (ACTIVE, INACTIVE, UNCONFIGURED)
SUCCESS = TransitionCallbackReturn.SUCCESS
FAILURE = TransitionCallbackReturn.FAILURE
# what a node says it does not do, per state, when it is not active (diagnostics, log)
PAUSED_TEXT = {UNCONFIGURED: 'unconfigured (nothing loaded; lifecycle: configure, then '
                             'activate)',
               INACTIVE: 'inactive (paused; lifecycle: activate to resume)',
               FINALIZED: 'finalized (shut down; restart the node)'}
# exceptions a configure turns into its one-line failure (the user's files and parameters)
CONFIG_ERRORS = (ParameterError, ValueError, FileNotFoundError, OSError)


def one_line(exc: BaseException) -> str:
    return ' '.join(str(exc).split()) or type(exc).__name__


class ManagedNode(LifecycleNode):
    """A lifecycle node of the graph; subclasses implement ``configure_node`` and
    ``cleanup_node`` and may implement ``activate_node`` / ``deactivate_node`` (module
    docstring). ``publish_diagnostics`` (if any) is called after every transition and
    ``event_step()`` gives the step a NodeEvent carries."""

    # what a pause means for this node: the deactivate log line and NodeEvent say it
    pause_note = 'input samples are dropped until activate'

    def __init__(self, node_name: str, **node_kwargs):
        super().__init__(node_name, **node_kwargs)
        self.judging = False                 # the per-sample gate: True only while active
        self.lifecycle_state = UNCONFIGURED
        self.configure_error = ''            # the last failed configure's line ('' none)
        self.last_error = ''                 # the last failed activate's line
        self.event_file = ('', '')           # (path, sha256[:16]) NodeEvents name
        self._starting = False
        self._pub_events = None
        self.start_state = declare(
            self, 'start_state', ACTIVE, 'lifecycle state the node takes itself to when it '
            'starts: active (working at once), inactive (configured, waiting for activate) '
            'or unconfigured (waiting for configure); from there <node>/change_state drives '
            'it', choices=START_STATES, read_only=True)

    # ------------------------------------------------------------------ subclass hooks
    def configure_node(self) -> None:
        raise NotImplementedError

    def cleanup_node(self) -> None:
        raise NotImplementedError

    def activate_node(self) -> None:
        pass

    def deactivate_node(self) -> None:
        pass

    def event_step(self) -> int:
        return -1

    # ------------------------------------------------------------------ start-up
    def start_lifecycle(self) -> None:
        """Take the node to ``start_state`` (once, right after it is built). A configure
        that fails raises ParameterError with its one line (the node refuses its
        configuration); an activate that fails raises RuntimeError."""
        self._pub_events = self.create_publisher(NodeEvent, TOPIC_NODE_EVENTS, QOS_EVENTS)
        if self.start_state == UNCONFIGURED:
            self.get_logger().info(f'{PAUSED_TEXT[UNCONFIGURED]}: started unconfigured '
                                   '(start_state)')
            self._diagnostics()
            return
        self._starting = True
        try:
            ok = self.trigger_configure() == SUCCESS
        finally:
            self._starting = False
        if not ok:
            raise ParameterError(self.configure_error)
        if self.start_state == ACTIVE and self.trigger_activate() != SUCCESS:
            raise RuntimeError(f'activate failed: {self.last_error}')

    # ------------------------------------------------------------------ events
    def publish_node_event(self, kind: int, transition: str, success: bool,
                           message: str, path: str = '', sha256: str = '',
                           step: int | None = None) -> None:
        """One NodeEvent on str/node_events (nothing before start_lifecycle)."""
        if self._pub_events is None:
            return
        m = NodeEvent()
        m.header.stamp = self.get_clock().now().to_msg()
        m.node = self.get_fully_qualified_name()
        m.kind = int(kind)
        m.transition = transition
        m.state = self.lifecycle_state
        m.success = bool(success)
        m.path, m.sha256 = str(path), str(sha256)
        m.step = int(self.event_step() if step is None else step)
        m.message = message
        self._pub_events.publish(m)

    def _diagnostics(self) -> None:
        publish = getattr(self, 'publish_diagnostics', None)
        if publish is not None:
            publish()

    def _done(self, transition: str, ok: bool, message: str):
        path, sha = self.event_file
        self.publish_node_event(NodeEvent.LIFECYCLE, transition, ok, message, path, sha)
        self._diagnostics()
        return SUCCESS if ok else FAILURE

    # ------------------------------------------------------------------ transitions
    def on_configure(self, state):
        self.configure_error = ''
        try:
            self.configure_node()
        except Exception as exc:  # noqa: BLE001 - any failure leaves it unconfigured
            text = one_line(exc) if isinstance(exc, CONFIG_ERRORS) else \
                f'{type(exc).__name__}: {one_line(exc)}'
            self.configure_error = text
            try:
                self.cleanup_node()              # whatever the half-done configure built
            except Exception:  # noqa: BLE001 - the configure error is the one to report
                pass
            self.lifecycle_state = UNCONFIGURED
            if not self._starting:               # at start-up run_node prints the line
                self.get_logger().error(f'configure failed: {text}')
            return self._done('configure', False, text)
        self.lifecycle_state = INACTIVE
        message = 'configured' + ('' if self.start_state == ACTIVE and self._starting
                                  else '; inactive until activate')
        self.get_logger().info(message)
        return self._done('configure', True, message)

    def on_activate(self, state):
        try:
            self.activate_node()
        except Exception as exc:  # noqa: BLE001
            self.last_error = one_line(exc)
            self.get_logger().error(f'activate failed: {self.last_error}')
            return self._done('activate', False, self.last_error)
        self.judging = True
        self.lifecycle_state = ACTIVE
        self.get_logger().info('active')
        return self._done('activate', True, 'active')

    def on_deactivate(self, state):
        self.judging = False
        self.lifecycle_state = INACTIVE
        try:
            self.deactivate_node()
        except Exception as exc:  # noqa: BLE001 - paused all the same
            self.get_logger().error(f'deactivate: {one_line(exc)}')
        message = f'{PAUSED_TEXT[INACTIVE]}: {self.pause_note}'
        self.get_logger().warn(message)
        return self._done('deactivate', True, message)

    def _release(self, transition: str, state_after: str):
        self.judging = False
        try:
            self.cleanup_node()
            ok, message = True, ('cleaned up: unconfigured' if state_after == UNCONFIGURED
                                 else 'shut down: finalized')
        except Exception as exc:  # noqa: BLE001
            ok, message = False, f'{transition} failed: {one_line(exc)}'
        if ok:
            self.lifecycle_state = state_after
            self.event_file = ('', '')
            self.get_logger().info(message)
        else:                                    # one call site per severity (rclpy)
            self.get_logger().error(message)
        return self._done(transition, ok, message)

    def on_cleanup(self, state):
        return self._release('cleanup', UNCONFIGURED)

    def on_shutdown(self, state):
        if self.lifecycle_state == UNCONFIGURED:
            self.lifecycle_state = FINALIZED
            self.get_logger().info('shut down: finalized')
            return self._done('shutdown', True, 'shut down: finalized')
        return self._release('shutdown', FINALIZED)

    def on_error(self, state):
        self.judging = False
        self.lifecycle_state = UNCONFIGURED
        return SUCCESS
