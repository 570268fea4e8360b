"""The Prefect server's event stream (``/api/events/out``) over a WebSocket, standard library only.

``ralpmr capture --via-server`` must start fast (no Prefect, no numpy import), yet wait on its
flow run's events rather than poll.  This is the smallest WebSocket client (RFC 6455) that
speaks Prefect's subscription protocol: ``auth`` → ``auth_success`` → ``filter`` → a stream of
``{"type": "event", "event": {...}}`` messages.  ``ralpmr serve`` uses it too, to be woken the
moment a run of its capture deployment is created.

Only what that needs is here: one text message at a time, pings answered, close frames
honoured, fragmented messages joined; ``https`` API URLs use TLS.  Anything else the server does
ends the stream with :class:`EventStreamClosed`, and the callers fall back to reading the API.
"""

from __future__ import annotations

import base64
import contextlib
import hashlib
import json
import os
import socket
import struct
import time
from datetime import datetime, timedelta, timezone
from urllib.parse import urlsplit

from .errors import RalpmrError

#: the GUID of RFC 6455 section 1.3, hashed with the client's key into the server's accept key
_WS_GUID = "258EAFA5-E914-47DA-95CA-C5AB0DC85B11"
_TEXT, _CLOSE, _PING, _PONG, _CONTINUATION = 0x1, 0x8, 0x9, 0xA, 0x0


class EventStreamClosed(RalpmrError):
    """The event stream could not be opened or ended (the caller falls back to the REST API)."""


def open_window(lookback_s: float = 60.0, ahead_days: float = 7.0) -> dict:
    """An ``occurred`` filter open into the future (the server's default ends *now*, at subscription)."""
    now = datetime.now(timezone.utc)
    return {
        "since": (now - timedelta(seconds=lookback_s)).isoformat(),
        "until": (now + timedelta(days=ahead_days)).isoformat(),
    }


def flow_run_filter(flow_run_id: str, prefixes: tuple[str, ...] = ("prefect.flow-run.", "ralpmr.")) -> dict:
    """Events whose resource is the flow run *flow_run_id* (its state changes and ralpmr's own)."""
    return {
        "occurred": open_window(),
        "event": {"prefix": list(prefixes)},
        "resource": {"id": [f"prefect.flow-run.{flow_run_id}"]},
    }


def deployment_runs_filter(deployment_id: str, event_names: tuple[str, ...] = ("prefect.flow-run.Scheduled",)) -> dict:
    """State-change events (default: a new scheduled run) of the flow runs of one deployment."""
    return {
        "occurred": open_window(),
        "event": {"name": list(event_names)},
        "related": {"id": [f"prefect.deployment.{deployment_id}"]},
    }


