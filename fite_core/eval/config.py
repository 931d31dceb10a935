"""Typed configuration of the evaluation (paper 4.1), with named presets.

:class:`EvalConfig` holds the screened Poisson parameters used to mesh every predicted point
cloud (:class:`fite_core.data.poisson.PoissonConfig`), and the metric mode, the sample
counts and the query chunking (:mod:`fite_core.eval.metrics`).

Presets (:data:`EVAL_PRESETS`, :meth:`EvalConfig.preset`):

- ``paper``: the paper's protocol: Poisson meshing at octree depth 9, 200k surface samples on
  each mesh, exact point-to-surface distances both ways.
- ``fast``: the same protocol with 20k samples and depth 8 (tests, quick CLI runs); figures
  are noisier and the Poisson surface a little smoother than with ``paper``.
- ``points``: the point-based variant: no meshing, the predicted points are used as they are,
  with 50k ground-truth surface samples (see :mod:`fite_core.eval.metrics` for how it differs).

Depth 9 for ``paper``: on a person ~1.8 m tall the finest octree cell is 1.1 x 1.8 m / 2^9
≈ 4 mm, finer than the ~6 mm spacing of a 50k-point avatar on ~2 m² of surface, so the mesh
keeps the detail the points carry; the meshing error it adds on a clean body is measured in
``bench/bench_eval.py`` (``eval.poisson_floor.*``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import Any, Literal

from fite_core.config_io import check_positive_int
from fite_core.data.poisson import PoissonConfig
from fite_core.errors import InvalidInputError

EvalMode = Literal["protocol", "points"]
EVAL_MODES: tuple[str, ...] = ("protocol", "points")

PAPER_SAMPLES = 200_000
FAST_SAMPLES = 20_000
POINTS_GT_SAMPLES = 50_000
DEFAULT_CHUNK = 50_000
MAX_SAMPLES = 10_000_000
ALL_WORKERS = -1  # scipy cKDTree: every core


@dataclass(frozen=True)
class EvalConfig:
    """How one frame is scored (see :mod:`fite_core.eval.metrics`).

    Attributes:
        mode: ``"protocol"`` (Poisson mesh of the prediction, surface samples on both meshes) or
            ``"points"`` (the predicted points as they are).
        num_samples: surface samples per mesh (``protocol``: on both meshes; ``points``: on the
            ground-truth mesh only).
        poisson: Poisson parameters (``protocol`` only).
        chunk_size: query points per point-to-surface chunk (bounds memory; cancellation is
            checked between chunks).
        seed: seed of the surface samples (the prediction's samples use ``seed``, the ground
            truth's ``seed + 1``); the same seed gives the same figures.
        workers: KD-tree query threads (``-1``: every core).
    """

    mode: EvalMode = "protocol"
    num_samples: int = PAPER_SAMPLES
    poisson: PoissonConfig = PoissonConfig()
    chunk_size: int = DEFAULT_CHUNK
    seed: int = 0
    workers: int = ALL_WORKERS

    def __post_init__(self) -> None:
        if self.mode not in EVAL_MODES:
            raise InvalidInputError(f"evaluation mode {self.mode!r}", " | ".join(EVAL_MODES))
        check_positive_int("num_samples", self.num_samples, MAX_SAMPLES)
        check_positive_int("chunk_size", self.chunk_size)
        if not isinstance(self.poisson, PoissonConfig):
            raise InvalidInputError(f"poisson is a {type(self.poisson).__name__}", "a PoissonConfig")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise InvalidInputError(f"seed = {self.seed!r}", "an integer >= 0")
        workers = self.workers
        if isinstance(workers, bool) or not isinstance(workers, int) or workers == 0 or workers < ALL_WORKERS:
            raise InvalidInputError(f"workers = {self.workers!r}", "a positive integer, or -1 for every core")

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> EvalConfig:
        """A named preset (``paper`` | ``fast`` | ``points``) with top-level fields replaced by keyword."""
        if name not in EVAL_PRESETS:
            raise InvalidInputError(f"unknown evaluation preset {name!r}", " | ".join(EVAL_PRESETS))
        return replace(EVAL_PRESETS[name], **overrides)

    def to_dict(self) -> dict[str, Any]:
        """Plain values only (JSON-serialisable)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> EvalConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise InvalidInputError(f"unknown evaluation config keys {unknown}", ", ".join(sorted(known)))
        kwargs = dict(d)
        if "poisson" in kwargs and isinstance(kwargs["poisson"], dict):
            poisson_known = {f.name for f in fields(PoissonConfig)}
            bad = sorted(set(kwargs["poisson"]) - poisson_known)
            if bad:
                raise InvalidInputError(f"unknown poisson config keys {bad}", ", ".join(sorted(poisson_known)))
            kwargs["poisson"] = PoissonConfig(**kwargs["poisson"])
        return cls(**kwargs)


def resolve_config(config: EvalConfig | str) -> EvalConfig:
    """An :class:`EvalConfig` given as itself or by preset name."""
    if isinstance(config, EvalConfig):
        return config
    if isinstance(config, str):
        return EvalConfig.preset(config)
    raise InvalidInputError(f"evaluation config of type {type(config).__name__}", "an EvalConfig or a preset name")


EVAL_PRESETS: dict[str, EvalConfig] = {
    "paper": EvalConfig(mode="protocol", num_samples=PAPER_SAMPLES, poisson=PoissonConfig(depth=9)),
    "fast": EvalConfig(mode="protocol", num_samples=FAST_SAMPLES, poisson=PoissonConfig(depth=8)),
    "points": EvalConfig(mode="points", num_samples=POINTS_GT_SAMPLES),
}
