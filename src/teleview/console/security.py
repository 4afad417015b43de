"""Who may talk to the console.

Three checks, on every HTTP request and every WebSocket handshake:

- **Host.** The ``Host`` header must name this server: an IP address it listens on (any address for a wildcard
  bind), ``localhost``, this machine's name when bound beyond loopback, or a name the user allowed
  (``--allow-host``). A page on another site whose name was made to resolve to 127.0.0.1 (DNS rebinding) is refused.
- **Origin.** When the request carries an ``Origin`` (browsers send one on every WebSocket and every cross-site
  request), it must be this server's own page: ``http://`` or ``https://``, an allowed host, this server's port
  (any port for a name the user allowed, e.g. behind a proxy). A page from anywhere else cannot open the control
  socket, even on loopback.
- **Token.** Any bind beyond loopback also requires a token, as ``?token=...`` (first page load, WebSocket URL),
  an ``Authorization: Bearer ...`` header, or the ``teleview_token`` cookie the server sets after a valid query
  token, so the page's own static requests carry it.
"""

from __future__ import annotations

import hmac
import ipaddress
import secrets
import socket
from dataclasses import dataclass, field
from urllib.parse import urlsplit

__all__ = ["is_loopback", "make_token", "token_matches", "COOKIE", "AccessPolicy"]

COOKIE = "teleview_token"
_LOCAL_NAMES = ("localhost", "ip6-localhost")


def is_loopback(host: str) -> bool:
    """True for 127.0.0.0/8, ::1 and 'localhost'."""
    if host in _LOCAL_NAMES:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def make_token() -> str:
    return secrets.token_urlsafe(24)


def token_matches(expected: str | None, given: str | None) -> bool:
    """Constant-time comparison; with no expected token everything matches."""
    if expected is None:
        return True
    if not given:
        return False
    return hmac.compare_digest(expected.encode(), given.encode())


def _split_host(value: str) -> tuple[str, int | None] | None:
    """``name[:port]`` or ``[v6][:port]`` as (lower-case name without brackets, port); None when malformed."""
    if not value or len(value) > 255 or any(c.isspace() or ord(c) < 0x21 or c in "/?#@\\" for c in value):
        return None
    try:
        parts = urlsplit("//" + value)
        return (parts.hostname or "", parts.port)
    except ValueError:
        return None


def _ip(name: str):
    try:
        return ipaddress.ip_address(name)
    except ValueError:
        return None


@dataclass
class AccessPolicy:
    """The Host and Origin rules of a server bound to ``bind_host``:``port``; ``allow_hosts`` are extra names the
    user trusts (a DNS name of this machine, a reverse proxy's name)."""

    bind_host: str
    port: int
    allow_hosts: tuple[str, ...] = ()
    _names: set[str] = field(init=False, default_factory=set)

    def __post_init__(self) -> None:
        self._names = {h.strip().lower().strip("[]") for h in self.allow_hosts if h.strip()}
        if not is_loopback(self.bind_host):
            for name in (socket.gethostname(), socket.getfqdn()):
                if name:
                    self._names.add(name.lower())

    def _bind_ip(self):
        return _ip(self.bind_host.strip("[]"))

    def host_allowed(self, name: str) -> bool:
        """May a request addressed to host ``name`` (no port, no brackets) be answered?"""
        name = name.lower().rstrip(".")
        if name in _LOCAL_NAMES or name in self._names:
            return True
        ip = _ip(name)
        if ip is None:
            return False  # a DNS name nobody allowed: possibly rebound to this machine
        bind = self._bind_ip()
        if bind is None:  # bound by name (localhost): loopback addresses
            return ip.is_loopback
        if bind.is_unspecified:
            return True
        return ip == bind or ip.is_loopback

    def check_host(self, header: str | None) -> tuple[int, str] | None:
        """None when the ``Host`` header is acceptable, else (HTTP status, why not): 400 when it is missing or
        malformed, 403 when it names a host that is not allowed."""
        if header is None:
            return 400, "the request has no Host header"
        parts = _split_host(header)
        if parts is None:
            return 400, f"malformed Host header {header[:80]!r}"
        if not self.host_allowed(parts[0]):
            name = parts[0][:80]
            return 403, f"host {name!r} is not allowed here (start with --allow-host {name} to allow it)"
        return None

    def check_origin(self, origin: str | None) -> str | None:
        """None when ``origin`` (the ``Origin`` header, absent for non-browser clients) is this server's page."""
        if origin is None:
            return None
        try:
            parts = urlsplit(origin)
            port = parts.port
        except ValueError:
            return f"malformed Origin {origin[:80]!r}"
        name = (parts.hostname or "").lower()
        if parts.scheme not in ("http", "https") or not name or parts.path not in ("", "/"):
            return f"origin {origin[:80]!r} is not a page of this server"
        if port is None:
            port = 443 if parts.scheme == "https" else 80
        if name in self._names:
            return None
        if not self.host_allowed(name) or port != self.port:
            return f"origin {origin[:80]!r} is not a page of this server"
        return None
