"""Another system listening to the STR fault monitor: the whole integration, in one file.

Subscribes <ns>/str/fault (str_msgs/FaultEvent; RELIABLE + TRANSIENT_LOCAL, so events sent
before this process started are delivered too) and /diagnostics of one or more robots,
and prints one line per event. It tells a dead monitor from a quiet one (docs/liveness.md):
  - `input_stale` events: the monitor is alive but its input stopped (detail says whether
    the driver or the estimator is silent); CLEARED when samples flow again;
  - `liveliness LOST` / `liveliness REGAINED`: the monitor's str/fault writer, offered with
    liveliness AUTOMATIC and a 1 s lease, stopped (the monitor process died) / is back.
    This needs the subscription to request the same liveliness and lease (below).

It also prints <ns>/str/fault_isolation (str_msgs/FaultIsolation, from the `isolator` node,
latched): which learned fault mode explains the data since the detection, its confidence,
and whether the decision is final (docs/isolation.md).

    python examples/fault_listener.py                 # the robot in the root namespace
    python examples/fault_listener.py /str_a /str_b   # two robots of a fleet

Needs only rclpy, str_msgs and diagnostic_msgs (source the workspace first).
"""

import sys

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.duration import Duration
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.executors import ExternalShutdownException
from rclpy.qos import DurabilityPolicy, LivelinessPolicy, QoSProfile, ReliabilityPolicy
from str_msgs.msg import FaultEvent, FaultIsolation

# The QoS the monitor offers on str/fault (str_driver.rosutil.QOS_FAULT), spelled out so that
# another system can copy it: RELIABLE + TRANSIENT_LOCAL for the latched events, liveliness
# AUTOMATIC with the 1 s lease for the liveliness callback (Fast DDS times the lease with the
# subscriber's requested value; a requested lease shorter than 1 s does not match).
EVENTS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                    durability=DurabilityPolicy.TRANSIENT_LOCAL,
                    liveliness=LivelinessPolicy.AUTOMATIC,
                    liveliness_lease_duration=Duration(seconds=1.0))
# str/fault_isolation: RELIABLE + TRANSIENT_LOCAL, depth 1 (the newest, i.e. final, decision)
ISOLATION = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.TRANSIENT_LOCAL)
LEVELS = {0: 'OK', 1: 'WARN', 2: 'ERROR', 3: 'STALE'}


def _mm(values) -> str:
    """Metres (a message's float64 array) as '[1.65, 2.07, 0.74]' millimetres."""
    return '[' + ', '.join(f'{float(v) * 1e3:.2f}' for v in values) + ']'


def main(namespaces):
    rclpy.init()
    node = rclpy.create_node('fault_listener')

    def on_fault(ns):
        def cb(ev: FaultEvent):
            kind = 'DETECTED' if ev.kind == FaultEvent.DETECTED else 'CLEARED'
            if ev.profile == 'input_stale':     # the monitor is alive, its input is not
                print(f'{ns or "/"} {kind} input_stale step={ev.step} '
                      f'silent_s={ev.statistic:.2f} limit_s={ev.statistic_threshold:.2f}: '
                      f'{ev.detail}', flush=True)
                return
            print(f'{ns or "/"} {kind} {ev.profile} step={ev.step} '
                  f'norm_error_mm={_mm(ev.norm_error)} threshold_mm={_mm(ev.threshold)}',
                  flush=True)
        return cb

    def on_isolation(ns):
        def cb(m: FaultIsolation):
            if not m.decision and not m.final:
                return                          # evidence still growing, nothing decided
            scores = ', '.join(f'{n}={s:.1f}' for n, s in zip(m.mode_names, m.scores))
            print(f'{ns or "/"} ISOLATION {m.decision or "undecided"} '
                  f'confidence={m.confidence:.3f} decided_step={m.decided_step} '
                  f'detection_step={m.detection_step} final={str(m.final).lower()} '
                  f'scores: {scores}', flush=True)
        return cb

    def on_liveliness(ns):
        def cb(status):
            if status.alive_count_change < 0 or status.not_alive_count_change > 0:
                print(f'{ns or "/"} liveliness LOST: the monitor publishing str/fault is dead '
                      f'(alive writers {status.alive_count})', flush=True)
            elif status.alive_count_change > 0:
                print(f'{ns or "/"} liveliness REGAINED: a monitor publishes str/fault '
                      f'(alive writers {status.alive_count})', flush=True)
        return cb

    def on_diag(msg: DiagnosticArray):
        for st in msg.status:
            level = st.level[0] if isinstance(st.level, bytes) else int(st.level)
            if level != 0:
                print(f'diagnostics {st.name}: {LEVELS.get(level, level)} {st.message}',
                      flush=True)

    for ns in namespaces:
        node.create_subscription(
            FaultEvent, f'{ns.rstrip("/")}/str/fault', on_fault(ns), EVENTS,
            event_callbacks=SubscriptionEventCallbacks(liveliness=on_liveliness(ns)))
        node.create_subscription(FaultIsolation, f'{ns.rstrip("/")}/str/fault_isolation',
                                 on_isolation(ns), ISOLATION)
    node.create_subscription(DiagnosticArray, '/diagnostics', on_diag, 10)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass                                    # Ctrl-C / SIGTERM: a quiet exit
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main(sys.argv[1:] or [''])
