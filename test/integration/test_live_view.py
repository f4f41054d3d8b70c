"""`live_view` over real DDS and a real Foxglove WebSocket connection.

The installed `live_view` is started in a namespace on a free port (port:=0; the port is
read from its log line). The in-test rclpy node publishes NormError on <ns>/str/norm_error;
a WebSocket client (`websockets`, Foxglove WebSocket protocol, subprotocol
foxglove.sdk.v1) reads `serverInfo` and `advertise`, checks the seven channels (fully
qualified topic names, `ros2msg` schema equal to the bags' schema, `cdr` encoding),
subscribes to the NormError channel, receives binary message frames (opcode 0x01,
subscription id u32, log time u64, CDR payload), decodes them with
rclpy.serialization.deserialize_message and compares every field with what was published.
A client that subscribes to str/fault after an event went out still receives it (the
view's replay of latched topics). Bad parameters: one line naming the parameter, exit code
2; a port in use: a clear error.
"""

from __future__ import annotations

import json
import re
import struct
import time

import pytest

from conftest import spin_until

pytestmark = pytest.mark.integration

NS = '/lv'
# foxglove-sdk (>= 0.x, and foxglove_bridge >= 3) speaks the Foxglove WebSocket protocol
# under the subprotocol name foxglove.sdk.v1 (the same messages as foxglove.websocket.v1,
# which the SDK alone refuses; the live view's front accepts it); the Foxglove app
# offers both, and so does this client.
SUBPROTOCOLS = ['foxglove.sdk.v1', 'foxglove.websocket.v1']


def _port(proc, timeout=30.0) -> int:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        m = re.search(r'on ws://127\.0\.0\.1:(\d+)', proc.output())
        if m:
            return int(m[1])
        if not proc.alive():
            break
        time.sleep(0.1)
    pytest.fail(f'live_view did not say where it serves:\n{proc.output()[-3000:]}')


def _recv_json(ws, op: str, timeout=10.0) -> dict:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        frame = ws.recv(timeout=max(0.1, end - time.monotonic()))
        if isinstance(frame, str):
            msg = json.loads(frame)
            if msg.get('op') == op:
                return msg
    pytest.fail(f'no {op} message from the live view')


def _norm_error(step: int):
    from str_msgs.msg import NormError

    m = NormError()
    m.header.stamp.sec = 1000 + step
    m.header.stamp.nanosec = 120_000_000
    m.header.frame_id = 'base'
    m.step = step
    m.norm_error = [1e-3 * step, 2e-3, 3.5e-4]
    m.threshold = [2.82e-3, 4.73e-3, 1.39e-3]
    m.exceeded = [step % 2 == 0, False, True]
    m.profile = 'default'
    return m


