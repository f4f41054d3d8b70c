"""What the live view serves: the graph's topics and their `ros2msg` schemas (no ROS).

Foxglove decodes a `cdr` channel with the channel's `ros2msg` schema: the type's own
.msg text followed by every dependency, each after a line of 80 '=' and `MSG: pkg/Name`,
exactly what rosbag2 and the project's bags (`str_driver.bagio`, through rosbags) store in
their MCAP schema records. The schema text is made here by the same rosbags call the bag
writer uses (`Typestore.generate_msgdef(type, ros_version=2)`), so a live channel and a
bag channel of one type carry the same bytes and the same Foxglove layout reads both.
"""

from __future__ import annotations

from str_driver.topics import LATCHED_TOPICS, TOPIC_TYPES  # noqa: F401 - LATCHED_TOPICS below

# (topic relative to the robot's namespace, ROS type): the order the live view advertises.
LIVE_TOPICS: tuple[tuple[str, str], ...] = tuple(TOPIC_TYPES.items())

# LATCHED_TOPICS: topics whose publishers latch (RELIABLE + TRANSIENT_LOCAL): the viewer
# asks for the same, so a viewer started late still shows the last events.

SCHEMA_ENCODING = 'ros2msg'
MESSAGE_ENCODING = 'cdr'


def typestore():
    """rosbags' ROS 2 Jazzy typestore plus every str_msgs type: the bag writer's own."""
    from str_driver import bagio

    return bagio.typestore()


def ros2msg_schema(msgtype: str) -> str:
    """The `ros2msg` schema text of a type ('str_msgs/msg/NormError'), as bags store it."""
    store = typestore()
    if msgtype not in store.fielddefs:
        raise ValueError(f'unknown message type {msgtype!r}: not in ROS 2 Jazzy nor str_msgs')
    return store.generate_msgdef(msgtype, ros_version=2)[0]

