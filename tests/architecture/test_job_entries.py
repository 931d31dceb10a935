"""Each job the CLI and the workers both run goes through one fite_core entry (fite_core/jobs.py).

The CLI commands (fite_core/cli/) and the worker tasks (worker/tasks/) may not call the stages'
own training functions: they call ``fite_core.jobs`` and add only their own concerns (arguments
and printing; ids, storage and the job row). Read from the sources with ``ast``.
"""

from __future__ import annotations

import ast
from pathlib import Path

import fite_core.jobs as jobs

ROOT = Path(__file__).resolve().parents[2]
CALLERS = ("fite_core/cli", "worker/tasks")
STAGE_ENTRIES = {
    "fite_core.template.train": {"train_template"},
    "fite_core.avatar.train": {"train_avatar"},
    "fite_core.eval.baselines": {"train_pop_baseline"},
    "fite_core.avatar.fit_scan": {"fit_scan"},
    "fite_core.register.fit": {"register_scans"},
}
JOB_ENTRIES = {"template_job", "avatar_job", "fit_scan_job"}


def _imports(path: Path) -> list[tuple[str, str, int]]:
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom) and node.module:
            out += [(node.module, a.name, node.lineno) for a in node.names]
    return out


def _callers() -> list[Path]:
    return [p for d in CALLERS for p in sorted((ROOT / d).rglob("*.py"))]


def test_cli_and_worker_call_the_job_entries_not_the_stages():
    bad = [
        f"{p.relative_to(ROOT)}:{line}: imports {module}.{name} (call fite_core.jobs instead)"
        for p in _callers()
        for module, name, line in _imports(p)
        if name in STAGE_ENTRIES.get(module, set())
    ]
    assert not bad, "\n".join(bad)


def test_each_job_entry_has_a_cli_and_a_worker_caller():
    used: dict[str, set[str]] = {name: set() for name in JOB_ENTRIES}
    for p in _callers():
        side = "cli" if "fite_core/cli" in p.as_posix() else "worker"
        for module, name, _ in _imports(p):
            if module == "fite_core.jobs" and name in used:
                used[name].add(side)
    assert all(hasattr(jobs, name) for name in JOB_ENTRIES)
    assert used == {name: {"cli", "worker"} for name in JOB_ENTRIES}, used
