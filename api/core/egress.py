"""Egress rules of webhooks: which URLs the service may call, and a connection pinned to the address
that was checked.

One validator (:func:`check_url`) serves every body that carries a ``webhook_url`` (the JSON bodies of
job-creating POSTs and the multipart animation upload) and the sender, which checks again at send
time. It refuses, by the host's *every* resolved address: loopback, private (RFC 1918, fc00::/7),
link-local (169.254/16, fe80::/10, cloud metadata services), CGNAT (100.64/10), multicast,
unspecified, reserved and other not globally routable ranges, and IPv6 forms that embed such an IPv4
address (v4-mapped ``::ffff:a.b.c.d``, v4-compatible ``::a.b.c.d``, 6to4, Teredo). Hosts written as
numbers in the forms ``inet_aton`` accepts (``2130706433``, ``0x7f.1``, ``127.1``, ``0177.0.0.1``) are
read as the address they denote, never handed to a resolver. Only http and https, no user info, at
most :data:`MAX_URL_LENGTH` characters.

``FITE_WEBHOOK_ALLOW_HOSTS`` names hosts allowed whatever they resolve to; ``FITE_WEBHOOK_ALLOW_PRIVATE``
(local development only) allows loopback, private, link-local and CGNAT addresses for every host.

:func:`pinned_client` connects to the address the check resolved (so a DNS answer that changes between
the check and the connection, "DNS rebinding", reaches nothing new), keeps the URL's host in the Host
header and in TLS's SNI and certificate check, and cuts every read and write at one wall-clock
deadline (a server that trickles one byte a second is cut at the deadline, not kept alive by it).
"""

from __future__ import annotations

import ipaddress
import re
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import httpcore
import httpx

IPAddress = ipaddress.IPv4Address | ipaddress.IPv6Address
Resolver = Callable[[str, int], list[str]]

MAX_URL_LENGTH = 2000  # what a job row keeps (jobs.webhook_url)
ACCEPTED = (
    f"an http:// or https:// URL of at most {MAX_URL_LENGTH} characters without user info whose host resolves "
    "only to public (globally routable) addresses; FITE_WEBHOOK_ALLOW_HOSTS names hosts allowed anyway"
)
_NAME = re.compile(r"^[a-z0-9]([a-z0-9-]{0,62})(\.[a-z0-9]([a-z0-9-]{0,62}))*$")
_NUMERIC_PART = re.compile(r"^(0[xX][0-9a-fA-F]*|0[0-7]*|[1-9][0-9]*)$")
_CGNAT = ipaddress.ip_network("100.64.0.0/10")
# classes a development setup may reach with FITE_WEBHOOK_ALLOW_PRIVATE (never multicast, unspecified, reserved)
PRIVATE_CLASSES = ("loopback", "private", "link-local", "CGNAT (shared address space)")


class EgressRefused(ValueError):
    """A URL the service will not call: ``problem`` says why (naming the address class), ``accepted`` what
    would be called."""

    def __init__(self, problem: str, accepted: str = ACCEPTED) -> None:
        super().__init__(problem)
        self.problem = problem
        self.accepted = accepted


@dataclass(frozen=True)
class EgressPolicy:
    """What may be called: ``allow_hosts`` (lower-case names allowed whatever they resolve to) and
    ``allow_private`` (loopback, private, link-local and CGNAT allowed for every host)."""

    allow_hosts: frozenset[str] = frozenset()
    allow_private: bool = False


@dataclass(frozen=True)
class Target:
    """A checked URL: the parsed URL, its host as written (lower case), its port and the address to connect to."""

    url: httpx.URL
    host: str
    port: int
    address: str


def system_resolver(host: str, port: int) -> list[str]:
    """Every address ``host`` resolves to (the system's resolver, TCP)."""
    return [str(info[4][0]) for info in socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)]


def _numeric_part(text: str) -> int:
    if text[:2].lower() == "0x":
        return int(text[2:] or "0", 16)
    return int(text, 8) if len(text) > 1 and text[0] == "0" else int(text)


