"""Typed configuration of stage one (implicit templates) and its named presets.

The stage's config is :class:`TemplateConfig`, made of one small dataclass per concern:
the occupancy network (:class:`NetworkConfig`), the training samples (:class:`SamplingConfig`),
the correspondence search (:class:`CorrespondenceConfig`) and the aggregation over candidates
(:class:`AggregationConfig`). Presets: ``paper`` (the reference's 8 x 256 network) and ``cpu``
(a smaller network, chosen by measurement on 2 CPU cores: see ``bench/bench_template.py``).
All values are plain numbers, strings and tuples so a config round-trips through JSON.

Everything stage one needs is :class:`StageOneConfig`: the model above, the optimisation
(:class:`TemplateTrainConfig`) and the extraction (:class:`~fite_core.template.extract.ExtractionConfig`),
with the presets ``paper``, ``cpu`` and ``tiny`` (:data:`STAGE_ONE_PRESETS`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Any

from fite_core.config_io import check_positive, config_from_dict
from fite_core.errors import InvalidInputError
from fite_core.template.extract import ExtractionConfig

# SMPL joints the Broyden search starts from (pelvis, hips, knees, shoulders, elbows): FITE/SNARF's 9 bones.
DEFAULT_INIT_BONES: tuple[int, ...] = (0, 1, 2, 4, 5, 16, 17, 18, 19)

MODE_RECOMPUTE = "recompute"
MODE_CACHED = "cached"
CORRESPONDENCE_MODES = (MODE_RECOMPUTE, MODE_CACHED)

JACOBIAN_BONE = "bone"
JACOBIAN_FINITE_DIFFERENCE = "finite_difference"
JACOBIAN_INITS = (JACOBIAN_BONE, JACOBIAN_FINITE_DIFFERENCE)

SURFACE_FROM_POINTS = "points"
SURFACE_FROM_VERTICES = "vertices"
SURFACE_SOURCES = (SURFACE_FROM_POINTS, SURFACE_FROM_VERTICES)


def _choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise InvalidInputError(f"{name} = {value!r}", " | ".join(choices))


@dataclass(frozen=True)
class NetworkConfig:
    """Occupancy MLP in canonical space.

    Attributes:
        hidden_layers: number of hidden layers (each ``width`` wide).
        width: hidden width.
        skip_layer: index of the hidden layer whose input is ``[h, x] / √2`` plus the pose code
            (the paper: 4 of 8); must lie in ``[1, hidden_layers - 1]``.
        pose_code_dim: size of the pose embedding (a linear layer on the 69 non-root pose values / π).
        softplus_beta: sharpness of the Softplus activations.
        init_radius: radius (metres) of the sphere the network represents at initialisation.
        init_center: centre (metres, canonical space) of that sphere; the network subtracts it from
            its input. The default is the middle of an SMPL-like body's bounding box.
        init_logit_scale: the initial logit is about ``scale · (radius - |x - centre|)``; 1 (the
            reference's geometric init) gives soft initial probabilities (logit 0.1 at 10 cm inside).
    """

    hidden_layers: int = 8
    width: int = 256
    skip_layer: int = 4
    pose_code_dim: int = 8
    softplus_beta: float = 100.0
    init_radius: float = 0.6
    init_center: tuple[float, float, float] = (0.0, -0.3, 0.0)
    init_logit_scale: float = 1.0

    def __post_init__(self) -> None:
        check_positive("hidden_layers", self.hidden_layers)
        check_positive("width", self.width)
        check_positive("pose_code_dim", self.pose_code_dim)
        check_positive("softplus_beta", self.softplus_beta)
        check_positive("init_radius", self.init_radius, "a positive radius in metres")
        check_positive("init_logit_scale", self.init_logit_scale)
        if not 1 <= self.skip_layer <= self.hidden_layers - 1:
            raise InvalidInputError(
                f"skip_layer = {self.skip_layer} with {self.hidden_layers} hidden layers",
                f"an index in [1, {self.hidden_layers - 1}]",
            )
        if len(self.init_center) != 3:
            raise InvalidInputError(f"init_center = {self.init_center!r}", "3 coordinates in metres")


@dataclass(frozen=True)
class SamplingConfig:
    """Training samples of one scan (paper/reference: 5000 near-surface + 625 uniform points).

    Attributes:
        surface_points: near-surface samples per scan (surface points + Gaussian noise).
        uniform_points: uniform samples per scan in the box ``[-box_half_extent, box_half_extent]³``.
        noise_sigma: standard deviation (metres) of the noise added to each coordinate.
        box_half_extent: half side (metres) of the uniform box, centred on the origin of the scan
            with its translation removed.
        surface_source: ``"points"`` (the scan's uniform surface samples ``scan_pc``) or
            ``"vertices"`` (the mesh vertices, as the reference does).
        inside_threshold: generalised winding number above which a point is inside.
    """

    surface_points: int = 5000
    uniform_points: int = 625
    noise_sigma: float = 0.025
    box_half_extent: float = 1.8
    surface_source: str = SURFACE_FROM_POINTS
    inside_threshold: float = 0.5

    def __post_init__(self) -> None:
        if self.surface_points < 0 or self.uniform_points < 0 or self.surface_points + self.uniform_points == 0:
            raise InvalidInputError(
                f"surface_points = {self.surface_points}, uniform_points = {self.uniform_points}",
                "non-negative counts, at least one point in all",
            )
        check_positive("noise_sigma", self.noise_sigma, "a positive standard deviation in metres")
        check_positive("box_half_extent", self.box_half_extent, "a positive half side in metres")
        _choice("surface_source", self.surface_source, SURFACE_SOURCES)

    @property
    def points_per_scan(self) -> int:
        return self.surface_points + self.uniform_points


@dataclass(frozen=True)
class CorrespondenceConfig:
    """Broyden correspondence search (posed point -> canonical candidates) and its caching.

    Attributes:
        init_bones: joints whose inverse rigid transform gives one initialisation each.
        max_steps: Broyden iterations at most.
        tolerance: converged when the residual norm ``|LBS(p) - x|`` (metres) is below it.
        chunk_size: most (point, initialisation) pairs solved at once (bounds memory: about
            0.2 kB per pair plus the weight function's own needs).
        jacobian_init: ``"bone"`` (inverse rotation of the initialising bone: free, no weight
            gradient needed) or ``"finite_difference"`` (inverse of a central-difference Jacobian
            of the forward skinning at the start point; 6 extra weight evaluations).
        fd_step: step (metres) of the finite differences.
        mode: ``"recompute"`` (search at every training step: the reference's way) or ``"cached"``
            (search once per sample set and keep the result with the samples).
        resample_every: draw a new sample set (and, in ``cached`` mode, search again) every this
            many training steps.
        merge_distance: candidates of one point closer than this (metres) to a more accurate valid
            candidate of the same point are the same root reached from another start: they are
            marked not valid, so each root is evaluated and blended once (0 keeps duplicates, as
            the reference does; its soft blend then counts a root once per start that found it).
    """

    init_bones: tuple[int, ...] = DEFAULT_INIT_BONES
    max_steps: int = 50
    tolerance: float = 1e-5
    chunk_size: int = 1 << 17
    jacobian_init: str = JACOBIAN_BONE
    fd_step: float = 1e-3
    mode: str = MODE_CACHED
    resample_every: int = 100
    merge_distance: float = 1e-3

    def __post_init__(self) -> None:
        if not self.init_bones or any(isinstance(b, bool) or b < 0 for b in self.init_bones):
            raise InvalidInputError(f"init_bones = {self.init_bones!r}", "a non-empty tuple of joint indices")
        check_positive("max_steps", self.max_steps, "a positive number of iterations")
        check_positive("tolerance", self.tolerance, "a positive residual norm in metres")
        check_positive("chunk_size", self.chunk_size, "a positive number of (point, initialisation) pairs")
        check_positive("fd_step", self.fd_step, "a positive step in metres")
        check_positive("resample_every", self.resample_every, "a positive number of training steps")
        if not self.merge_distance >= 0:
            raise InvalidInputError(
                f"merge_distance = {self.merge_distance!r}", "a distance >= 0 in metres (0: keep all)"
            )
        _choice("jacobian_init", self.jacobian_init, JACOBIAN_INITS)
        _choice("mode", self.mode, CORRESPONDENCE_MODES)

    @property
    def num_inits(self) -> int:
        return len(self.init_bones)


@dataclass(frozen=True)
class AggregationConfig:
    """How the candidates of a posed point are combined.

    Attributes:
        blend_sharpness: training blends candidate probabilities with weights softmax(s · p)
            over the valid candidates (the reference: s = 5).
    """

    blend_sharpness: float = 5.0

    def __post_init__(self) -> None:
        check_positive("blend_sharpness", self.blend_sharpness)


_SECTIONS: dict[str, type] = {
    "network": NetworkConfig,
    "sampling": SamplingConfig,
    "correspondence": CorrespondenceConfig,
    "aggregation": AggregationConfig,
}


@dataclass(frozen=True)
class TemplateConfig:
    """Stage one's configuration (the pieces below the training loop).

    Attributes:
        network, sampling, correspondence, aggregation: the sections above.
        device: torch device of the computation (``"cpu"``, ``"cuda"``, ...).
        seed: seed of the sampling RNG and the network initialisation.
    """

    network: NetworkConfig = field(default_factory=NetworkConfig)
    sampling: SamplingConfig = field(default_factory=SamplingConfig)
    correspondence: CorrespondenceConfig = field(default_factory=CorrespondenceConfig)
    aggregation: AggregationConfig = field(default_factory=AggregationConfig)
    device: str = "cpu"
    seed: int = 0

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> TemplateConfig:
        """A named preset (``paper`` | ``cpu``) with top-level fields replaced by keyword."""
        if name not in TEMPLATE_PRESETS:
            raise InvalidInputError(f"unknown template preset {name!r}", " | ".join(TEMPLATE_PRESETS))
        return replace(TEMPLATE_PRESETS[name], **overrides)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able values (tuples become lists)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TemplateConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise :class:`InvalidInputError`."""
        return config_from_dict(cls, d, _SECTIONS, "template")


# The cpu network: 5 hidden layers x 128 (skip at 3): see the measurements in bench/bench_template.py.
CPU_NETWORK = NetworkConfig(hidden_layers=5, width=128, skip_layer=3)

# The cpu preset starts sharper (init_logit_scale 30): with the cpu training settings of
# fite_core.template.train it reached a canonical IoU of 0.88 on the synthetic `tight` outfit in
# 300 steps (12 scans, 64³ field), where the reference's scale 1 had not left 0.6.
CPU_INIT_LOGIT_SCALE = 30.0

# The cpu preset draws a new sample set every 250 steps (the reference redraws every step; the
# default here is 100): measured on the synthetic dress (12 scans, 64³ field), the search share of
# the training time fell from 19% to 7% with the same template quality (IoU 0.93 against the
# ground truth at the template's pose after 600-800 steps either way).
CPU_RESAMPLE_EVERY = 250

TEMPLATE_PRESETS: dict[str, TemplateConfig] = {
    "paper": TemplateConfig(),
    "cpu": TemplateConfig(
        network=replace(CPU_NETWORK, init_logit_scale=CPU_INIT_LOGIT_SCALE),
        correspondence=CorrespondenceConfig(resample_every=CPU_RESAMPLE_EVERY),
    ),
}


@dataclass(frozen=True)
class TemplateTrainConfig:
    """The optimisation of stage one (the reference: Adam 1e-3, clip 0.1, batch 8, 8001 steps).

    Attributes:
        steps: optimizer steps at most.
        batch_scans: scans per step.
        lr: Adam learning rate.
        grad_clip_norm: gradient-norm clip.
        check_every: how often (steps) the coarse-shape stop condition is evaluated.
        stop_sample_iou: stop once the posed-space IoU of the network's occupancy against the
            labels of the current sample set reaches this ("as soon as a coarse shape is
            available"); ``None``: run all ``steps``.
        checkpoint_every: checkpoint period in steps (0: at the end and on cancellation only).
        keep_best: every ``check_every`` steps (and after the last step), score the template the
            network would give by :func:`template_fidelity` (no ground truth needed) and extract
            the template of the best-scoring weights, not of the last ones.
        keep_best_tolerance: a later check scoring at most this below the best is preferred (it has
            trained longer); between checks of equal quality the score varies by ~0.01-0.02.
        fidelity_resolution: marching-cubes grid of that score's coarse extraction.
        fidelity_points: uniform points per scan of that score's volumetric IoUs.
        num_threads: torch threads during training and extraction (``None``: leave torch's
            setting); restored afterwards.
    """

    steps: int = 8001
    batch_scans: int = 8
    lr: float = 1e-3
    grad_clip_norm: float = 0.1
    check_every: int = 100
    stop_sample_iou: float | None = None
    checkpoint_every: int = 500
    keep_best: bool = False
    keep_best_tolerance: float = 0.02
    fidelity_resolution: int = 64
    fidelity_points: int = 20_000
    num_threads: int | None = None

    def __post_init__(self) -> None:
        n = self.num_threads
        if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 1):
            raise InvalidInputError(f"num_threads={n!r}", "a positive number of threads, or None")
        if self.steps < 1 or self.batch_scans < 1 or self.check_every < 1:
            raise InvalidInputError(
                f"steps={self.steps}, batch_scans={self.batch_scans}, check_every={self.check_every}",
                "positive integers",
            )
        if self.fidelity_resolution < 8 or self.fidelity_points < 1000:
            raise InvalidInputError(
                f"fidelity_resolution={self.fidelity_resolution}, fidelity_points={self.fidelity_points}",
                "a grid of at least 8 and at least 1000 points",
            )


@dataclass(frozen=True)
class StageOneConfig:
    """Everything stage one needs: model/sampling/search, optimisation, extraction."""

    model: TemplateConfig
    train: TemplateTrainConfig
    extraction: ExtractionConfig

    @classmethod
    def preset(cls, name: str) -> StageOneConfig:
        """A named preset: ``paper`` (the reference), ``cpu`` (the product's) or ``tiny`` (for
        smoke tests only; quality is poor); see :data:`STAGE_ONE_PRESETS`."""
        if name not in STAGE_ONE_PRESETS:
            raise InvalidInputError(f"unknown stage-one preset {name!r}", " | ".join(STAGE_ONE_PRESETS))
        return STAGE_ONE_PRESETS[name]

    def with_steps(self, steps: int) -> StageOneConfig:
        """The same config with at most ``steps`` optimizer steps (:class:`InvalidInputError` if < 1)."""
        return replace(self, train=replace(self.train, steps=steps))

    def to_dict(self) -> dict[str, Any]:
        return {"model": self.model.to_dict(), "train": asdict(self.train), "extraction": asdict(self.extraction)}


TINY_STEPS = 150
TINY_RESAMPLE_EVERY = 50

STAGE_ONE_PRESETS: dict[str, StageOneConfig] = {
    "paper": StageOneConfig(
        TemplateConfig.preset("paper"),
        TemplateTrainConfig(),
        ExtractionConfig(resolution=256, num_points=50_000),
    ),
    "cpu": StageOneConfig(
        TemplateConfig.preset("cpu"),
        # lr 5e-3 and clip 1.0 instead of the reference's 1e-3 / 0.1: measured on `fite synth`
        # data, the reference settings need thousands of steps for a coarse shape.
        # keep_best: the template of the weights whose template, posed by LBS, best explains the scans.
        TemplateTrainConfig(
            steps=1500, lr=5e-3, grad_clip_norm=1.0, stop_sample_iou=0.87, check_every=100, keep_best=True
        ),
        # 6000 template points keep stage-two animation above 5 frames/s on 2 cores.
        ExtractionConfig(resolution=128, num_points=6_000),
    ),
    # tiny: for smoke tests only; quality is poor. The cpu network, fewer samples, a fixed step
    # budget (no stop condition, no keep_best scoring), a checkpoint every 5 steps (a run killed
    # mid-way resumes from a step > 0) and a coarse extraction (64³, 3000 points): still one
    # watertight mesh that stage two accepts. Measured on `fite synth --outfits skirt --frames 6`
    # (3 training scans, 64³ field, 2 cores): 11 s of training, 15 s with the extraction, idle.
    # One torch thread: two are faster on an idle machine (7 s of training) but beside other busy
    # processes (a service and its tests on 2 cores, load 7) they took 3x the wall time (136 s
    # against 48 s) and 4x the CPU time.
    "tiny": StageOneConfig(
        TemplateConfig.preset(
            "cpu",
            sampling=SamplingConfig(surface_points=2000, uniform_points=250),
            correspondence=CorrespondenceConfig(resample_every=TINY_RESAMPLE_EVERY),
        ),
        TemplateTrainConfig(
            steps=TINY_STEPS, lr=5e-3, grad_clip_norm=1.0, check_every=50, checkpoint_every=5, num_threads=1
        ),
        ExtractionConfig(resolution=64, num_points=3_000),
    ),
}
