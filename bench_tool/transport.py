"""Transport policy shared by the bench tool and the emulator: loopback only by
default, and the shared secret of the remote bus.

One implementation for both sides (the emulator imports it; this module
imports nothing from ``ecu_emulator`` and nothing but the standard library, so
the bench tool keeps its rule of depending on the DBC and python-can only).

Loopback-only rules (DESIGN.md, "Transports"): without ``allow_non_loopback``

- ``udp_multicast`` needs ``hop_limit=0`` (python-can's default hop limit of 1
  would put frames on the local network, where another emulator or a real ECU
  on the same group would take them);
- a ``remote`` bus or server address must resolve to loopback addresses only.

The remote bus's shared secret (``--serve-remote-token`` /
``--serve-remote-token-file`` on the emulator) is presented by a client in
the WebSocket upgrade request, in any of these forms:

- the URL query ``ws://127.0.0.1:54701/?token=SECRET`` (browsers, scripts);
- a header ``Authorization: Bearer SECRET`` or ``X-Can-Token: SECRET``;
- the URL path ``ws://127.0.0.1:54701/token/SECRET``: python-can-remote 0.3's
  own client (``can.Bus(interface="remote", channel=URL)``) sends only the
  path of its URL and drops the query, so this is the form it can use.
  :func:`client_channel` turns the query form into this one, which is what
  the bench tool does before opening a ``remote`` bus.
"""

from __future__ import annotations

import hmac
import ipaddress
import os
import socket
import stat
from pathlib import Path
from urllib.parse import parse_qs, quote, unquote, urlencode, urlsplit, urlunsplit

#: URL path prefix that carries the token for clients that drop the query.
TOKEN_PATH_PREFIX = "/token/"


class TransportPolicyError(ValueError):
    """A bus configuration the loopback-only policy refuses; the message says how to allow it."""


def is_loopback(host: str) -> bool:
    """True if every IPv4 address ``host`` resolves to is a loopback address."""
    try:
        infos = socket.getaddrinfo(host, None, family=socket.AF_INET)
    except socket.gaierror:
        return False
    addresses = {info[4][0] for info in infos}
    return bool(addresses) and all(ipaddress.ip_address(a).is_loopback for a in addresses)


def check_loopback_bus(config: dict, allow_non_loopback: bool = False) -> None:
    """Refuse a python-can bus configuration whose frames could leave this host.

    :param config: the effective bus configuration (``interface``, ``channel``,
        extra keyword arguments such as ``hop_limit``).
    :param allow_non_loopback: the user's explicit ``--allow-non-loopback``.
    :raises TransportPolicyError: with the option that would allow it.
    """
    if allow_non_loopback:
        return
    interface = config.get("interface")
    if interface == "udp_multicast":
        hop_limit = config.get("hop_limit")
        if hop_limit is None or int(hop_limit) != 0:
            raise TransportPolicyError("udp_multicast must stay on this host: add --bus-kwargs "
                                       "hop_limit=0 (or --allow-non-loopback)")
    elif interface == "remote":
        channel = str(config.get("channel") or "")
        host = urlsplit(channel if "://" in channel else "ws://" + channel).hostname or ""
        if not is_loopback(host):
            raise TransportPolicyError(f"remote bus {channel!r} is not on a loopback address; "
                                       "add --allow-non-loopback to reach it over the network")


def read_token_file(path: str | os.PathLike) -> str:
    """The token in ``path`` (first line, stripped), which only its owner may read.

    :raises TransportPolicyError: unreadable, empty, or readable by group or others.
    """
    path = Path(path)
    try:
        mode = path.stat().st_mode
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise TransportPolicyError(f"token file {path}: {exc.strerror or exc}") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise TransportPolicyError(f"token file {path} is readable by others "
                                   f"(mode {stat.S_IMODE(mode):o}); chmod 600 it")
    token = text.strip().splitlines()[0].strip() if text.strip() else ""
    if not token:
        raise TransportPolicyError(f"token file {path} is empty")
    return token


def token_of_request(path: str, headers) -> str | None:
    """The token a WebSocket upgrade request presents (None if none).

    :param path: the request target (path and query).
    :param headers: the request headers (``email.message.Message``-like ``get``).
    """
    auth = headers.get("Authorization") or ""
    if auth.lower().startswith("bearer "):
        return auth[7:].strip()
    if headers.get("X-Can-Token"):
        return headers.get("X-Can-Token").strip()
    parts = urlsplit(path)
    if parts.path.startswith(TOKEN_PATH_PREFIX):
        return unquote(parts.path[len(TOKEN_PATH_PREFIX):].rstrip("/"))
    values = parse_qs(parts.query).get("token")
    return values[0] if values else None


def token_matches(presented: str | None, expected: str) -> bool:
    """Constant-time comparison of a presented token with the expected one."""
    return presented is not None and hmac.compare_digest(presented.encode(), expected.encode())


def client_channel(url: str, token: str | None = None) -> str:
    """The ``remote`` channel URL python-can-remote's client can open, with the
    token (from ``token`` or the URL's ``?token=``) moved into the path."""
    parts = urlsplit(url if "://" in url else "ws://" + url)
    query = parse_qs(parts.query)
    token = token or (query.pop("token", [None])[0])
    if not token:
        return url
    path = TOKEN_PATH_PREFIX + quote(token, safe="")
    return urlunsplit((parts.scheme, parts.netloc, path, urlencode(query, doseq=True), ""))
