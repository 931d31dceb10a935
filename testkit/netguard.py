"""No name lookups outside this machine from the test suite.

The webhook egress rules resolve host names (:mod:`api.core.egress`), and fuzzed requests (schemathesis)
carry made-up host names: each would be a DNS query to the machine's resolver. The tests never need
one: every server they talk to is on loopback. :func:`install` wraps :func:`socket.getaddrinfo` so
that only loopback names (``localhost``, ``*.localhost``, the names of ``/etc/hosts``, TestClient's
``testserver``) and numeric addresses are looked up; any other name fails at once as an unknown
name (``socket.gaierror``), which the egress check answers with its 422. ``tests/conftest.py``
installs it in the test process, and test subprocesses get it from ``netguard_site/sitecustomize.py``
(its folder first on their ``PYTHONPATH``: :data:`SITE_DIR`).
"""

from __future__ import annotations

import ipaddress
import socket
from collections.abc import Callable
from pathlib import Path
from typing import Any

SITE_DIR = Path(__file__).with_name("netguard_site")
HOSTS_FILE = Path("/etc/hosts")
LOCAL_NAMES = frozenset({"localhost", "testserver", "localhost.localdomain", "ip6-localhost", "ip6-loopback"})
_original: Callable[..., Any] | None = None


def _hosts_names(path: Path = HOSTS_FILE) -> frozenset[str]:
    try:
        lines = path.read_text().splitlines()
    except OSError:
        return frozenset()
    names: set[str] = set()
    for line in lines:
        fields = line.split("#", 1)[0].split()
        names.update(f.lower() for f in fields[1:])
    return frozenset(names)


def allowed(host: object, hosts: frozenset[str] | None = None) -> bool:
    """Whether ``host`` may be looked up: None, a numeric address, or a loopback name."""
    if host is None:
        return True
    name = host.decode() if isinstance(host, bytes) else str(host)
    name = name.strip().rstrip(".").lower()
    if not name:
        return True
    try:
        ipaddress.ip_address(name.split("%", 1)[0])
        return True
    except ValueError:
        pass
    known = LOCAL_NAMES | (hosts if hosts is not None else _hosts_names())
    return name in known or name.endswith(".localhost")


def install() -> None:
    """Wrap :func:`socket.getaddrinfo` (idempotent)."""
    global _original
    if _original is not None:
        return
    _original = socket.getaddrinfo
    hosts = _hosts_names()
    original = _original

    def guarded(host: Any, *args: Any, **kwargs: Any) -> Any:
        if not allowed(host, hosts):
            raise socket.gaierror(socket.EAI_NONAME, f"test suite: no lookups of outside names ({host!r})")
        return original(host, *args, **kwargs)

    socket.getaddrinfo = guarded


ROOT = SITE_DIR.parents[1]


def subprocess_pythonpath(*paths: str | Path) -> str:
    """A ``PYTHONPATH`` whose first entry installs the guard in the subprocess, then the repository
    root (where the guard lives), then ``paths``."""
    entries = [str(SITE_DIR), str(ROOT), *(str(p) for p in paths)]
    return ":".join(dict.fromkeys(entries))
