"""Which local address a node's sockets bind to: only the ones its topology (or its caller) names, never every
interface by accident.

Receivers bind to the address their stream names (``Link.host``); senders send from the address of their own host;
a caller without a topology gets the address the routing table would send from (127.0.0.1 for loopback peers).
"""

from __future__ import annotations

import ipaddress
import socket
from collections.abc import Iterable

__all__ = [
    "family",
    "is_unspecified",
    "is_local",
    "local_addresses",
    "source_address",
    "udp_socket",
    "url_host",
]


def family(host: str) -> int:
    """AF_INET6 for an IPv6 literal, else AF_INET."""
    try:
        return socket.AF_INET6 if ipaddress.ip_address(host).version == 6 else socket.AF_INET
    except ValueError:
        return socket.AF_INET


def is_unspecified(host: str) -> bool:
    """0.0.0.0 or :: (every interface: what a user asks for explicitly, never a default here)."""
    try:
        return ipaddress.ip_address(host).is_unspecified
    except ValueError:
        return False


def local_addresses() -> set[str]:
    """The addresses of this machine's interfaces (in this network namespace)."""
    import psutil

    return {
        a.address.split("%")[0]
        for addrs in psutil.net_if_addrs().values()
        for a in addrs
        if a.family in (socket.AF_INET, socket.AF_INET6)
    }


def is_local(host: str) -> bool:
    """Whether a socket can bind to ``host`` here: loopback, unspecified, or an interface address."""
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        return False
    return ip.is_loopback or ip.is_unspecified or ip.is_multicast or str(ip) in local_addresses()


def source_address(hosts: Iterable[str]) -> str:
    """The local address this machine sends from to every one of ``hosts`` (the routing table's choice;
    127.0.0.1 for loopback peers). When the peers are reached from different addresses (or none is known), the
    unspecified address of their family."""
    found: set[str] = set()
    fam = socket.AF_INET
    for h in hosts:
        fam = family(h)
        try:
            with socket.socket(fam, socket.SOCK_DGRAM) as s:
                s.connect((h, 9))  # no packet is sent: connect() on UDP only picks the route
                found.add(s.getsockname()[0])
        except OSError:
            found.add("")
    if len(found) == 1 and "" not in found:
        return found.pop()
    return "::" if fam == socket.AF_INET6 else "0.0.0.0"


def udp_socket(bind_host: str, port: int = 0) -> socket.socket:
    """A UDP socket bound to ``bind_host:port`` (a multicast group address binds the unspecified address: packets
    are sent from it, not received)."""
    fam = family(bind_host)
    try:
        if ipaddress.ip_address(bind_host).is_multicast:
            bind_host = "::" if fam == socket.AF_INET6 else "0.0.0.0"
    except ValueError:
        pass
    s = socket.socket(fam, socket.SOCK_DGRAM)
    try:
        s.bind((bind_host, port))
    except OSError as exc:
        s.close()
        raise OSError(exc.errno, f"cannot bind a UDP socket to {bind_host}:{port}: {exc.strerror}") from None
    return s


def url_host(host: str) -> str:
    """``host`` as it goes into a URI (IPv6 literals in brackets)."""
    return f"[{host}]" if family(host) == socket.AF_INET6 else host
