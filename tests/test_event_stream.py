"""``ralpmr.event_stream``: the stdlib WebSocket client of Prefect's ``/api/events/out``.

A scripted peer on a loopback port speaks the server's side of RFC 6455 (unmasked frames, as
a server sends) and Prefect's protocol; the real Prefect server is exercised in
``tests/faults/test_server_path.py``.
"""

from __future__ import annotations

import base64
import hashlib
import json
import socket
import struct
import threading
import time

import pytest

from ralpmr.event_stream import (
    EventStream,
    EventStreamClosed,
    deployment_runs_filter,
    flow_run_filter,
    open_window,
)

GUID = "258EAFA5-E914-47DA-95CA-C5AB0DC85B11"


def frame(opcode: int, payload: bytes, fin: bool = True) -> bytes:
    n = len(payload)
    head = bytes([(0x80 if fin else 0) | opcode])
    if n < 126:
        head += bytes([n])
    elif n < 1 << 16:
        head += bytes([126]) + struct.pack("!H", n)
    else:
        head += bytes([127]) + struct.pack("!Q", n)
    return head + payload


def read_client_frame(conn: socket.socket) -> tuple[int, bytes]:
    def exactly(n):
        data = b""
        while len(data) < n:
            chunk = conn.recv(n - len(data))
            assert chunk, "client closed"
            data += chunk
        return data

    b0, b1 = exactly(2)
    assert b1 & 0x80, "a client must mask its frames"
    n = b1 & 0x7F
    if n == 126:
        n = struct.unpack("!H", exactly(2))[0]
    elif n == 127:
        n = struct.unpack("!Q", exactly(8))[0]
    mask = exactly(4)
    payload = bytes(b ^ mask[i % 4] for i, b in enumerate(exactly(n)))
    return b0 & 0x0F, payload


class Peer:
    """One WebSocket connection served from a script: ``script(conn, received)`` after the handshake."""

    def __init__(self, script, *, accept_key_ok: bool = True, auth_answer: dict | None = None):
        self.script, self.accept_key_ok = script, accept_key_ok
        self.auth_answer = auth_answer if auth_answer is not None else {"type": "auth_success"}
        self.received: list[tuple[int, bytes]] = []
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.url = f"http://127.0.0.1:{self.sock.getsockname()[1]}/api"
        self.request = b""
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        conn, _ = self.sock.accept()
        with conn:
            while b"\r\n\r\n" not in self.request:
                self.request += conn.recv(4096)
            key = next(
                line.split(b":", 1)[1].strip()
                for line in self.request.split(b"\r\n")
                if line.lower().startswith(b"sec-websocket-key")
            )
            accept = base64.b64encode(hashlib.sha1(key + GUID.encode()).digest()).decode()
            if not self.accept_key_ok:
                accept = "wrong"
            conn.sendall(
                f"HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                f"Sec-WebSocket-Accept: {accept}\r\nSec-WebSocket-Protocol: prefect\r\n\r\n".encode()
            )
            if not self.accept_key_ok:
                return
            self.received.append(read_client_frame(conn))  # auth
            conn.sendall(frame(0x1, json.dumps(self.auth_answer).encode()))
            if self.auth_answer.get("type") != "auth_success":
                return
            self.received.append(read_client_frame(conn))  # filter
            self.script(conn, self.received)

    def close(self) -> None:
        self.sock.close()


def event_message(name: str, **extra) -> bytes:
    return json.dumps({"type": "event", "event": {"event": name, **extra}}).encode()


def test_handshake_sends_auth_then_the_filter_without_backfill():
    done = threading.Event()
    peer = Peer(lambda conn, rx: done.wait(5))
    try:
        with EventStream(peer.url, {"event": {"prefix": ["x."]}}):
            pass
        done.set()
        peer.thread.join(5)
        assert b"GET /api/events/out HTTP/1.1" in peer.request
        assert b"Sec-WebSocket-Protocol: prefect" in peer.request
        (op_auth, auth), (op_filter, flt) = peer.received[:2]
        assert (op_auth, op_filter) == (0x1, 0x1)
        assert json.loads(auth)["type"] == "auth"
        assert json.loads(flt) == {"type": "filter", "filter": {"event": {"prefix": ["x."]}}, "backfill": False}
    finally:
        peer.close()


