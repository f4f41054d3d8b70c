"""The live view's front door: both names of the Foxglove WebSocket protocol (no ROS).

foxglove-sdk (like foxglove_bridge >= 3) serves the Foxglove WebSocket protocol under the
subprotocol name ``foxglove.sdk.v1`` and answers a client that offers only the earlier
name, ``foxglove.websocket.v1`` (older Foxglove, Lichtblick, roslibjs-foxglove), with
HTTP 400; the name is fixed inside the SDK.  The two names carry the same protocol (the
messages of the ws-protocol spec, which the SDK implements as its protocol v1), so
:class:`SubprotocolFront` listens where the user asked, hands every connection to the
SDK server bound to a loopback port, and renames in the upgrade handshake only: a client
that offers ``foxglove.websocket.v1`` and not ``foxglove.sdk.v1`` is presented to the
SDK as offering ``foxglove.sdk.v1``, and the answer names ``foxglove.websocket.v1`` back.
Everything after the handshake (the WebSocket frames) is passed through unchanged; a
client that offers ``foxglove.sdk.v1`` (or neither name) is passed through untouched, so
the SDK's own answer (its 400 included) reaches it as before.
"""

from __future__ import annotations

import socket
import threading
import time

SDK_SUBPROTOCOL = 'foxglove.sdk.v1'
LEGACY_SUBPROTOCOL = 'foxglove.websocket.v1'
SUBPROTOCOLS = (SDK_SUBPROTOCOL, LEGACY_SUBPROTOCOL)   # what the live view accepts
MAX_HEAD = 64 * 1024          # bytes of an HTTP upgrade request / response head
HANDSHAKE_TIMEOUT_S = 10.0    # a client that sends no complete head in time is dropped
_PROTOCOL_HEADER = b'sec-websocket-protocol'


def _read_head(sock: socket.socket) -> tuple[bytes, bytes] | None:
    """(head up to and including the blank line, bytes read after it); None when the peer
    closed first, the head is longer than MAX_HEAD or not complete within
    HANDSHAKE_TIMEOUT_S."""
    buf = b''
    end = time.monotonic() + HANDSHAKE_TIMEOUT_S
    while b'\r\n\r\n' not in buf:
        left = end - time.monotonic()
        if len(buf) > MAX_HEAD or left <= 0:
            return None
        sock.settimeout(left)
        chunk = sock.recv(4096)
        if not chunk:
            return None
        buf += chunk
    end = buf.index(b'\r\n\r\n') + 4
    return buf[:end], buf[end:]


def _offered(head: bytes) -> list[str]:
    """The subprotocols a request head offers (every Sec-WebSocket-Protocol line)."""
    out = []
    for line in head.split(b'\r\n')[1:]:
        name, sep, value = line.partition(b':')
        if sep and name.strip().lower() == _PROTOCOL_HEADER:
            out += [v.strip() for v in value.decode('latin-1').split(',') if v.strip()]
    return out


def _set_protocol(head: bytes, protocol: str) -> bytes:
    """head with its Sec-WebSocket-Protocol line(s) replaced by one naming protocol."""
    lines = head[:-4].split(b'\r\n')
    kept = [ln for ln in lines
            if ln.partition(b':')[0].strip().lower() != _PROTOCOL_HEADER]
    kept.append(b'Sec-WebSocket-Protocol: ' + protocol.encode('latin-1'))
    return b'\r\n'.join(kept) + b'\r\n\r\n'


def rename_request(head: bytes) -> tuple[bytes, bool]:
    """(request head for the SDK, whether the answer must be renamed back)."""
    offered = _offered(head)
    if SDK_SUBPROTOCOL in offered or LEGACY_SUBPROTOCOL not in offered:
        return head, False
    return _set_protocol(head, SDK_SUBPROTOCOL), True


def rename_response(head: bytes) -> bytes:
    """The SDK's answer with the subprotocol it chose named foxglove.websocket.v1."""
    if SDK_SUBPROTOCOL not in _offered(head):
        return head                          # refused (no subprotocol): as it is
    return _set_protocol(head, LEGACY_SUBPROTOCOL)


class SubprotocolFront:
    """Listen on (host, port); once :meth:`serve` names the SDK server's loopback port,
    pass every connection to it, renaming the subprotocol of the handshake as the module
    says.

    ``port`` 0 picks a free port (``self.port`` says which); a port in use raises
    OSError here, before the SDK server is started.  ``close()`` stops listening and ends
    every connection."""

    def __init__(self, host: str, port: int):
        self._backend: tuple[str, int] | None = None
        self._ready = threading.Event()
        self._sock = socket.create_server((host, int(port)), family=(
            socket.AF_INET6 if ':' in host else socket.AF_INET))
        self.port = self._sock.getsockname()[1]
        self._conns: set[socket.socket] = set()
        self._lock = threading.Lock()
        self._closed = False
        threading.Thread(target=self._accept, name='ws-front', daemon=True).start()

    def serve(self, backend_port: int) -> None:
        """Start passing connections to the SDK server on 127.0.0.1:backend_port."""
        self._backend = ('127.0.0.1', int(backend_port))
        self._ready.set()

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self._sock.accept()
            except OSError:
                return                       # closed
            threading.Thread(target=self._serve, args=(client,), daemon=True).start()

    def _track(self, *socks) -> bool:
        with self._lock:
            if self._closed:
                return False
            self._conns.update(socks)
            return True

    def _serve(self, client: socket.socket) -> None:
        backend = None
        try:
            got = _read_head(client)
            if got is None:
                return
            head, rest = got
            head, renamed = rename_request(head)
            if not self._ready.wait(HANDSHAKE_TIMEOUT_S) or self._backend is None:
                return
            backend = socket.create_connection(self._backend, timeout=HANDSHAKE_TIMEOUT_S)
            if not self._track(client, backend):
                return
            backend.sendall(head + rest)
            if renamed:
                answer = _read_head(backend)
                if answer is None:
                    return
                client.sendall(rename_response(answer[0]) + answer[1])
            client.settimeout(None)
            backend.settimeout(None)
            pump = threading.Thread(target=_pipe, args=(backend, client), daemon=True)
            pump.start()
            _pipe(client, backend)
            pump.join()
        except OSError:
            pass                             # a peer went away: nothing to keep
        finally:
            for s in (client, backend):
                if s is not None:
                    with self._lock:
                        self._conns.discard(s)
                    s.close()

    def close(self) -> None:
        self._ready.set()
        with self._lock:
            self._closed = True
            conns, self._conns = list(self._conns), set()
        self._sock.close()
        for s in conns:
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass


def _pipe(src: socket.socket, dst: socket.socket) -> None:
    """Copy src -> dst until src ends; then end dst's sending side."""
    try:
        while True:
            data = src.recv(65536)
            if not data:
                break
            dst.sendall(data)
    except OSError:
        pass
    try:
        dst.shutdown(socket.SHUT_WR)
    except OSError:
        pass
