"""Installs the test suite's lookup guard in a test subprocess (see testkit/netguard.py)."""

from testkit.netguard import install

install()
