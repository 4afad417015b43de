"""Which local address a node's sockets bind to: only the ones its topology (or its caller) names, never every
interface by accident.

Receivers bind to the address their stream names (``Link.host``); senders send from the address of their own host
(or, on a host with several interfaces, from the one the routing table reaches their receivers through); a caller
without a topology gets the address the routing table would send from (127.0.0.1 for loopback peers).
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
    "sender_address",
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


def _route_source(host: str) -> str | None:
    """The local address the routing table sends from to ``host`` (None: no route)."""
    try:
        with socket.socket(family(host), socket.SOCK_DGRAM) as s:
            s.connect((host, 9))  # no packet is sent: connect() on UDP only picks the route
            return s.getsockname()[0]
    except OSError:
        return None


def _interface_of(address: str) -> str | None:
    """The interface that holds ``address`` (a loopback address: the interface whose loopback network holds it)."""
    import psutil

    try:
        ip = ipaddress.ip_address(address)
    except ValueError:
        return None
    for name, addrs in psutil.net_if_addrs().items():
        for a in addrs:
            if a.family not in (socket.AF_INET, socket.AF_INET6):
                continue
            mine = ipaddress.ip_address(a.address.split("%")[0])
            if mine == ip:
                return name
            if ip.is_loopback and mine.is_loopback and mine.version == ip.version and a.netmask:
                if ip in ipaddress.ip_network(f"{mine}/{a.netmask}", strict=False):
                    return name
    return None


def source_address(hosts: Iterable[str]) -> str:
    """The local address this machine sends from to every one of ``hosts`` (the routing table's choice;
    127.0.0.1 for loopback peers). When the peers are reached from different addresses (or one has no route), the
    unspecified address of their family."""
    return sender_address(None, hosts)


def sender_address(own: str | None, peers: Iterable[str]) -> str:
    """The local address a sender's sockets bind to, to send to ``peers`` and hear back from them.

    ``own`` (the node's address, its host's in a topology) when every peer is reached over the interface that holds
    it (also a loopback alias such as 127.0.0.2), or when it is the unspecified address (every interface, asked for).
    Else (a host with several interfaces, a peer behind another one) the address the routing table sends from to
    the peers, when that is one address; else ``own``, or without it the unspecified address."""
    peers = list(peers)
    if own is not None and is_unspecified(own):
        return own
    sources = [_route_source(h) for h in peers]
    if own is not None and sources and None not in sources:
        own_if = _interface_of(own)
        if own_if is not None and all(_interface_of(src) == own_if for src in sources):
            return own
    if sources and None not in sources and len(set(sources)) == 1:
        return sources[0]
    if own is not None:
        return own
    return "::" if peers and family(peers[0]) == socket.AF_INET6 else "0.0.0.0"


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
