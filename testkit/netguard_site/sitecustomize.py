"""Installs the test suite's lookup guard in a test subprocess (see testkit/netguard.py)."""

import sys
from pathlib import Path

_ROOT = str(Path(__file__).resolve().parents[2])  # the repository root, where testkit/ is
if _ROOT not in sys.path:
    sys.path.append(_ROOT)

from testkit.netguard import install  # noqa: E402

install()
