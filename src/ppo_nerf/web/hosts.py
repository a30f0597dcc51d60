"""Which ``Host`` a request may name: the bundle server's defence against DNS rebinding.

While ``ppo-nerf view`` or ``train --view`` runs, any page the user visits (evil.example) can
point its own name at 127.0.0.1 and then read our port as if it were its own origin: the browser
checks names, not addresses. What gives it away is the Host header (``evil.example:7007``), so a
request is served only where its Host (or an absolute-form target's authority, RFC 9112 3.2.2)
names this server:

- always: ``localhost``, ``127.0.0.1``, ``[::1]`` and the name and address the server was bound to;
- on a non-loopback bind (``--host 0.0.0.0`` or a LAN address) also any IP literal and this
  machine's host name (``gethostname()``, its first label, and that with ``.local`` for mDNS).
  An IP literal cannot be rebound: a page whose origin is ``http://192.168.1.5:7007`` was served
  by whatever answers at that address, so it is this server's own page, and that holds through
  NAT, port forwarding and containers, where the address the user typed is not one this machine
  can list (the standard library cannot enumerate interfaces anyway);
- a port, where given, must be the bound port: a Host with another port is foreign.

Names compare case-insensitively. A missing Host on HTTP/1.1, several Host lines or a malformed
value is a bad request (400, RFC 9112 3.2); a well-formed foreign one is refused (403).
"""

from __future__ import annotations

import ipaddress
import re
import socket

LOOPBACK_NAMES = frozenset({"localhost", "127.0.0.1", "::1"})
"""Names a loopback server always answers to (``::1`` is written ``[::1]`` in a Host)."""

_REG_NAME = re.compile(r"[a-z0-9._~-]+")
"""The characters of a host name this server accepts (RFC 3986 reg-name, less escapes and sub-delims)."""


def parse_authority(value: str) -> tuple[str, int | None] | None:
    """``host[:port]`` as ``(lower-case name, port or None)``, IPv6 without brackets; None where malformed.

    IPv6 literals must be bracketed (``[::1]:7007``) and are compared in their compressed form;
    userinfo (``user@host``), empty names and ports outside 1-65535 are malformed.
    """
    value = value.strip(" \t").lower()
    if value.startswith("["):
        name, bracket, rest = value[1:].partition("]")
        try:
            name = str(ipaddress.IPv6Address(name)) if bracket else ""
        except ValueError:
            return None
    else:
        name, colon, rest = value.partition(":")
        rest = colon + rest
        if not _REG_NAME.fullmatch(name):
            return None
    if not name:
        return None
    if not rest or rest == ":":  # "host:" is allowed by RFC 3986: the default port
        return name, None
    digits = rest[1:]
    if rest[0] != ":" or not (digits.isascii() and digits.isdigit()) or not 0 < int(digits) < 65536:
        return None
    return name, int(digits)


def _ip(name: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address | None:
    try:
        address = ipaddress.ip_address(name)
    except ValueError:
        return None
    return getattr(address, "ipv4_mapped", None) or address  # "::ffff:127.0.0.1" is IPv4


class HostPolicy:
    """The Host names one bound server answers to (module docstring); ``status`` judges a request."""

    def __init__(self, bound_name: str, bound_address: str, port: int) -> None:
        address = _ip(bound_address)
        self.port = port
        self.loopback = address is not None and address.is_loopback
        names = set(LOOPBACK_NAMES) | {bound_name.lower(), bound_address.lower()}
        if address is not None:
            names.add(str(address))
        if not self.loopback:
            machine = socket.gethostname().lower()  # no DNS: gethostname() reads the kernel's name
            short = machine.split(".")[0]
            names |= {machine, short, short + ".local"}
        self.names = frozenset(n for n in names if n)

    def allows(self, name: str, port: int | None) -> bool:
        """Whether a parsed authority (``parse_authority``) names this server."""
        if port is not None and port != self.port:
            return False
        address = _ip(name)
        if address is None:
            return name in self.names
        return not self.loopback or str(address) in self.names

    def status(self, hosts: list[str], target_authority: str | None, http11: bool) -> int:
        """200 where the request may be served, else 400 or 403.

        ``hosts`` are the request's Host values, ``target_authority`` the authority of an
        absolute-form target (which then counts instead of the Host, RFC 9112 3.2.2).
        """
        if len(hosts) > 1 or (http11 and not hosts):
            return 400
        checked = [a for a in (*hosts, target_authority) if a is not None]
        parsed = [parse_authority(a) for a in checked]
        if None in parsed:
            return 400
        if parsed and not self.allows(*parsed[-1]):  # the target's authority, where there is one
            return 403
        return 200
