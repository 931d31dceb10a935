"""Test-wide settings."""

import os

from testkit.netguard import install, subprocess_pythonpath

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
install()  # no name lookups outside this machine, here and in the subprocesses that inherit this environment
os.environ["PYTHONPATH"] = subprocess_pythonpath(*filter(None, os.environ.get("PYTHONPATH", "").split(":")))