class EventStream:
    """A subscription to ``<api_url>/events/out`` with one event filter.

    Parameters
    ----------
    api_url
        The Prefect API URL (``http://host:port/api``; ``https`` works too).
    event_filter
        A Prefect ``EventFilter`` as JSON (see :func:`flow_run_filter`).
    timeout_s
        Seconds allowed for connecting and for the handshake.

    Raises
    ------
    EventStreamClosed
        The server refused the subscription or does not answer.
    """

    def __init__(self, api_url: str, event_filter: dict, *, timeout_s: float = 5.0):
        self._buf = bytearray()
        self._sock: socket.socket | None = None
        self._sock = self._connect(api_url, timeout_s)
        try:
            self._send_json(
                {
                    "type": "auth",
                    "token": os.environ.get("PREFECT_API_AUTH_STRING") or os.environ.get("PREFECT_API_KEY"),
                }
            )
            answer = self._next_message(time.monotonic() + timeout_s)
            if answer is None or json.loads(answer).get("type") != "auth_success":
                raise EventStreamClosed(f"the Prefect server at {api_url} refused the event subscription ({answer!r})")
            # no backfill: a subscriber waits on what happens next; what already happened it reads from the API
            self._send_json({"type": "filter", "filter": event_filter, "backfill": False})
        except (OSError, ValueError) as exc:
            self.close()
            raise EventStreamClosed(f"the event stream of {api_url} failed during the handshake ({exc})") from None
        except EventStreamClosed:
            self.close()
            raise

    # -- connection ---------------------------------------------------------------------------
    def _connect(self, api_url: str, timeout_s: float) -> socket.socket:
        parts = urlsplit(api_url.rstrip("/") + "/events/out")
        secure = parts.scheme in ("https", "wss")
        host, port = parts.hostname or "127.0.0.1", parts.port or (443 if secure else 80)
        try:
            sock = socket.create_connection((host, port), timeout=timeout_s)
            if secure:
                import ssl  # only for a remote server: TLS costs a loopback client ~15 ms of imports

                sock = ssl.create_default_context().wrap_socket(sock, server_hostname=host)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            key = base64.b64encode(os.urandom(16)).decode()
            request = (
                f"GET {parts.path} HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\n"
                f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
                "Sec-WebSocket-Protocol: prefect\r\n\r\n"
            )
            sock.sendall(request.encode())
            head = self._read_http_head(sock, time.monotonic() + timeout_s)
        except OSError as exc:
            raise EventStreamClosed(f"the event stream of {api_url} does not answer ({exc})") from None
        status = head.split(b"\r\n", 1)[0].decode(errors="replace")
        expected = base64.b64encode(hashlib.sha1((key + _WS_GUID).encode()).digest()).decode().lower()
        accepted = f"sec-websocket-accept: {expected}" in head.decode(errors="replace").lower()
        if " 101 " not in status + " " or not accepted:
            sock.close()
            raise EventStreamClosed(f"the Prefect server at {api_url} did not open an event stream ({status})")
        return sock

    def _read_http_head(self, sock: socket.socket, deadline: float) -> bytes:
        while b"\r\n\r\n" not in self._buf:
            sock.settimeout(max(0.01, deadline - time.monotonic()))
            chunk = sock.recv(4096)
            if not chunk:
                raise OSError("connection closed during the WebSocket handshake")
            self._buf += chunk
        head, _, rest = bytes(self._buf).partition(b"\r\n\r\n")
        self._buf = bytearray(rest)  # the server may already have sent its first frame
        return head

    def close(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            with contextlib.suppress(OSError):  # a broken connection needs no goodbye
                self._send_frame(_CLOSE, struct.pack("!H", 1000), sock)
            sock.close()

    def __enter__(self) -> EventStream:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- frames -------------------------------------------------------------------------------
    def _send_frame(self, opcode: int, payload: bytes, sock: socket.socket | None = None) -> None:
        sock = sock or self._sock
        if sock is None:
            raise EventStreamClosed("the event stream is closed")
        n = len(payload)
        header = bytes([0x80 | opcode])
        if n < 126:
            header += bytes([0x80 | n])
        elif n < 1 << 16:
            header += bytes([0x80 | 126]) + struct.pack("!H", n)
        else:
            header += bytes([0x80 | 127]) + struct.pack("!Q", n)
        mask = os.urandom(4)  # a client masks every frame (RFC 6455 5.3)
        masked = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
        sock.sendall(header + mask + masked)

    def _send_json(self, message: dict) -> None:
        self._send_frame(_TEXT, json.dumps(message).encode())

    def _frame_from_buffer(self) -> tuple[bool, int, bytes] | None:
        """``(fin, opcode, payload)`` of the first complete frame in the buffer, removed from it."""
        buf = self._buf
        if len(buf) < 2:
            return None
        fin, opcode, masked, n = bool(buf[0] & 0x80), buf[0] & 0x0F, bool(buf[1] & 0x80), buf[1] & 0x7F
        pos = 2
        if n in (126, 127):
            size = 2 if n == 126 else 8
            if len(buf) < pos + size:
                return None
            n = int.from_bytes(buf[pos : pos + size], "big")
            pos += size
        mask = b""
        if masked:  # servers don't mask, but the RFC lets a frame say so
            if len(buf) < pos + 4:
                return None
            mask, pos = bytes(buf[pos : pos + 4]), pos + 4
        if len(buf) < pos + n:
            return None
        payload = bytes(buf[pos : pos + n])
        if mask:
            payload = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
        del buf[: pos + n]
        return fin, opcode, payload

    def _next_message(self, deadline: float) -> str | None:
        """The next text message, or None when *deadline* (monotonic) passes first."""
        parts: list[bytes] = []
        while True:
            frame = self._frame_from_buffer()
            if frame is None:
                if not self._receive(deadline):
                    return None
                continue
            fin, opcode, payload = frame
            if opcode == _PING:
                self._send_frame(_PONG, payload)
            elif opcode == _CLOSE:
                code = struct.unpack("!H", payload[:2])[0] if len(payload) >= 2 else 1005
                self.close()
                raise EventStreamClosed(
                    f"the server closed the event stream ({code} {payload[2:].decode(errors='replace')})".strip()
                )
            elif opcode in (_TEXT, _CONTINUATION):
                parts.append(payload)
                if fin:
                    return b"".join(parts).decode()
            # binary and pong frames carry nothing for a subscriber

    def _receive(self, deadline: float) -> bool:
        if self._sock is None:
            raise EventStreamClosed("the event stream is closed")
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return False
        self._sock.settimeout(remaining)
        try:
            chunk = self._sock.recv(65536)
        except TimeoutError:
            return False
        except OSError as exc:
            self.close()
            raise EventStreamClosed(f"the event stream broke ({exc})") from None
        if not chunk:
            self.close()
            raise EventStreamClosed("the server ended the event stream")
        self._buf += chunk
        return True

    def next_event(self, timeout_s: float | None = None) -> dict | None:
        """The next matching event (a Prefect ``Event`` as JSON), or None after *timeout_s* seconds.

        Raises
        ------
        EventStreamClosed
            The server closed the stream or the connection broke.
        """
        deadline = time.monotonic() + (1e9 if timeout_s is None else timeout_s)
        while True:
            message = self._next_message(deadline)
            if message is None:
                return None
            doc = json.loads(message)
            if doc.get("type") == "event":
                return doc.get("event") or {}
