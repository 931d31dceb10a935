"""Each job the CLI and the workers both run goes through one fite_core entry (fite_core/jobs.py).

The CLI commands (fite_core/cli/) and the worker (worker/tasks/, worker/inputs.py) may not use the
stages' own functions (training, skinning solve, animation, export, preview rendering): they call
``fite_core.jobs`` and add only their own concerns (arguments and printing; ids, storage and the job
row). Each entry has one CLI command and one worker function that call it. Read from the sources
with ``ast``.
"""

from __future__ import annotations

import ast
from pathlib import Path

import fite_core.jobs as jobs

ROOT = Path(__file__).resolve().parents[2]
CALLERS = ("fite_core/cli", "worker/tasks", "worker/inputs.py")
# what the entries wrap: a caller naming one of these (imported, or as module.attribute) bypasses its entry
STAGE_ENTRIES = {
    "fite_core.template.train": {"train_template"},
    "fite_core.avatar.train": {"train_avatar"},
    "fite_core.eval.baselines": {"train_pop_baseline", "animate_lbs"},
    "fite_core.eval": {"train_pop_baseline", "animate_lbs"},
    "fite_core.avatar.fit_scan": {"fit_scan"},
    "fite_core.register.fit": {"register_scans"},
    "fite_core.avatar": {"fit_scan", "animate", "write_animation"},
    "fite_core.skinning": {"compute_diffused_skinning"},
    "fite_core.skinning.solver": {"compute_diffused_skinning"},
    "fite_core.avatar.animate": {"animate", "write_animation"},
    "fite_core.export": {"export_motion", "canonical_mesh", "animate_mesh", "render_mesh"},
    "fite_core.export.formats": {"export_motion"},
    "fite_core.export.mesh": {"canonical_mesh", "animate_mesh"},
    "fite_core.export.preview": {"render_mesh"},
}
# entry -> (the CLI command, the worker function) that call it: "path/in/repo.py:function"
JOB_CALLERS = {
    "skinning_job": ("fite_core/cli/skinning_cmd.py:skinning", "worker/inputs.py:skinning_field"),
    "template_job": ("fite_core/cli/template_cmd.py:template", "worker/tasks/template.py:run_template"),
    "avatar_job": ("fite_core/cli/avatar_cmd.py:train", "worker/tasks/avatar.py:run_avatar"),
    "fit_scan_job": ("fite_core/cli/avatar_cmd.py:fit_scan", "worker/tasks/avatar.py:run_fit_scan"),
    "animation_job": ("fite_core/cli/avatar_cmd.py:animate", "worker/tasks/animation.py:run_animation"),
    "export_job": ("fite_core/cli/export_cmd.py:export", "worker/tasks/export.py:run_export"),
    "preview_job": ("fite_core/cli/export_cmd.py:preview", "worker/tasks/export.py:avatar_preview"),
    "register_job": ("fite_core/cli/register_cmd.py:register", "worker/tasks/register.py:run_register"),
}
# entries the service does not run yet (no worker task): their CLI command alone
CLI_ONLY_CALLERS: dict[str, tuple[str, ...]] = {}


def _callers() -> list[Path]:
    out: list[Path] = []
    for name in CALLERS:
        path = ROOT / name
        out += [path] if path.is_file() else sorted(path.rglob("*.py"))
    return out


def bypasses(tree: ast.AST) -> list[tuple[int, str]]:
    """``(line, what)`` for each use of a stage function in ``tree``: ``from M import f`` and ``M.f``
    (``import M`` or ``import M as m``) for the pairs of :data:`STAGE_ENTRIES`."""
    found: list[tuple[int, str]] = []
    aliases: dict[str, str] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            found += [
                (node.lineno, f"{node.module}.{a.name}")
                for a in node.names
                if a.name in STAGE_ENTRIES.get(node.module, set())
            ]
        elif isinstance(node, ast.Import):
            for a in node.names:
                aliases[a.asname or a.name] = a.name
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute):
            module = ast.unparse(node.value)
            module = aliases.get(module, module)
            if node.attr in STAGE_ENTRIES.get(module, set()):
                found.append((node.lineno, f"{module}.{node.attr}"))
    return found


def calls_to(tree: ast.AST, name: str) -> int:
    """How many calls of ``name`` (a bare name or ``x.name``) ``tree`` holds."""
    return sum(
        1
        for node in ast.walk(tree)
        if isinstance(node, ast.Call)
        and (
            (isinstance(node.func, ast.Name) and node.func.id == name)
            or (isinstance(node.func, ast.Attribute) and node.func.attr == name)
        )
    )


def function(spec: str) -> ast.FunctionDef:
    path, name = spec.split(":")
    tree = ast.parse((ROOT / path).read_text(), path)
    found = [n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == name]
    assert found, f"{path} has no function {name}"
    return found[0]


def test_cli_and_worker_call_the_job_entries_not_the_stages():
    bad = [
        f"{p.relative_to(ROOT)}:{line}: uses {what} (call fite_core.jobs instead)"
        for p in _callers()
        for line, what in bypasses(ast.parse(p.read_text(), str(p)))
    ]
    assert not bad, "\n".join(bad)


def test_each_job_entry_is_called_by_its_cli_command_and_its_worker_function():
    missing = [
        f"{spec} does not call fite_core.jobs.{entry}"
        for entry, specs in (JOB_CALLERS | CLI_ONLY_CALLERS).items()
        for spec in specs
        if calls_to(function(spec), entry) == 0
    ]
    assert not missing, "\n".join(missing)
    public = {n for n in jobs.__all__ if n.endswith("_job")}
    assert public == set(JOB_CALLERS) | set(CLI_ONLY_CALLERS), "every entry of fite_core.jobs needs its callers here"


def test_the_checks_see_a_bypass():
    """The two checks above fail on the code they are meant to refuse."""
    direct = ast.parse("from fite_core.avatar.animate import animate\nanimate(a, o, p)")
    aliased = ast.parse("import fite_core.export as ex\nex.export_motion(a)")
    assert [w for _, w in bypasses(direct)] == ["fite_core.avatar.animate.animate"]
    assert [w for _, w in bypasses(aliased)] == ["fite_core.export.export_motion"]
    assert calls_to(ast.parse("def run(ctx):\n    return other(ctx)"), "export_job") == 0
    assert calls_to(ast.parse("def run(ctx):\n    return jobs.export_job(ctx)"), "export_job") == 1
