"""Test-wide settings: the databases a test runs on, and the order the slow tests start in.

``db_url`` (tests/service_fixtures.py) is SQLite unless a test asks for PostgreSQL: the marker
``postgresql`` runs it on both (where behaviour differs: locks, concurrent writers, SQL that differs
by dialect, constraints), ``@pytest.mark.parametrize("db_url", [...], indirect=True)`` names the
databases itself. Every test that runs on PostgreSQL carries the marker (``-m "not postgresql"``
runs without a server).
"""

import os

import pytest

from testkit.netguard import install, subprocess_pythonpath

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
install()  # no name lookups outside this machine, here and in the subprocesses that inherit this environment
os.environ["PYTHONPATH"] = subprocess_pythonpath(*filter(None, os.environ.get("PYTHONPATH", "").split(":")))
if int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")) > 1:
    # parallel workers share the cores: torch's OpenMP, numba's and libigl's threads (libigl reads
    # IGL_NUM_THREADS, not OMP_NUM_THREADS) one core's worth each (set before any is imported; the live
    # stacks' processes inherit it)
    _threads = str(max(1, (os.cpu_count() or 1) // int(os.environ["PYTEST_XDIST_WORKER_COUNT"])))
    for _name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS", "IGL_NUM_THREADS"):
        os.environ.setdefault(_name, _threads)

DATABASES = ("sqlite", "postgresql")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "postgresql: runs on PostgreSQL as well as SQLite (behaviour differs there)")
    config.addinivalue_line("markers", "fresh_db: a database of its own, migrated by the test (not the shared one)")


def _names_db_url(metafunc: pytest.Metafunc) -> bool:
    for mark in metafunc.definition.iter_markers("parametrize"):
        names = mark.args[0] if mark.args else mark.kwargs.get("argnames", "")
        if "db_url" in ([n.strip() for n in names.split(",")] if isinstance(names, str) else list(names)):
            return True
    return False


def _has_own_params(metafunc: pytest.Metafunc) -> bool:
    """A ``db_url`` fixture of a conftest with ``params=`` of its own (pytest parametrizes those)."""
    defs = getattr(metafunc, "_arg2fixturedefs", {}).get("db_url", ())
    return bool(defs) and defs[-1].params is not None


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    if "db_url" not in metafunc.fixturenames or _names_db_url(metafunc) or _has_own_params(metafunc):
        return
    both = metafunc.definition.get_closest_marker("postgresql") is not None
    metafunc.parametrize("db_url", DATABASES if both else DATABASES[:1], indirect=True)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """The ``postgresql`` marker on every test that runs there; each module one pytest-xdist group
    (``--dist loadgroup``: a module's module- and session-scoped fixtures are built by one worker,
    once) unless its tests name a group of their own (``xdist_group``: tests in several modules that
    share one expensive fixture); then the modules with ``slow`` tests first (each module's order
    kept), so that the long ones start early instead of ending the run alone on one core."""
    slow_modules = set()
    for item in items:
        module = item.nodeid.split("::")[0]
        spec = getattr(item, "callspec", None)
        if spec is not None and spec.params.get("db_url") == "postgresql":
            item.add_marker("postgresql")
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(module))
        if item.get_closest_marker("slow") is not None:
            slow_modules.add(module)
    items.sort(key=lambda item: item.nodeid.split("::")[0] not in slow_modules)
