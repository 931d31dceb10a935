"""The worker's seams are typed: no ``Any`` (and no type written only in a comment) where a fite_core type
or a protocol says what is passed. ``dict[str, Any]`` (JSON: job params, results) and ``**fields: Any``
stay. Read from the sources with ``ast``."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SEAMS = ("worker/inputs.py", "worker/runner.py", "worker/progress.py", *sorted(
    p.relative_to(ROOT).as_posix() for p in (ROOT / "worker" / "tasks").glob("*.py")
))  # fmt: skip


def untyped(tree: ast.AST) -> list[tuple[int, str]]:
    """``(line, what)`` for each parameter, return or dataclass field annotated ``Any`` or not at all."""
    found: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            args = [*node.args.posonlyargs, *node.args.args, *node.args.kwonlyargs]
            for arg in args:
                if arg.arg in ("self", "cls"):
                    continue
                if arg.annotation is None or ast.unparse(arg.annotation) == "Any":
                    found.append((node.lineno, f"{node.name}({arg.arg})"))
            if node.returns is None or ast.unparse(node.returns) == "Any":
                found.append((node.lineno, f"{node.name} -> ?"))
        elif isinstance(node, ast.ClassDef):
            for item in node.body:
                if isinstance(item, ast.AnnAssign) and ast.unparse(item.annotation) == "Any":
                    found.append((item.lineno, f"{node.name}.{ast.unparse(item.target)}"))
    return found


def test_the_worker_seams_name_their_types() -> None:
    bad = [
        f"{path}:{line}: {what} is Any or unannotated"
        for path in SEAMS
        for line, what in untyped(ast.parse((ROOT / path).read_text(), path))
    ]
    assert not bad, "\n".join(bad)


def test_the_check_sees_an_untyped_seam() -> None:
    code = "def f(model: Any, x) -> dict[str, Any]: ...\nclass C:\n    avatar: Any\ndef g(y: int): ..."
    assert sorted(w for _, w in untyped(ast.parse(code))) == ["C.avatar", "f(model)", "f(x)", "g -> ?"]
