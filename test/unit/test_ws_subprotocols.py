"""The live view's subprotocol front (nodes/ws_subprotocols.py), without ROS: the
handshake renaming on hand-written heads, and a front over a stand-in backend that
passes the bytes after the handshake through unchanged, both ways."""

from __future__ import annotations

import socket
import threading

from str_fault_monitor.nodes.ws_subprotocols import (SubprotocolFront, rename_request,
                                                     rename_response)

REQ = (b'GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n'
       b'Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n')
ANSWER = (b'HTTP/1.1 101 Switching Protocols\r\nupgrade: websocket\r\n'
          b'sec-websocket-accept: s3pPLMBiTxaQ9kYGzzhZRbK+xOo=\r\n'
          b'sec-websocket-protocol: foxglove.sdk.v1\r\n\r\n')


def _req(*protocol_lines: bytes) -> bytes:
    return REQ + b''.join(b'Sec-WebSocket-Protocol: ' + p + b'\r\n'
                          for p in protocol_lines) + b'\r\n'


def test_only_a_client_without_the_sdk_name_is_renamed():
    head, renamed = rename_request(_req(b'foxglove.websocket.v1'))
    assert renamed and head.endswith(b'Sec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n')
    assert b'foxglove.websocket.v1' not in head and head.startswith(REQ)
    for untouched in (_req(b'foxglove.sdk.v1'), _req(b'foxglove.websocket.v1, foxglove.sdk.v1'),
                      _req(b'foxglove.websocket.v1', b'foxglove.sdk.v1'), _req(b'other'),
                      _req()):
        assert rename_request(untouched) == (untouched, False)
    # header names are case-insensitive, values comma-separated
    head, renamed = rename_request(REQ + b'sec-websocket-protocol: a,  foxglove.websocket.v1'
                                   b'\r\n\r\n')
    assert renamed and head.count(b'foxglove.sdk.v1') == 1


def test_the_answer_names_the_older_subprotocol_back():
    out = rename_response(ANSWER)
    assert b'Sec-WebSocket-Protocol: foxglove.websocket.v1\r\n\r\n' in out
    assert b'foxglove.sdk.v1' not in out and b'sec-websocket-accept: s3pPL' in out
    refused = b'HTTP/1.1 400 Bad Request\r\ncontent-length: 0\r\n\r\n'
    assert rename_response(refused) == refused


def test_front_passes_frames_through_after_renaming():
    """A stand-in backend records the head it got and echoes everything after it."""
    backend = socket.create_server(('127.0.0.1', 0))
    got = {}

    def serve():
        conn, _ = backend.accept()
        buf = b''
        while b'\r\n\r\n' not in buf:
            buf += conn.recv(4096)
        got['head'], rest = buf.split(b'\r\n\r\n', 1)
        conn.sendall(ANSWER + rest)
        while data := conn.recv(4096):
            conn.sendall(data)
        conn.close()

    threading.Thread(target=serve, daemon=True).start()
    front = SubprotocolFront('127.0.0.1', 0)
    front.serve(backend.getsockname()[1])
    try:
        c = socket.create_connection(('127.0.0.1', front.port), timeout=5)
        c.sendall(_req(b'foxglove.websocket.v1') + b'early')
        buf = b''
        while buf.count(b'\r\n\r\n') < 1 or not buf.endswith(b'early'):
            buf += c.recv(4096)
        head, rest = buf.split(b'\r\n\r\n', 1)
        assert b'Sec-WebSocket-Protocol: foxglove.websocket.v1' in head and rest == b'early'
        assert b'Sec-WebSocket-Protocol: foxglove.sdk.v1' in got['head']
        frame = bytes(range(256)) * 40
        c.sendall(frame)
        back = b''
        while len(back) < len(frame):
            back += c.recv(65536)
        assert back == frame
        c.close()
    finally:
        front.close()
        backend.close()
