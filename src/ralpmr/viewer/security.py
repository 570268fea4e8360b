"""Who may see the viewer: loopback freely, anyone else only with the access token; TLS for headsets.

Model: ``ralpmr view`` listens on 127.0.0.1 by default, where only this
workstation can reach it.  Listening on another address (a headset on the OR
network) needs ``--tls`` (WebXR requires a secure context; localhost is one,
an IP address is not) and prints an access token once at start.  A request
from anything but loopback must carry the token (``?token=`` on the first
visit, then an HttpOnly cookie, or ``Authorization: Bearer``); without it the
answer is 401 with no content.
"""

from __future__ import annotations

import datetime
import hmac
import ipaddress
import os
import secrets
import socket
from pathlib import Path

__all__ = ["is_loopback", "new_token", "TokenGate", "ensure_self_signed_certificate", "COOKIE"]

COOKIE = "ralpmr_viewer_token"


def is_loopback(host: str | None) -> bool:
    """True for a loopback address (127.0.0.0/8, ::1) or ``localhost``."""
    if not host:
        return False
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.split("%")[0]).is_loopback
    except ValueError:
        return False


def new_token() -> str:
    """A fresh random access token (URL-safe, 128 bits)."""
    return secrets.token_urlsafe(16)


class TokenGate:
    """ASGI middleware: loopback clients pass; others need *token* (none configured: nobody else passes)."""

    def __init__(self, app, token: str | None, *, secure_cookie: bool = True) -> None:
        self.app = app
        self.token = token
        self.secure_cookie = secure_cookie

    def _presented(self, scope) -> tuple[str | None, bool]:
        from urllib.parse import parse_qs

        query = parse_qs(scope.get("query_string", b"").decode("latin-1"))
        if "token" in query:
            return query["token"][0], True
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        auth = headers.get("authorization", "")
        if auth.lower().startswith("bearer "):
            return auth[7:].strip(), False
        for part in headers.get("cookie", "").split(";"):
            name, _, value = part.strip().partition("=")
            if name == COOKIE:
                return value, False
        return None, False

    async def __call__(self, scope, receive, send):
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        client = (scope.get("client") or (None, None))[0]
        if is_loopback(client):
            return await self.app(scope, receive, send)
        given, from_query = self._presented(scope)
        if self.token is None or given is None or not hmac.compare_digest(given, self.token):
            from starlette.responses import PlainTextResponse

            return await PlainTextResponse("401 unauthorized: open the link with the access token", status_code=401)(
                scope, receive, send
            )
        if not from_query:
            return await self.app(scope, receive, send)
        cookie = f"{COOKIE}={self.token}; Path=/; HttpOnly; SameSite=Strict"
        cookie += "; Secure" if self.secure_cookie else ""

        async def send_with_cookie(message):
            if message["type"] == "http.response.start":
                message = dict(message)
                message["headers"] = list(message.get("headers", [])) + [(b"set-cookie", cookie.encode("latin-1"))]
            await send(message)

        return await self.app(scope, receive, send_with_cookie)


def ensure_self_signed_certificate(folder: str | os.PathLike, host: str) -> tuple[Path, Path]:
    """``(cert.pem, key.pem)`` in *folder* for *host*: created once, reused while it covers *host* and is valid.

    The certificate names *host* (IP address or DNS name), this machine's host
    name, ``localhost`` and 127.0.0.1; a headset's browser shows a warning the
    first time, which is accepted once per device.
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    from ..io.atomic import atomic_write_bytes

    folder = Path(folder)
    cert_path, key_path = folder / "cert.pem", folder / "key.pem"
    now = datetime.datetime.now(datetime.timezone.utc)
    names = {host, socket.gethostname(), "localhost", "127.0.0.1"}
    if cert_path.is_file() and key_path.is_file():
        try:
            cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
            san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
            have = {str(v) for v in san.get_values_for_type(x509.DNSName)} | {
                str(v) for v in san.get_values_for_type(x509.IPAddress)
            }
            if names <= have and cert.not_valid_after_utc > now + datetime.timedelta(days=1):
                return cert_path, key_path
        except (ValueError, x509.ExtensionNotFound):
            pass
    key = ec.generate_private_key(ec.SECP256R1())
    alt: list[x509.GeneralName] = []
    for n in sorted(names):
        try:
            alt.append(x509.IPAddress(ipaddress.ip_address(n)))
        except ValueError:
            alt.append(x509.DNSName(n))
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "ralpmr viewer")])
    cert = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=825))
        .add_extension(x509.SubjectAlternativeName(alt), critical=False)
        .sign(key, hashes.SHA256())
    )
    folder.mkdir(parents=True, exist_ok=True)
    old = os.umask(0o077)  # the key is readable by this user only
    try:
        atomic_write_bytes(
            key_path,
            key.private_bytes(
                serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
            ),
        )
    finally:
        os.umask(old)
    atomic_write_bytes(cert_path, cert.public_bytes(serialization.Encoding.PEM))
    return cert_path, key_path
