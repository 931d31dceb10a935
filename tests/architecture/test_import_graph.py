"""The import graph of fite_core/, api/, worker/, bench/, tools/ and testkit/: one direction, no circle.

api/ has its rooms (../shared/DESIGN.md): ``api.core`` (what the worker shares, free of HTTP),
``api.http`` (the web layer) and the entry points at api/'s root; worker -> api.core -> fite_core,
api.http -> api.core, and no route module imports another.

Read from the sources (:mod:`tests.architecture.import_graph`), so TYPE_CHECKING blocks and
function-local imports count as much as module-level ones. Every failure names the offending
import as ``file:line: module imports target``.
"""

from __future__ import annotations

from collections.abc import Iterable

import pytest

from tests.architecture.import_graph import (
    ALL_PACKAGES,
    PACKAGES,
    Import,
    cycles,
    module_name,
    read_imports,
    source_files,
    within,
)

FITE_CORE_LAYERS: tuple[tuple[str, ...], ...] = (
    ("errors",),
    ("atomic", "config_io", "progress"),
    ("train",),
    ("body",),
    ("data",),
    ("skinning",),
    ("synthetic",),
    ("register",),
    ("template",),
    ("avatar",),
    ("eval",),
    ("export",),
    ("jobs",),
    ("cli",),
)
"""fite_core's subpackages and top-level modules, bottom first (../shared/DESIGN.md's layers, as the code has them).

A module may import its own subpackage and the tiers below its own, never a tier above nor another
member of its own tier. ``train`` is the one training loop (progress, checkpoints, cancellation) that
both stages run, and knows nothing of bodies; ``data`` reads and checks formats on top of ``body``'s
conventions; ``synthetic`` (the `fite synth` generator) poses its garments with ``skinning``;
``register`` fits bodies to bare scans (on ``body`` and ``data``);
``template`` (stage one) measures its quality against ``synthetic``'s ground truth; ``avatar`` (stage
two) starts from templates; ``eval`` and ``export`` use trained avatars; ``cli`` is the top.
"""

SERVICE = ("api", "worker")
DEV_ONLY = ("tests", "bench", "tools", "testkit")

API_ROOMS = ("api.core", "api.http")
"""api's two rooms: the service core (the worker may use it) and the web layer (the worker may not)."""
API_ENTRY_POINTS = ("api", "api.serve", "api.cli", "api.client")
"""The only api modules outside the rooms: the package itself and its entry points."""
ROUTES = "api.http.routes"
WEB_FRAMEWORKS = ("fastapi", "starlette")


@pytest.fixture(scope="module")
def edges() -> list[Import]:
    return read_imports()


def _top(name: str) -> str:
    return name.split(".")[0]


def _report(what: str, bad: Iterable[Import]) -> str:
    lines = sorted({str(e) for e in bad})
    return f"{what} ({len(lines)}):\n  " + "\n  ".join(lines)


def fite_core_part(name: str) -> str:
    """``fite_core.template.sampling`` -> ``template``; ``fite_core`` itself (it imports nothing) -> ``errors``."""
    parts = name.split(".")
    return parts[1] if len(parts) > 1 else "errors"


def layer_of(part: str) -> int:
    for rank, tier in enumerate(FITE_CORE_LAYERS):
        if part in tier:
            return rank
    raise AssertionError(f"fite_core.{part} has no place in FITE_CORE_LAYERS: add it to the tier it belongs to")


def test_every_fite_core_part_has_a_layer(edges: list[Import]) -> None:
    parts = {fite_core_part(e.source) for e in edges if within(e.source, "fite_core")}
    assert parts, "no fite_core module was read"
    missing = sorted(p for p in parts if not any(p in tier for tier in FITE_CORE_LAYERS))
    assert not missing, f"fite_core parts missing from FITE_CORE_LAYERS: {missing}"


def test_fite_core_imports_nothing_of_the_service_or_the_tests(edges: list[Import]) -> None:
    bad = [e for e in edges if within(e.source, "fite_core") and _top(e.target) in (*SERVICE, *DEV_ONLY)]
    assert not bad, _report("fite_core is a library: no import of api, worker, tests, bench, tools, testkit", bad)


