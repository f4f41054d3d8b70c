"""`live_view` node: the graph's topics served to Foxglove over its WebSocket protocol.

Wiring only: subscribes (raw, so the CDR bytes are passed on untouched) to str/state,
str/estimate, str/norm_error, str/statistics, str/fault, str/fault_injection and
/diagnostics, and logs every message on a foxglove-sdk channel of the same fully qualified
topic name with `ros2msg` schema and `cdr` encoding, as a rosbag2 MCAP bag and
foxglove_bridge present them, so one layout (share/str_fault_monitor/config/
foxglove_layout.json) shows a bag, this view and foxglove_bridge alike. Binds to
127.0.0.1:8765 by default (parameters `host`, `port`; port 0 picks a free port), for
clients of either subprotocol name, foxglove.sdk.v1 or foxglove.websocket.v1 (the SDK
server listens on a loopback port behind a front that renames the older one:
ws_subprotocols). The last
messages of the latched topics (str/fault, str/fault_injection) are sent to each Foxglove
client when it subscribes, as TRANSIENT_LOCAL does for ROS subscribers.

    live_view [--ros-args -r __ns:=/str_a -p port:=8765 -p host:=127.0.0.1]
"""

from __future__ import annotations

import collections
import ipaddress
import sys
import threading
import time

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from str_driver.rosutil import (QOS_EVENTS, ParameterError, declare, import_msg_type,
                                run_node)
from str_driver.topics import TOPIC_DIAGNOSTICS

from .live_topics import (LATCHED_TOPICS, LIVE_TOPICS, MESSAGE_ENCODING, SCHEMA_ENCODING,
                          ros2msg_schema)
from .ws_subprotocols import SUBPROTOCOLS, SubprotocolFront

# A viewer must never hold the graph back: KEEP_LAST (a reliable writer never blocks on a
# KEEP_LAST reader), RELIABLE so that it matches every publisher of the graph.
QOS_VIEW = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)
QOS_VIEW_LATCHED = QOS_EVENTS           # latched topics: the events' own profile
QOS_VIEW_DIAGNOSTICS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
LATCHED_DEPTH = QOS_EVENTS.depth        # the last events a late subscriber receives


class LatchedReplay:
    """TRANSIENT_LOCAL for Foxglove clients: the last messages of each latched topic are
    sent to a client when it subscribes (only to that client: its id is its sink id), so a
    Foxglove opened after a FaultEvent still shows it, as foxglove_bridge does."""

    def __init__(self):
        self._lock = threading.Lock()
        self._last: dict[int, collections.deque] = {}
        self._channels: dict[int, object] = {}

    def add(self, channel) -> None:
        self._channels[channel.id()] = channel
        self._last[channel.id()] = collections.deque(maxlen=LATCHED_DEPTH)

    def keep(self, channel, data: bytes, log_time: int) -> None:
        with self._lock:
            self._last[channel.id()].append((data, log_time))

    # foxglove.websocket.ServerListener (called on the server's thread)
    def on_subscribe(self, client, channel_view) -> None:
        channel = self._channels.get(channel_view.id)
        if channel is None:
            return
        with self._lock:
            backlog = list(self._last[channel_view.id])
        for data, log_time in backlog:
            channel.log(data, log_time=log_time, sink_id=client.id)

    def on_unsubscribe(self, client, channel_view) -> None:
        pass


class LiveViewNode(Node):
    def __init__(self):
        super().__init__('live_view')
        host = declare(self, 'host', '127.0.0.1', 'address the Foxglove WebSocket server '
                       'binds to (0.0.0.0: every interface, only on a trusted network)',
                       read_only=True)
        port = declare(self, 'port', 8765, 'TCP port of the Foxglove WebSocket server '
                       '(0: any free port, logged at start)', min_value=0, max_value=65535,
                       read_only=True)
        if not isinstance(host, str) or not host.strip():
            raise ParameterError('parameter host is empty: give an address, e.g. 127.0.0.1')
        try:
            ipaddress.ip_address(host)
        except ValueError:
            if host != 'localhost':
                raise ParameterError(f'parameter host = {host!r}: expected an IP address '
                                     '(127.0.0.1, 0.0.0.0, ::1) or localhost') from None
        import foxglove

        self.fox_context = foxglove.Context()
        self.channels = {}
        self.latched = LatchedReplay()
        for topic, msgtype in LIVE_TOPICS:
            cls = DiagnosticArray if topic == TOPIC_DIAGNOSTICS else import_msg_type(msgtype)
            qos = (QOS_VIEW_DIAGNOSTICS if topic == TOPIC_DIAGNOSTICS else
                   QOS_VIEW_LATCHED if topic in LATCHED_TOPICS else QOS_VIEW)
            schema = foxglove.Schema(name=msgtype, encoding=SCHEMA_ENCODING,
                                     data=ros2msg_schema(msgtype).encode())
            channel = foxglove.Channel(self.resolve_topic_name(topic), schema=schema,
                                       message_encoding=MESSAGE_ENCODING, context=self.fox_context)
            self.channels[topic] = channel
            if topic in LATCHED_TOPICS:
                self.latched.add(channel)
            self.create_subscription(cls, topic, self._forward(topic, channel), qos, raw=True)
        try:
            # the user's address is the front's (both subprotocol names, ws_subprotocols);
            # the SDK server itself listens on a free loopback port behind it
            self.front = SubprotocolFront(host, port)
        except OSError as exc:
            raise RuntimeError(f'cannot serve Foxglove WebSocket on {host}:{port}: {exc}') \
                from exc
        try:
            self.server = foxglove.start_server(name=f'str live view {self.get_namespace()}',
                                                host='127.0.0.1', port=0,
                                                context=self.fox_context,
                                                server_listener=self.latched)
        except Exception as exc:  # the SDK raises its own error types
            self.front.close()
            raise RuntimeError(f'cannot start the Foxglove WebSocket server: {exc}') from exc
        self.front.serve(self.server.port)
        topics = ', '.join(c.topic() for c in self.channels.values())
        self.get_logger().info(
            f'serving {len(self.channels)} topics ({topics}) on ws://{host}:{self.front.port} '
            f'(subprotocol {" or ".join(SUBPROTOCOLS)}; Foxglove: Open connection -> '
            'Foxglove WebSocket; layout '
            'share/str_fault_monitor/config/foxglove_layout.json)')

    def _forward(self, topic: str, channel):
        latched = topic in LATCHED_TOPICS

        def cb(data: bytes):
            now = time.time_ns()
            if latched:
                self.latched.keep(channel, data, now)
            channel.log(data, log_time=now)
        return cb

    def close(self):
        # no logging here: after Ctrl-C the context (and so /rosout) is already shut down
        front = getattr(self, 'front', None)
        if front is not None:
            front.close()
            self.front = None
        server = getattr(self, 'server', None)
        if server is not None:
            server.stop()
            self.server = None

HELP_PARAMETERS = '''parameters (--ros-args -p name:=value; config/live_view.yaml):
  host   string, default 127.0.0.1   bind address (0.0.0.0: every interface)
  port   int 0..65535, default 8765  TCP port (0: any free port, logged at start)'''


def main(args=None):
    argv = sys.argv[1:] if args is None else list(args)
    own = argv[:argv.index('--ros-args')] if '--ros-args' in argv else argv
    if '-h' in own or '--help' in own:  # print and exit: no ROS, no server
        print(__doc__.strip() + '\n\n' + HELP_PARAMETERS)
        raise SystemExit(0)
    raise SystemExit(run_node(LiveViewNode, args))


if __name__ == '__main__':
    main()