def test_websocket_client_receives_and_decodes_norm_error(launch, ros_node):
    from rclpy.serialization import deserialize_message
    from str_driver.rosutil import QOS_STREAM
    from str_msgs.msg import NormError
    from websockets.sync.client import connect

    from str_fault_monitor.nodes.live_topics import LIVE_TOPICS, ros2msg_schema

    lv = launch('str_fault_monitor', 'live_view', params={'port': 0},
                ros_args=['-r', f'__ns:={NS}'])
    port = _port(lv)
    topic = f'{NS}/str/norm_error'
    pub = ros_node.create_publisher(NormError, topic, QOS_STREAM)

    # the live view's subscription must be matched before anything is published
    assert spin_until(ros_node, lambda: pub.get_subscription_count() >= 1, 20, [lv]), \
        'live_view never subscribed to str/norm_error'

    with connect(f'ws://127.0.0.1:{port}', subprotocols=SUBPROTOCOLS,
                 open_timeout=10) as ws:
        assert ws.subprotocol == 'foxglove.sdk.v1'
        info = _recv_json(ws, 'serverInfo')
        assert 'name' in info
        channels = {}
        end = time.monotonic() + 10
        while len(channels) < len(LIVE_TOPICS) and time.monotonic() < end:
            for ch in _recv_json(ws, 'advertise')['channels']:
                channels[ch['topic']] = ch
        expected = {(t if t.startswith('/') else f'{NS}/{t}'): ty for t, ty in LIVE_TOPICS}
        assert set(channels) == set(expected)
        for name, ty in expected.items():
            ch = channels[name]
            assert (ch['encoding'], ch['schemaEncoding'], ch['schemaName']) == \
                ('cdr', 'ros2msg', ty), name
            assert ch['schema'] == ros2msg_schema(ty), name

        ws.send(json.dumps({'op': 'subscribe',
                            'subscriptions': [{'id': 7, 'channelId': channels[topic]['id']}]}))
        sent = {}
        got = []
        step = 0
        end = time.monotonic() + 30
        while not got and time.monotonic() < end:
            step += 1
            sent[step] = _norm_error(step)
            pub.publish(sent[step])
            spin_until(ros_node, lambda: False, 0.1, [lv])
            try:
                while True:
                    frame = ws.recv(timeout=0.2)
                    if isinstance(frame, bytes):
                        got.append(frame)
            except TimeoutError:
                pass
        assert got, 'no binary message frame from the live view'

    t_before = time.time_ns()
    for frame in got:
        opcode, sub_id, log_time = struct.unpack_from('<BIQ', frame)
        assert (opcode, sub_id) == (0x01, 7)
        assert 0 < log_time <= t_before
        msg = deserialize_message(frame[13:], NormError)
        ref = sent[msg.step]
        assert (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id) == \
            (ref.header.stamp.sec, ref.header.stamp.nanosec, ref.header.frame_id)
        assert list(msg.norm_error) == list(ref.norm_error)
        assert list(msg.threshold) == list(ref.threshold)
        assert list(msg.exceeded) == list(ref.exceeded)
        assert msg.profile == ref.profile
    assert lv.alive()


@pytest.mark.parametrize('offer', [['foxglove.sdk.v1'], ['foxglove.websocket.v1'],
                                   ['foxglove.websocket.v1', 'foxglove.sdk.v1']])
def test_either_subprotocol_name_gets_the_channel_advertisements(launch, offer):
    """A client offering only foxglove.websocket.v1 (older Foxglove, Lichtblick) is served
    like one offering foxglove.sdk.v1: the handshake names the subprotocol it offered
    (foxglove.sdk.v1 when it offers both), then serverInfo and all seven channels come;
    a client offering neither name is refused with HTTP 400, as the SDK refuses it."""
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    from str_fault_monitor.nodes.live_topics import LIVE_TOPICS

    lv = launch('str_fault_monitor', 'live_view', params={'port': 0},
                ros_args=['-r', f'__ns:={NS}'])
    port = _port(lv)
    with connect(f'ws://127.0.0.1:{port}', subprotocols=offer, open_timeout=10) as ws:
        assert ws.subprotocol == ('foxglove.sdk.v1' if 'foxglove.sdk.v1' in offer
                                  else 'foxglove.websocket.v1')
        assert 'name' in _recv_json(ws, 'serverInfo')
        topics = set()
        end = time.monotonic() + 10
        while len(topics) < len(LIVE_TOPICS) and time.monotonic() < end:
            topics |= {ch['topic'] for ch in _recv_json(ws, 'advertise')['channels']}
    assert topics == {(t if t.startswith('/') else f'{NS}/{t}') for t, _ in LIVE_TOPICS}
    with pytest.raises(InvalidStatus) as e:
        connect(f'ws://127.0.0.1:{port}', subprotocols=['other.v1'], open_timeout=10)
    assert e.value.response.status_code == 400
    assert lv.alive()


@pytest.mark.parametrize('params, culprit', [
    ({'port': 70000}, 'port'),
    ({'host': 'not an address'}, 'not an address'),
])
def test_bad_parameters_are_one_clear_line(launch, params, culprit):
    p = launch('str_fault_monitor', 'live_view', params=params)
    assert p.wait(30) == 2, p.output()
    err = [ln for ln in p.output().splitlines() if 'error' in ln]
    assert len(err) == 1 and culprit in err[0], p.output()


