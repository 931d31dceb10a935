"""The API process's collector policy (api/core/heap.py): the start-up heap and what later imports make
are frozen, so full collections scan only recent objects; garbage made later is still collected.
Each check runs in a subprocess of its own: freezing is process-wide."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _run(code: str, env: dict[str, str] | None = None) -> dict:
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT, env=env)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.splitlines()[-1])


def test_imports_after_start_up_are_frozen_by_the_next_full_collection(tmp_path: Path) -> None:
    (tmp_path / "late_module.py").write_text("DATA = [[i] for i in range(30_000)]\n")  # ~30,000 tracked objects
    code = f"""
import gc, json, sys
from api.core import heap
freezer = heap.install()
out = {{"after_install": len(gc.get_objects()), "frozen_at_install": gc.get_freeze_count()}}
gc.collect()  # a full collection with no new module: nothing more is frozen
out["freezes_without_import"] = freezer.freezes
sys.path.insert(0, {str(tmp_path)!r})
import late_module  # as a first request's lazy import
out["after_import"] = len(gc.get_objects())
gc.collect()  # the next full collection freezes what the import made
out["after_collection"] = len(gc.get_objects())
out["freezes"] = freezer.freezes
class Node:
    pass
for _ in range(100):  # cyclic garbage made after the freezes is still collected
    a, b = Node(), Node()
    a.other, b.other = b, a
del a, b
out["collected"] = gc.collect()
print(json.dumps(out))
"""
    got = _run(code)
    assert got["frozen_at_install"] > 10 * got["after_install"], got
    freezes = got["freezes_without_import"]
    assert got["after_import"] > 30_000, got
    assert got["after_collection"] < 5_000, f"the late import's objects are still scanned: {got}"
    assert got["freezes"] == freezes + 1, got
    assert got["collected"] >= 200, got


def test_the_api_entry_point_freezes_its_start_up_heap(tmp_path: Path, db_url: str, redis_url: str) -> None:
    env = dict(os.environ, FITE_DATA_DIR=str(tmp_path / "data"), DATABASE_URL=db_url, REDIS_URL=redis_url)
    env["FITE_AUTH_MODE"] = "open"
    code = """
import gc, json
from api.http.app import app_from_env
app_from_env()
print(json.dumps({"frozen": gc.get_freeze_count(), "scanned": len(gc.get_objects())}))
"""
    got = _run(code, env)
    assert got["frozen"] > 50_000, got  # the imported app, its routes and services
    assert got["scanned"] < got["frozen"] / 20, f"a full collection would still walk the start-up heap: {got}"