def numeric_ipv4(host: str) -> ipaddress.IPv4Address | None:
    """The IPv4 address a host written as numbers denotes in the forms ``inet_aton`` accepts (1 to 4 parts,
    each decimal, octal with a leading 0 or hex with 0x: ``2130706433``, ``0x7f.1``, ``127.1``), else ``None``."""
    parts = host.split(".")
    if not 1 <= len(parts) <= 4 or not all(_NUMERIC_PART.match(p) for p in parts):
        return None
    values = [_numeric_part(p) for p in parts]
    *lead, last = values
    if any(v > 255 for v in lead) or last >= 256 ** (5 - len(values)):
        return None
    number = 0
    for v in lead:
        number = number * 256 + v
    return ipaddress.IPv4Address((number << (8 * (5 - len(values)))) + last)


def address_class(ip: IPAddress) -> str | None:
    """The class of an address a webhook may not reach (``"loopback"``, ``"private"``, ...), ``None`` for a
    public one. IPv6 forms that embed an IPv4 address are judged by it (``"v4-mapped loopback"``)."""
    if isinstance(ip, ipaddress.IPv6Address):
        embedded = [
            ("v4-mapped", ip.ipv4_mapped),
            ("6to4", ip.sixtofour),
            ("Teredo", ip.teredo[1] if ip.teredo else None),
        ]
        if ip in ipaddress.ip_network("::/96") and int(ip) > 1:
            embedded.append(("v4-compatible", ipaddress.IPv4Address(int(ip) & 0xFFFFFFFF)))
        for form, v4 in embedded:
            if v4 is not None:
                inner = address_class(v4)
                return f"{form} {inner}" if inner else None
    if ip.is_unspecified:
        return "unspecified"
    if ip.is_loopback:
        return "loopback"
    if ip.is_link_local:
        return "link-local"
    if isinstance(ip, ipaddress.IPv4Address) and ip in _CGNAT:
        return "CGNAT (shared address space)"
    if ip.is_multicast:
        return "multicast"
    if ip.is_reserved:
        return "reserved"
    if ip.is_private:
        return "private"
    if not ip.is_global:
        return "not globally routable"
    return None


def _parse(url: str) -> tuple[httpx.URL, str, int]:
    if len(url) > MAX_URL_LENGTH:
        raise EgressRefused(f"webhook_url has {len(url)} characters, more than {MAX_URL_LENGTH}")
    try:
        parsed = httpx.URL(url)
    except (httpx.InvalidURL, ValueError, TypeError) as err:
        raise EgressRefused(f"webhook_url is not a valid URL ({err})") from None
    if parsed.scheme not in ("http", "https"):
        raise EgressRefused(f"webhook_url has the scheme {parsed.scheme or '(none)'!r}")
    if parsed.userinfo:
        raise EgressRefused("webhook_url holds user info (user:password@)")
    host = parsed.host.lower().rstrip(".")
    if not host:
        raise EgressRefused("webhook_url has no host")
    port = parsed.port or (443 if parsed.scheme == "https" else 80)
    return parsed, host, port


def _addresses(host: str, port: int, resolver: Resolver) -> list[IPAddress]:
    try:
        return [ipaddress.ip_address(host)]
    except ValueError:
        pass
    numeric = numeric_ipv4(host)
    if numeric is not None:
        return [numeric]
    try:
        ascii_host = host.encode("idna").decode("ascii")
    except UnicodeError:
        raise EgressRefused(f"webhook_url host {host!r} is not a valid host name") from None
    if not _NAME.match(ascii_host):
        raise EgressRefused(f"webhook_url host {host!r} is not a valid host name")
    try:
        found = resolver(ascii_host, port)
    except (OSError, UnicodeError):
        found = []
    addresses = []
    for text in found:
        try:
            addresses.append(ipaddress.ip_address(text.split("%", 1)[0]))
        except ValueError:
            continue
    if not addresses:
        raise EgressRefused(f"webhook_url host {host!r} does not resolve")
    return addresses


