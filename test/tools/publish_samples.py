"""Publish one sample of every str_msgs message type (test helper, run as a process).

The values are the ones in SAMPLES so that a subscriber in another process can compare
them field for field. Topics: sample/<TypeName>, RELIABLE + TRANSIENT_LOCAL.
"""
import sys
import time

import rclpy
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from str_msgs import msg as M

SAMPLES = {
    'TrunkState': dict(step=7, u1=-19.0, u2=12.5, tip=dict(x=0.0123, y=-0.0456, z=0.2901)),
    'StateEstimate': dict(step=8, estimate=[1.0, -2.0, 0.01, 0.02, 0.29],
                          error=[0.1, -0.2, 1e-4, -2e-4, 3e-4], in_domain=True),
    'NormError': dict(step=9, norm_error=[1e-4, 2e-4, 3e-4], threshold=[6e-4, 7e-4, 9e-4],
                      exceeded=[False, True, False], profile='default'),
    'FaultEvent': dict(step=370, kind=1, profile='motor', norm_error=[1e-3, 2e-3, 3e-3],
                       threshold=[7e-4, 7e-4, 8e-4], exceeded=[True, True, True],
                       first_exceeded_step=365),
    'FaultInjection': dict(step=360, fault=4, detail='motor=3'),
}
FRAME = 'tracker'


def build(name):
    cls = getattr(M, name)
    msg = cls()
    for field, value in SAMPLES[name].items():
        if isinstance(value, dict):
            sub = getattr(msg, field)
            for k, v in value.items():
                setattr(sub, k, v)
        else:
            setattr(msg, field, value)
    msg.header.frame_id = FRAME
    msg.header.stamp.sec = 12
    msg.header.stamp.nanosec = 340000000
    return msg


def main():
    rclpy.init()
    node = rclpy.create_node('sample_publisher')
    qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
    pubs = {n: node.create_publisher(getattr(M, n), f'sample/{n}', qos) for n in SAMPLES}
    for n, p in pubs.items():
        p.publish(build(n))
    print('published', flush=True)
    try:
        end = time.monotonic() + float(sys.argv[1] if len(sys.argv) > 1 else 60)
        while time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.1)
    except KeyboardInterrupt:
        pass
    node.destroy_node()
    rclpy.try_shutdown()


if __name__ == '__main__':
    main()