def test_fite_core_layers_point_down(edges: list[Import]) -> None:
    bad = []
    for e in edges:
        if not (within(e.source, "fite_core") and within(e.target, "fite_core")):
            continue
        src, dst = fite_core_part(e.source), fite_core_part(e.target)
        if src != dst and layer_of(dst) >= layer_of(src):
            bad.append(e)
    assert not bad, _report("imports up (or across a tier) in fite_core, against FITE_CORE_LAYERS", bad)


def test_no_import_cycles(edges: list[Import]) -> None:
    internal = [e for e in edges if _top(e.target) in ALL_PACKAGES]
    found = cycles(internal)
    text = "\n".join(" ->\n    ".join(str(e) for e in cycle) for cycle in found)
    assert not found, f"{len(found)} import cycle(s), each shown edge by edge:\n    {text}"


def test_api_never_imports_the_worker(edges: list[Import]) -> None:
    bad = [e for e in edges if within(e.source, "api") and within(e.target, "worker")]
    assert not bad, _report("api sends tasks by name and never imports worker/", bad)


def test_the_worker_imports_nothing_of_the_web_layer(edges: list[Import]) -> None:
    bad = [e for e in edges if within(e.source, "worker") and within(e.target, "api.http")]
    assert not bad, _report("the worker uses api.core only, never api.http", bad)


def test_the_service_core_is_free_of_http(edges: list[Import]) -> None:
    bad = [
        e
        for e in edges
        if within(e.source, "api.core") and (within(e.target, "api.http") or _top(e.target) in WEB_FRAMEWORKS)
    ]
    assert not bad, _report("api.core imports neither api.http nor a web framework (fastapi, starlette)", bad)


def test_no_route_module_imports_another(edges: list[Import]) -> None:
    bad = [
        e
        for e in edges
        if within(e.source, ROUTES) and e.source != ROUTES and within(e.target, ROUTES) and e.target != e.source
    ]
    assert not bad, _report("route modules share their look-ups through api/http/deps.py, not each other", bad)


def test_api_modules_live_in_their_rooms() -> None:
    names = {module_name(p) for p in source_files(("api",))}
    assert {*API_ROOMS, *API_ENTRY_POINTS} <= names, "api's rooms or entry points were not found"
    stray = sorted(n for n in names if n not in API_ENTRY_POINTS and not any(within(n, r) for r in API_ROOMS))
    assert not stray, f"api modules outside api/core/ and api/http/ that are not entry points: {stray}"


def test_the_service_imports_no_development_code(edges: list[Import]) -> None:
    bad = [e for e in edges if _top(e.source) in SERVICE and _top(e.target) in DEV_ONLY]
    assert not bad, _report("api/ and worker/ import nothing from tests, bench, tools or testkit", bad)


def test_bench_and_testkit_never_import_the_tests(edges: list[Import]) -> None:
    bad = [e for e in edges if _top(e.source) in ("bench", "testkit") and within(e.target, "tests")]
    bad += [e for e in edges if within(e.source, "testkit") and (within(e.target, "bench") or e.target == "pytest")]
    assert not bad, _report("bench/ and testkit/ share inputs through testkit/, never tests/ (testkit: no pytest)", bad)


def test_the_graph_sees_every_kind_of_import(edges: list[Import]) -> None:
    """The reader is not blind: known imports of each kind are in the graph."""
    found = {(e.source, e.target) for e in edges}
    # module level; TYPE_CHECKING (correspondence.py); function-local (quality.py's mesh loader)
    assert ("fite_core.template.sampling", "fite_core.template.correspondence") in found
    assert ("fite_core.template.correspondence", "fite_core.body.model") in found
    assert ("fite_core.template.quality", "fite_core.data.mesh_io") in found
    assert {_top(e.source) for e in edges} == set(PACKAGES)
    # the room rules above have edges to judge: worker -> api.core, a route -> deps, api.http -> api.core
    assert ("worker.tasks.animation", "api.core.pointbin") in found
    assert ("api.http.routes.avatars", "api.http.deps") in found
    assert ("api.http.errors", "api.core.errors") in found
