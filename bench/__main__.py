"""Run the benchmarks: every ``bench/bench_*.py`` module's ``run() -> list[dict]``.

Usage: ``python -m bench`` (all) or ``python -m bench skinning lbs`` (by module suffix).
Each figure is printed as one JSON object on its own line; a module that fails prints one
object with an ``error`` key and the exit code becomes 1.
"""

from __future__ import annotations

import importlib
import json
import pkgutil
import platform
import sys
import time
import traceback

import bench


def main(argv: list[str]) -> int:
    names = sorted(m.name[len("bench_") :] for m in pkgutil.iter_modules(bench.__path__) if m.name.startswith("bench_"))
    wanted = argv or names
    unknown = sorted(set(wanted) - set(names))
    if unknown:
        sys.stderr.write(f"unknown benchmarks {unknown}; available: {names}\n")
        return 2
    status = 0
    host = {"machine": platform.machine(), "python": platform.python_version()}
    for name in wanted:
        t0 = time.monotonic()
        try:
            figures = importlib.import_module(f"bench.bench_{name}").run()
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
