"""Run the benchmarks: every ``bench/bench_*.py`` module's ``run() -> list[dict]``.

Usage: ``python -m bench`` (all) or ``python -m bench skinning lbs`` (by module suffix). Options
after one module's name go to that module when it declares them (``add_arguments(parser)``, then
``run(**options)``): ``python -m bench service --runs 3 --only poll``.
Each figure is printed as one JSON object on its own line; a module that fails prints one
object with an ``error`` key and the exit code becomes 1.
"""

from __future__ import annotations

import argparse
import importlib
import json
import pkgutil
import platform
import sys
import time
import traceback
from typing import Any

import bench


def _options(name: str, argv: list[str]) -> dict[str, Any] | None:
    """The parsed options of module ``name`` (``None`` with a message when it takes none; argparse exits
    with 2 on a bad option and 0 after ``--help``)."""
    module = importlib.import_module(f"bench.bench_{name}")
    add_arguments = getattr(module, "add_arguments", None)
    if add_arguments is None:
        sys.stderr.write(f"benchmark {name!r} takes no options (got {' '.join(argv)})\n")
        return None
    parser = argparse.ArgumentParser(prog=f"python -m bench {name}")
    add_arguments(parser)
    return vars(parser.parse_args(argv))


def main(argv: list[str]) -> int:
    names = sorted(m.name[len("bench_") :] for m in pkgutil.iter_modules(bench.__path__) if m.name.startswith("bench_"))
    first_option = next((i for i, a in enumerate(argv) if a.startswith("-")), len(argv))
    wanted, option_args = argv[:first_option] or names, argv[first_option:]
    unknown = sorted(set(wanted) - set(names))
    if unknown:
        sys.stderr.write(f"unknown benchmarks {unknown}; available: {names}\n")
        return 2
    options: dict[str, Any] = {}
    if option_args:
        if len(wanted) != 1 or not argv[:first_option]:
            sys.stderr.write("options follow the name of one benchmark, e.g. `python -m bench service --runs 3`\n")
            return 2
        parsed = _options(wanted[0], option_args)
        if parsed is None:
            return 2
        options = parsed
    status = 0
    host = {"machine": platform.machine(), "python": platform.python_version()}
    for name in wanted:
        t0 = time.monotonic()
        try:
            figures = importlib.import_module(f"bench.bench_{name}").run(**options)
        except Exception as err:  # report and continue with the next benchmark
            traceback.print_exc(file=sys.stderr)
            figures = [{"name": f"{name}.error", "error": f"{type(err).__name__}: {err}"}]
            status = 1
        for fig in figures:
            sys.stdout.write(json.dumps({"bench": name, **fig, **host}) + "\n")
            sys.stdout.flush()
        sys.stderr.write(f"[bench {name}: {time.monotonic() - t0:.1f} s]\n")
    return status


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
