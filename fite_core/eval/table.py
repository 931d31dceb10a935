"""Table-1-style results: methods x outfits, Chamfer-L2 x 10^5 and cosine similarity.

:class:`EvalTable` holds one :class:`CellResult` per (method, outfit) (the mean over frames, and
the frames themselves). :meth:`EvalTable.to_markdown` writes it like paper Table 1: methods as
rows, outfits as columns, each cell ``chamfer/cosine`` (e.g. ``0.455/0.963``), ``n/a`` where a
method has no result for an outfit; with :attr:`EvalTable.budgets`, a last column says how each
method was trained; with :attr:`EvalTable.floors`, a trained method's cell that is worse (higher
Chamfer) than its floor's (the same model before training) is marked and explained under the table.
:meth:`EvalTable.to_dict` gives the raw numbers (JSON).
Files are written atomically (:mod:`fite_core.atomic`).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fite_core.atomic import atomic_open
from fite_core.errors import InvalidInputError
from fite_core.eval.metrics import CHAMFER_TABLE_SCALE, FrameMetrics

DEFAULT_DIGITS = 3
MISSING_CELL = "n/a"
METHOD_HEADER = "Method"
BUDGET_HEADER = "Training budget"
FLOOR_MARK = " (worse than its floor)"
JSON_INDENT = 2
FORMAT_VERSION = 1


@dataclass(frozen=True)
class CellResult:
    """One method on one outfit.

    Attributes:
        chamfer: mean over frames of the normalised Chamfer-L2 (not x 10^5).
        cosine: mean over frames of the cosine similarity.
        frames: the per-frame figures (empty when the cell was built from numbers).
    """

    chamfer: float
    cosine: float
    frames: tuple[FrameMetrics, ...] = ()

    @property
    def chamfer_scaled(self) -> float:
        """Chamfer-L2 x 10^5, as in the paper's tables."""
        return self.chamfer * CHAMFER_TABLE_SCALE

    @classmethod
    def from_frames(cls, frames: Sequence[FrameMetrics]) -> CellResult:
        if not frames:
            raise InvalidInputError("a result cell with no frames", "at least one evaluated frame")
        return cls(
            chamfer=math.fsum(f.chamfer for f in frames) / len(frames),
            cosine=math.fsum(f.cosine for f in frames) / len(frames),
            frames=tuple(frames),
        )


def _check_names(kind: str, names: Sequence[str]) -> tuple[str, ...]:
    names = tuple(names)
    if not names:
        raise InvalidInputError(f"no {kind}s", f"at least one {kind}")
    for name in names:
        if not isinstance(name, str) or not name or "|" in name or "\n" in name:
            raise InvalidInputError(f"{kind} name {name!r}", "a non-empty string without '|' or line breaks")
    if len(set(names)) != len(names):
        raise InvalidInputError(f"repeated {kind} names in {list(names)}", f"distinct {kind} names")
    return names