def test_port_in_use_is_refused_with_the_address(launch):
    first = launch('str_fault_monitor', 'live_view', params={'port': 0})
    port = _port(first)
    second = launch('str_fault_monitor', 'live_view', params={'port': port})
    assert second.wait(30) != 0, second.output()
    assert f'cannot serve Foxglove WebSocket on 127.0.0.1:{port}' in second.output()
    assert first.alive()


def _subscribed_client(port, topic):
    from websockets.sync.client import connect

    ws = connect(f'ws://127.0.0.1:{port}', subprotocols=SUBPROTOCOLS, open_timeout=10)
    channels = {}
    while topic not in channels:
        for ch in _recv_json(ws, 'advertise')['channels']:
            channels[ch['topic']] = ch
    ws.send(json.dumps({'op': 'subscribe',
                        'subscriptions': [{'id': 3, 'channelId': channels[topic]['id']}]}))
    return ws


def _frames(ws, seconds) -> list[bytes]:
    out = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        try:
            frame = ws.recv(timeout=max(0.05, end - time.monotonic()))
        except TimeoutError:
            break
        if isinstance(frame, bytes):
            out.append(frame)
    return out


def test_a_client_that_subscribes_late_still_gets_the_last_fault_event(launch, ros_node):
    """str/fault is latched (TRANSIENT_LOCAL) in the graph; the live view keeps that promise
    for Foxglove clients: client B, subscribing after the event went out live to client A,
    receives it too (only B: A does not get it twice)."""
    from rclpy.serialization import deserialize_message
    from str_driver.rosutil import QOS_EVENTS
    from str_msgs.msg import FaultEvent

    lv = launch('str_fault_monitor', 'live_view', params={'port': 0},
                ros_args=['-r', f'__ns:={NS}'])
    port = _port(lv)
    topic = f'{NS}/str/fault'
    pub = ros_node.create_publisher(FaultEvent, topic, QOS_EVENTS)
    assert spin_until(ros_node, lambda: pub.get_subscription_count() >= 1, 20, [lv])
    a = _subscribed_client(port, topic)
    spin_until(ros_node, lambda: False, 0.5, [lv])  # A's subscription is in place
    ev = FaultEvent()
    ev.kind = FaultEvent.DETECTED
    ev.profile = 'default'
    ev.step = 418
    ev.first_exceeded_step = 418
    ev.norm_error = [2.86e-3, 2.07e-3, 0.74e-3]
    ev.detail = 'late-subscriber test'
    pub.publish(ev)
    got_a = []
    end = time.monotonic() + 10
    while not got_a and time.monotonic() < end:
        spin_until(ros_node, lambda: False, 0.1, [lv])
        got_a += _frames(a, 0.2)
    assert len(got_a) == 1, 'client A did not receive the FaultEvent live'
    b = _subscribed_client(port, topic)
    got_b = _frames(b, 2.0)
    got_a += _frames(a, 0.5)
    a.close()
    b.close()
    assert len(got_b) == 1, 'client B (subscribed late) did not receive the last FaultEvent'
    assert len(got_a) == 1, 'client A received the replay meant for B'
    msg = deserialize_message(got_b[0][13:], FaultEvent)
    assert (msg.kind, msg.profile, msg.step, msg.detail) == \
        (FaultEvent.DETECTED, 'default', 418, 'late-subscriber test')
    assert struct.unpack_from('<Q', got_b[0], 5) == struct.unpack_from('<Q', got_a[0], 5), \
        'the replayed event keeps the time it was received'


def test_help_prints_the_parameters_and_starts_nothing(tmp_path):
    import subprocess

    from conftest import executable

    r = subprocess.run([str(executable('str_fault_monitor', 'live_view')), '--help'],
                       capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert 'host' in r.stdout and 'port' in r.stdout and 'default 8765' in r.stdout
    assert 'serving' not in r.stdout + r.stderr
    assert list(tmp_path.iterdir()) == []
