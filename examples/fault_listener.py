"""Another system listening to the STR fault monitor: the whole integration, in one file.

Subscribes <ns>/str/fault (str_msgs/FaultEvent; RELIABLE + TRANSIENT_LOCAL, so events sent
before this process started are delivered too) and /diagnostics of one or more robots,
and prints one line per event.

    python examples/fault_listener.py                 # the robot in the root namespace
    python examples/fault_listener.py /str_a /str_b   # two robots of a fleet

Needs only rclpy, str_msgs and diagnostic_msgs (source the workspace first).
"""

import sys

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from str_msgs.msg import FaultEvent

# The QoS the monitor offers on str/fault: ask for the same to get the latched events.
EVENTS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                    durability=DurabilityPolicy.TRANSIENT_LOCAL)
LEVELS = {0: 'OK', 1: 'WARN', 2: 'ERROR', 3: 'STALE'}


def main(namespaces):
    rclpy.init()
    node = rclpy.create_node('fault_listener')

    def on_fault(ns):
        def cb(ev: FaultEvent):
            kind = 'DETECTED' if ev.kind == FaultEvent.DETECTED else 'CLEARED'
            print(f'{ns or "/"} {kind} {ev.profile} step={ev.step} '
                  f'norm_error_mm={[round(v * 1e3, 2) for v in ev.norm_error]} '
                  f'threshold_mm={[round(v * 1e3, 2) for v in ev.threshold]}', flush=True)
        return cb

    def on_diag(msg: DiagnosticArray):
        for st in msg.status:
            level = st.level[0] if isinstance(st.level, bytes) else int(st.level)
            if level != 0:
                print(f'diagnostics {st.name}: {LEVELS.get(level, level)} {st.message}',
                      flush=True)

    for ns in namespaces:
        node.create_subscription(FaultEvent, f'{ns.rstrip("/")}/str/fault', on_fault(ns),
                                 EVENTS)
    node.create_subscription(DiagnosticArray, '/diagnostics', on_diag, 10)
    try:
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main(sys.argv[1:] or [''])