def check_url(url: str, policy: EgressPolicy, resolver: Resolver = system_resolver) -> Target:
    """The checked :class:`Target` of a webhook URL; :class:`EgressRefused` naming the address class when
    the URL (or one of its host's addresses) is not allowed."""
    parsed, host, port = _parse(url)
    addresses = _addresses(host, port, resolver)
    if host not in policy.allow_hosts:
        for ip in addresses:
            kind = address_class(ip)
            if kind is None or (policy.allow_private and kind.split(" ", 1)[-1] in PRIVATE_CLASSES):
                continue
            shown = f"{host!r} resolves to {ip}" if str(ip) != host else f"{host!r} is"
            raise EgressRefused(f"webhook_url host {shown}, a {kind} address; webhooks are not sent to it")
    return Target(parsed, host, port, str(addresses[0]))


# ---- the pinned, deadline-bound connection -------------------------------------------------------


def _left(deadline: float, timeout: float | None, error: type[Exception]) -> float:
    remaining = deadline - time.monotonic()
    if remaining <= 0:
        raise error("the delivery's deadline passed")
    return remaining if timeout is None else min(timeout, remaining)


class _DeadlineStream(httpcore.NetworkStream):
    def __init__(self, inner: httpcore.NetworkStream, deadline: float) -> None:
        self._inner = inner
        self._deadline = deadline

    def read(self, max_bytes: int, timeout: float | None = None) -> bytes:
        return self._inner.read(max_bytes, _left(self._deadline, timeout, httpcore.ReadTimeout))

    def write(self, buffer: bytes, timeout: float | None = None) -> None:
        self._inner.write(buffer, _left(self._deadline, timeout, httpcore.WriteTimeout))

    def close(self) -> None:
        self._inner.close()

    def start_tls(self, ssl_context: Any, server_hostname: str | None = None, timeout: float | None = None) -> Any:
        left = _left(self._deadline, timeout, httpcore.ConnectTimeout)
        inner = self._inner.start_tls(ssl_context, server_hostname, left)
        return _DeadlineStream(inner, self._deadline)

    def get_extra_info(self, info: str) -> Any:
        return self._inner.get_extra_info(info)


class _PinnedBackend(httpcore.NetworkBackend):
    """Connects to one address whatever host the request names."""

    def __init__(self, address: str, deadline: float) -> None:
        self._inner = httpcore.SyncBackend()
        self._address = address
        self._deadline = deadline

    def connect_tcp(
        self,
        host: str,
        port: int,
        timeout: float | None = None,
        local_address: str | None = None,
        socket_options: Any = None,
    ) -> httpcore.NetworkStream:
        left = _left(self._deadline, timeout, httpcore.ConnectTimeout)
        stream = self._inner.connect_tcp(self._address, port, left, local_address, socket_options)
        return _DeadlineStream(stream, self._deadline)

    def connect_unix_socket(self, path: str, timeout: float | None = None, socket_options: Any = None) -> Any:
        raise httpcore.ConnectError("webhooks are not sent to unix sockets")

    def sleep(self, seconds: float) -> None:
        time.sleep(seconds)


def pinned_client(target: Target, deadline: float) -> httpx.Client:
    """An httpx client whose every connection goes to ``target.address`` (the URL keeps its host: Host header,
    SNI and certificate check), every read and write cut at ``deadline`` (``time.monotonic()``); no proxies
    from the environment, no redirects followed."""
    transport = httpx.HTTPTransport(retries=0)
    # httpx builds its pool without a network-backend argument; this one is the same pool on the pinned backend
    transport._pool = httpcore.ConnectionPool(
        ssl_context=httpx.create_ssl_context(),
        max_connections=1,
        retries=0,
        network_backend=_PinnedBackend(target.address, deadline),
    )
    per_op = max(deadline - time.monotonic(), 0.001)
    return httpx.Client(transport=transport, trust_env=False, follow_redirects=False, timeout=per_op)
