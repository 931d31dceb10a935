"""The Host header check: the API answers only the host names it is reached by.

Without it a web page on any site could drive an open-mode service on the visitor's machine by DNS
rebinding (its name re-pointed to 127.0.0.1: the browser sends the page's host name in ``Host``). In
open mode the trusted hosts default to the loopback names; in keys mode (every request needs a key a
page cannot know) to any host, unless FITE_TRUSTED_HOSTS names them. A request with another Host
header answers 400 application/problem+json naming the host and what is accepted.
"""

from __future__ import annotations

from starlette.types import ASGIApp, Receive, Scope, Send

from api.core.settings import Settings
from api.http.errors import problem_response

LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")


def trusted_hosts(settings: Settings) -> tuple[str, ...] | None:
    """The host names the API answers (``None``: any): FITE_TRUSTED_HOSTS, else the loopback names in
    open mode, else any."""
    if settings.trusted_hosts:
        return None if "*" in settings.trusted_hosts else tuple(settings.trusted_hosts)
    return LOOPBACK_NAMES if settings.auth_mode == "open" else None


def host_name(header: str) -> str:
    """The host of a Host header without its port, lower case (``[::1]:8000`` -> ``::1``)."""
    text = header.strip().lower()
    if text.startswith("["):
        return text[1:].split("]", 1)[0]
    return text.rsplit(":", 1)[0] if text.count(":") == 1 else text


def is_trusted(header: str, allowed: tuple[str, ...]) -> bool:
    name = host_name(header).rstrip(".")
    for pattern in allowed:
        if pattern.startswith("*.") and (name.endswith(pattern[1:]) or name == pattern[2:]):
            return True
        if name == pattern:
            return True
    return False


class HostCheck:
    """ASGI middleware: 400 problem+json for an HTTP request whose Host header is not trusted (a request
    without one too)."""

    def __init__(self, app: ASGIApp, allowed: tuple[str, ...]) -> None:
        self.app = app
        self.allowed = allowed

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http":
            header = next((v.decode("latin-1") for k, v in scope["headers"] if k == b"host"), "")
            if not is_trusted(header, self.allowed):
                response = problem_response(
                    400,
                    f"the Host header {header[:200]!r} is not a host of this service",
                    f"a request to one of {', '.join(self.allowed)} (FITE_TRUSTED_HOSTS names the host names "
                    "of the service)",
                )
                await response(scope, receive, send)
                return
        await self.app(scope, receive, send)


def install_host_check(app: ASGIApp, settings: Settings) -> None:
    allowed = trusted_hosts(settings)
    if allowed is not None:
        app.add_middleware(HostCheck, allowed=allowed)  # type: ignore[attr-defined]
