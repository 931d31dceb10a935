"""The suite's lookup guard (testkit/netguard.py): loopback names and numbers only, here and in subprocesses."""

import socket
import subprocess
import sys

import pytest

from testkit.netguard import allowed


@pytest.mark.parametrize(
    "host", ["localhost", "LOCALHOST.", "api.localhost", "testserver", "127.0.0.1", "::1", None, ""]
)
def test_loopback_names_and_numbers_are_looked_up(host):
    assert allowed(host, frozenset({"vm"}))


@pytest.mark.parametrize("host", ["example.com", "metadata.google.internal", "redis", "s3", "a.b.c"])
def test_other_names_are_not(host):
    assert not allowed(host, frozenset({"vm"}))


def test_the_guard_is_installed_here_and_in_subprocesses():
    with pytest.raises(socket.gaierror, match="no lookups of outside names"):
        socket.getaddrinfo("fite-netguard-check.example", 80)
    assert socket.getaddrinfo("localhost", 80)
    code = (
        "import socket\ntry:\n    socket.getaddrinfo('fite-netguard-check.example', 80)\n"
        "except socket.gaierror as e:\n    print(e)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert "no lookups of outside names" in out.stdout