def test_events_arrive_in_order_through_pings_fragments_and_long_frames():
    big = "y" * 70_000  # a 64-bit length frame

    def script(conn, rx):
        conn.sendall(frame(0x9, b"hi"))  # ping: the client must answer with a pong
        conn.sendall(frame(0x1, event_message("a.one")))
        msg = event_message("a.two")
        conn.sendall(frame(0x1, msg[:10], fin=False) + frame(0x0, msg[10:]))  # fragmented
        conn.sendall(frame(0x1, json.dumps({"type": "other"}).encode()))  # not an event: skipped
        conn.sendall(frame(0x1, event_message("a.three", payload={"blob": big})))
        rx.append(read_client_frame(conn))  # the pong (and then the close frame)
        rx.append(read_client_frame(conn))

    peer = Peer(script)
    try:
        with EventStream(peer.url, {}) as stream:
            names = [stream.next_event(5)["event"] for _ in range(3)]
        peer.thread.join(5)
        assert names == ["a.one", "a.two", "a.three"]
        assert (0xA, b"hi") in peer.received  # pong with the ping's payload
        assert peer.received[-1][0] == 0x8  # the client closes politely
    finally:
        peer.close()


def test_no_event_within_the_timeout_is_none_and_the_stream_goes_on():
    go = threading.Event()

    def script(conn, rx):
        go.wait(5)
        conn.sendall(frame(0x1, event_message("late")))
        time.sleep(0.5)

    peer = Peer(script)
    try:
        with EventStream(peer.url, {}) as stream:
            assert stream.next_event(0.05) is None
            go.set()
            assert stream.next_event(5)["event"] == "late"
    finally:
        peer.close()


def test_a_close_frame_ends_the_stream_with_its_reason():
    peer = Peer(lambda conn, rx: conn.sendall(frame(0x8, struct.pack("!H", 1013) + b"Event stream gap")))
    try:
        with EventStream(peer.url, {}) as stream, pytest.raises(EventStreamClosed, match="1013 Event stream gap"):
            stream.next_event(5)
    finally:
        peer.close()


def test_a_dropped_connection_ends_the_stream():
    peer = Peer(lambda conn, rx: None)  # the script returns: the peer closes the socket
    try:
        with EventStream(peer.url, {}) as stream, pytest.raises(EventStreamClosed):
            stream.next_event(5)
    finally:
        peer.close()


def test_refused_auth_and_a_wrong_accept_key_are_refusals():
    peer = Peer(lambda conn, rx: None, auth_answer={"type": "auth_failure", "reason": "bad token"})
    try:
        with pytest.raises(EventStreamClosed, match="refused"):
            EventStream(peer.url, {})
    finally:
        peer.close()
    peer = Peer(lambda conn, rx: None, accept_key_ok=False)
    try:
        with pytest.raises(EventStreamClosed, match="did not open an event stream"):
            EventStream(peer.url, {})
    finally:
        peer.close()


def test_nothing_listening_is_a_quick_refusal():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.monotonic()
    with pytest.raises(EventStreamClosed, match="does not answer"):
        EventStream(f"http://127.0.0.1:{port}/api", {})
    assert time.monotonic() - t0 < 5


def test_filters_name_the_run_or_the_deployment_and_stay_open_into_the_future():
    from datetime import datetime, timezone

    window = open_window()
    assert datetime.fromisoformat(window["until"]) > datetime.now(timezone.utc)
    f = flow_run_filter("abc")
    assert f["resource"] == {"id": ["prefect.flow-run.abc"]}
    assert "ralpmr." in f["event"]["prefix"] and "prefect.flow-run." in f["event"]["prefix"]
    d = deployment_runs_filter("dep")
    assert d["related"] == {"id": ["prefect.deployment.dep"]} and d["event"]["name"] == ["prefect.flow-run.Scheduled"]