@dataclass(frozen=True, eq=False)
class EvalTable:
    """Results of several methods on several outfits.

    Attributes:
        methods: row order.
        outfits: column order.
        cells: ``cells[method][outfit]``; a missing entry is shown as ``n/a``.
        config: the evaluation config used (``EvalConfig.to_dict()``), kept in the JSON.
        digits: decimals in the markdown cells.
        budgets: per method, how it was trained (its training budget); when given, the markdown
            has a last column with it and the JSON a ``budgets`` entry.
        floors: trained method -> its floor method (both rows of the table): a cell worse than the
            floor's cell of the same outfit is marked ``(worse than its floor)``.
    """

    methods: tuple[str, ...]
    outfits: tuple[str, ...]
    cells: Mapping[str, Mapping[str, CellResult]]
    config: dict[str, Any] | None = None
    digits: int = DEFAULT_DIGITS
    budgets: Mapping[str, str] | None = None
    floors: Mapping[str, str] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "methods", _check_names("method", self.methods))
        object.__setattr__(self, "outfits", _check_names("outfit", self.outfits))
        for method, text in (self.budgets or {}).items():
            if method not in self.methods:
                raise InvalidInputError(f"budget of unknown method {method!r}", f"one of {list(self.methods)}")
            if not isinstance(text, str) or "|" in text or "\n" in text:
                raise InvalidInputError(f"budget of {method!r}: {text!r}", "one line of text without '|'")
        for method, floor in (self.floors or {}).items():
            if method not in self.methods or floor not in self.methods or method == floor:
                raise InvalidInputError(
                    f"floor {floor!r} of {method!r}", f"two different methods of {list(self.methods)}"
                )
        for method, row in self.cells.items():
            if method not in self.methods:
                raise InvalidInputError(f"results for unknown method {method!r}", f"one of {list(self.methods)}")
            for outfit, cell in row.items():
                if outfit not in self.outfits:
                    raise InvalidInputError(f"results for unknown outfit {outfit!r}", f"one of {list(self.outfits)}")
                if not (math.isfinite(cell.chamfer) and math.isfinite(cell.cosine)):
                    raise InvalidInputError(
                        f"{method}/{outfit}: chamfer {cell.chamfer}, cosine {cell.cosine}", "finite numbers"
                    )

    @classmethod
    def from_scores(
        cls, scores: Mapping[str, Mapping[str, tuple[float, float]]], config: dict[str, Any] | None = None
    ) -> EvalTable:
        """A table from ``scores[method][outfit] = (chamfer, cosine)`` (chamfer normalised, not x 10^5)."""
        methods = list(scores)
        outfits: list[str] = []
        for row in scores.values():
            outfits += [o for o in row if o not in outfits]
        cells = {m: {o: CellResult(float(c), float(s)) for o, (c, s) in row.items()} for m, row in scores.items()}
        return cls(methods=tuple(methods), outfits=tuple(outfits), cells=cells, config=config)

    def cell(self, method: str, outfit: str) -> CellResult | None:
        return self.cells.get(method, {}).get(outfit)

    def worse_than_floor(self, method: str, outfit: str) -> bool:
        """The method's Chamfer on the outfit is higher than its floor's (False without a floor or cell)."""
        floor = (self.floors or {}).get(method)
        c, f = self.cell(method, outfit), self.cell(floor, outfit) if floor else None
        return c is not None and f is not None and c.chamfer > f.chamfer

    def format_cell(self, method: str, outfit: str) -> str:
        c = self.cell(method, outfit)
        if c is None:
            return MISSING_CELL
        mark = FLOOR_MARK if self.worse_than_floor(method, outfit) else ""
        return f"{c.chamfer_scaled:.{self.digits}f}/{c.cosine:.{self.digits}f}{mark}"

    def to_markdown(self) -> str:
        """The table in markdown (header, separator, one row per method; the budget column last when
        :attr:`budgets` is given), newline-terminated."""
        budget = [BUDGET_HEADER] if self.budgets is not None else []
        lines = [
            "| " + " | ".join((METHOD_HEADER, *self.outfits, *budget)) + " |",
            "|" + "---|" * (len(self.outfits) + 1 + len(budget)),
        ]
        for method in self.methods:
            cells = [method, *(self.format_cell(method, o) for o in self.outfits)]
            if self.budgets is not None:
                cells.append(self.budgets.get(method, MISSING_CELL))
            lines.append("| " + " | ".join(cells) + " |")
        flagged = [f"{m} on {o}" for m in self.methods for o in self.outfits if self.worse_than_floor(m, o)]
        if flagged:
            floors = ", ".join(f"{m}'s is {f}" for m, f in (self.floors or {}).items())
            lines += ["", f"Worse than its floor ({floors}): {', '.join(flagged)}. A bug to find, not a result."]
        return "\n".join(lines) + "\n"

    def to_dict(self) -> dict[str, Any]:
        """Raw numbers: per cell the mean Chamfer (normalised and x 10^5), the mean cosine, the frames."""
        results: dict[str, dict[str, Any]] = {}
        for method in self.methods:
            results[method] = {}
            for outfit in self.outfits:
                c = self.cell(method, outfit)
                results[method][outfit] = (
                    None
                    if c is None
                    else {
                        "chamfer": c.chamfer,
                        "chamfer_x1e5": c.chamfer_scaled,
                        "cosine": c.cosine,
                        "num_frames": len(c.frames),
                        "worse_than_floor": self.worse_than_floor(method, outfit),
                        "frames": [f.to_dict() for f in c.frames],
                    }
                )
        return {
            "format_version": FORMAT_VERSION,
            "metrics": {
                "chamfer": "Chamfer-L2 normalised by the GT bounding-box diagonal, mean of both directions",
                "chamfer_scale": CHAMFER_TABLE_SCALE,
                "cosine": "(|mean dot pred->GT| + |mean dot GT->pred|) / 2",
            },
            "methods": list(self.methods),
            "outfits": list(self.outfits),
            "config": self.config,
            "budgets": dict(self.budgets) if self.budgets is not None else None,
            "floors": dict(self.floors) if self.floors is not None else None,
            "results": results,
        }

    def write_markdown(self, path: str | os.PathLike[str]) -> Path:
        with atomic_open(path, "w") as fh:
            fh.write(self.to_markdown())
        return Path(path)

    def write_json(self, path: str | os.PathLike[str]) -> Path:
        text = json.dumps(self.to_dict(), indent=JSON_INDENT, allow_nan=False)
        with atomic_open(path, "w") as fh:
            fh.write(text + "\n")
        return Path(path)
