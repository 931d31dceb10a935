"""Keeping the cyclic garbage collector's full collections short in a serving process.

Python's collector runs a full (generation 2) collection once the objects promoted since the last one
reach a quarter of the old generation, and that collection walks every tracked object with the GIL
held. An API process holds ~160,000 objects after start-up and ~370,000 once a request has imported
torch and the scan checks (they are imported on first use: start-up stays fast, ../shared/DESIGN.md).
A status poll allocates a few hundred objects, so at 100 polls/s a full collection came every
few thousand requests and stopped the event loop for 100-160 ms of CPU (measured with ``gc.callbacks``
in the API processes under ``python -m bench service``, docs/hardening.md): every request in flight
waited, which is what put the paced p99 over its 25 ms.

:func:`install` moves what start-up made into the collector's permanent generation (``gc.freeze``: never
scanned again), and after each later full collection does the same when modules were imported since
the last freeze: what an import makes (modules, functions, classes) lives as long as the process, and
just after a full collection everything still tracked is alive. So each import burst costs one full
collection, and the ones after it scan only what was made since. Garbage is still collected as before;
the one cost is that objects alive at a freeze that later become garbage in a cycle are never freed,
bounded by what is alive at the few freezes (start-up and each first use of a new module).
"""

from __future__ import annotations

import gc
import sys
import threading
from dataclasses import dataclass


@dataclass
class HeapFreezer:
    """The process's freeze policy (one per process: :func:`install`). No lock: the callback runs inside
    the collector, in whichever thread allocated (a lock held there could be its own); ``gc.freeze`` is
    one step under the GIL, and two threads racing here only freeze twice."""

    modules_at_freeze: int = 0
    freezes: int = 0

    def freeze_now(self) -> int:
        """A full collection, then every object alive into the permanent generation; how many are there."""
        gc.collect()
        self._freeze()
        return gc.get_freeze_count()

    def after_collection(self, phase: str, info: dict[str, int]) -> None:
        """A ``gc.callbacks`` entry: after a full collection, freeze if modules were imported since the last one."""
        if phase == "stop" and info["generation"] == 2 and len(sys.modules) != self.modules_at_freeze:
            self._freeze()

    def _freeze(self) -> None:
        gc.freeze()
        self.modules_at_freeze = len(sys.modules)
        self.freezes += 1


_installed: HeapFreezer | None = None
_install_lock = threading.Lock()


def install() -> HeapFreezer:
    """Freeze the heap now and after each full collection that follows new imports (once per process;
    a second call returns the first's policy after freezing again)."""
    global _installed
    with _install_lock:
        if _installed is None:
            _installed = HeapFreezer()
            gc.callbacks.append(_installed.after_collection)
        freezer = _installed
    freezer.freeze_now()
    return freezer
