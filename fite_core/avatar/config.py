"""Typed configuration of stage two's networks and losses, with named presets.

:class:`AvatarNetConfig` holds the sizes of the pose encoder (one U-Net per view,
:class:`UNetConfig`), the shape decoder D (:class:`DecoderConfig`), the template corrector C
(:class:`CorrectorConfig`) and the per-outfit geometric features. :class:`LossConfig` holds the
weights of paper Eq. 10-13 and the schedules of the normal and residual terms. Presets: ``paper`` (the
reference's sizes: 256² maps, 7 down-sampling levels, ~2.6M parameters per U-Net, D 4 x 256) and
``cpu`` (128² maps, a narrower U-Net and decoder, chosen by measuring forward + backward on 2 CPU
cores: see ``bench/bench_avatar_nets.py``). All values are plain numbers, strings and tuples so a
config round-trips through JSON (:meth:`AvatarNetConfig.to_dict` / :meth:`AvatarNetConfig.from_dict`).

Everything stage two's training needs is :class:`AvatarTrainConfig` (networks, position maps,
losses, optimisation), with the presets ``paper``, ``cpu`` and ``tiny`` (:data:`AVATAR_TRAIN_PRESETS`).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any, Literal, get_args

from fite_core.avatar.batches import DEFAULT_OUTFIT_SAMPLING, OUTFIT_SAMPLINGS, steps_per_epoch
from fite_core.avatar.render import RenderConfig
from fite_core.config_io import check_positive, config_from_dict
from fite_core.errors import InvalidInputError

NUM_VIEWS = 4
BOTTLENECK_SIZE = 2  # the U-Net halves the maps until they are 2 x 2 (256² -> 7 levels, 128² -> 6)

REFERENCE_RESIDUAL_SCALE = 0.01  # metres per unit of the residual head
REFERENCE_CORRECTION_SCALE = 0.005  # metres per unit of the corrector's output
REFERENCE_GEOM_INIT_STD = 0.01
REFERENCE_EPOCHS = 401
REFERENCE_NORMAL_START_EPOCH = 250

GeomFeatureKind = Literal["per_point", "body_surface"]
GEOM_FEATURE_KINDS: tuple[str, ...] = get_args(GeomFeatureKind)
Normalization = Literal["batch", "group", "none"]
NORMALIZATIONS: tuple[str, ...] = get_args(Normalization)


def _non_negative(name: str, value: float) -> None:
    if isinstance(value, bool) or not value >= 0:
        raise InvalidInputError(f"{name} = {value!r}", "a number >= 0")


def _positive_widths(name: str, widths: tuple[int, ...], count: int | None = None) -> None:
    if not widths or any(isinstance(w, bool) or not isinstance(w, int) or w < 1 for w in widths):
        raise InvalidInputError(f"{name} = {widths!r}", "a non-empty tuple of positive integers")
    if count is not None and len(widths) != count:
        raise InvalidInputError(f"{name} has {len(widths)} entries", f"{count} entries")


def levels_for_resolution(resolution: int) -> int:
    """Down-sampling levels that bring a ``resolution``² map to 2 x 2 (256 -> 7, 128 -> 6)."""
    levels = math.log2(resolution / BOTTLENECK_SIZE)
    if resolution < 2 * BOTTLENECK_SIZE or levels != int(levels):
        raise InvalidInputError(f"position-map resolution {resolution}", "a power of two >= 4")
    return int(levels)


@dataclass(frozen=True)
class UNetConfig:
    """One U-Net per view: position map (3 channels) -> feature map (``out_channels``) of the same size.

    Attributes:
        resolution: map size H = W in pixels; the depth follows it (:func:`levels_for_resolution`).
        widths: channels after each down-sampling level, one entry per level (shallow first).
        out_channels: feature channels per view (C_pose = ``NUM_VIEWS`` x this).
        leaky_slope: negative slope of the encoder's LeakyReLU.
    """

    resolution: int = 256
    widths: tuple[int, ...] = (32, 64, 128, 128, 128, 128, 160)
    out_channels: int = 16
    leaky_slope: float = 0.2

    def __post_init__(self) -> None:
        _positive_widths("unet.widths", self.widths, levels_for_resolution(self.resolution))
        check_positive("unet.out_channels", self.out_channels)
        _non_negative("unet.leaky_slope", self.leaky_slope)

    @property
    def levels(self) -> int:
        return levels_for_resolution(self.resolution)


@dataclass(frozen=True)
class DecoderConfig:
    """Shape decoder D: per-point MLP on [pose feature, g_k, canonical xyz].

    Attributes:
        trunk_widths: widths of the layers before the skip (the paper: 4 x 256).
        head_widths: hidden widths of each head (residual, normal); each ends with a 3-wide layer.
            The first head layer takes ``[trunk output, decoder input]`` (the skip).
        softplus_beta: sharpness of the Softplus activations (after the normalisation).
        normalization: what follows each hidden Linear layer. ``batch`` (the reference): BatchNorm
            over all points of the batch (running statistics at animation); ``group``: GroupNorm over
            ``norm_groups`` groups of each point's own channels (the same in training and at
            animation, and no point's output depends on the other poses or outfits of its batch);
            ``none``: no normalisation.
        norm_groups: groups of ``group`` (every width must be a multiple of it).

    The presets keep ``batch``: with every outfit in every batch (``outfit_sampling="every_outfit"``, the
    default) its two modes agree within 1% on the training batches of three outfits (tiny preset, 120
    steps: ``pop`` 0.5%, ``fite`` 0.7% at batch 2 raised to 3; at most 0.9% for either at batch 6 over
    three seeds), so nothing calls for another normalisation. Measured before, with the reference's
    ``frames`` sampling (tight beside skirt and dress, held-out Chamfer x1e-5): BatchNorm's modes 6.3%
    apart for ``pop``; with ``group`` they agree by construction, but ``pop``'s tight trained alone is 7%
    worse (5.78 against 5.39) and beside the others no better than with ``batch`` at batch 4 (7.36
    against 6.08); ``none`` trains far worse (11.68).
    """

    trunk_widths: tuple[int, ...] = (256, 256, 256, 256)
    head_widths: tuple[int, ...] = (256, 256)
    softplus_beta: float = 1.0
    normalization: Normalization = "batch"
    norm_groups: int = 8

    def __post_init__(self) -> None:
        _positive_widths("decoder.trunk_widths", self.trunk_widths)
        _positive_widths("decoder.head_widths", self.head_widths)
        check_positive("decoder.softplus_beta", self.softplus_beta)
        if self.normalization not in NORMALIZATIONS:
            raise InvalidInputError(f"decoder.normalization = {self.normalization!r}", " | ".join(NORMALIZATIONS))
        g = self.norm_groups
        if isinstance(g, bool) or not isinstance(g, int) or g < 1:
            raise InvalidInputError(f"decoder.norm_groups = {g!r}", "a positive integer")
        if self.normalization == "group" and any(w % g for w in (*self.trunk_widths, *self.head_widths)):
            raise InvalidInputError(
                f"decoder widths {self.trunk_widths} / {self.head_widths} with norm_groups = {g}",
                "widths that are multiples of norm_groups",
            )


@dataclass(frozen=True)
class CorrectorConfig:
    """Template corrector C: MLP on g_k only -> 3D correction (x ``scale``) added before LBS.

    Attributes:
        hidden_widths: hidden layers (the paper: 3 x 64, plus the 3-wide output layer = 4 layers).
        scale: metres per unit of output (the reference: 0.005).
        softplus_beta: sharpness of the Softplus activations.
    """

    hidden_widths: tuple[int, ...] = (64, 64, 64)
    scale: float = REFERENCE_CORRECTION_SCALE
    softplus_beta: float = 1.0

    def __post_init__(self) -> None:
        _positive_widths("corrector.hidden_widths", self.hidden_widths)
        check_positive("corrector.scale", self.scale, "a positive scale in metres")
        check_positive("corrector.softplus_beta", self.softplus_beta)


_SECTIONS: dict[str, type] = {"unet": UNetConfig, "decoder": DecoderConfig, "corrector": CorrectorConfig}


@dataclass(frozen=True)
class AvatarNetConfig:
    """Stage two's networks.

    Attributes:
        unet, decoder, corrector: the sections above.
        num_views: views of the position maps (one U-Net each; the reference: 4).
        geom_dim: C_geom, size of the per-point geometric feature g_k.
        geom_init_std: g_k is initialised N(0, geom_init_std²) (``body_surface``: the vertex codes).
        geom_features: how g_k is made during training. ``per_point`` (FITE): one auto-decoded row
            per template point. ``body_surface`` (the ``pop`` baseline, POP's feature map): auto-decoded
            codes on the vertices of the outfit's canonical mesh, smoothed over the mesh by
            ``geom_smoothing_layers`` graph convolutions shared across outfits, interpolated
            barycentrically at each point (:mod:`fite_core.avatar.surface_features`). Either way the
            trained avatar stores one row per point.
        geom_smoothing_layers: graph convolutions of ``body_surface`` (POP: 3 conv layers; 0: none).
        residual_scale: metres per unit of the residual head (the reference: 0.01; POP: 0.02).
        use_corrector: build the template corrector C (FITE); False: no C, c_k = 0 (POP has none).
        zero_init_outputs: zero the last layer of the residual head and of C, so that with g = 0
            the avatar starts exactly at the LBS-posed template.
        device: torch device of the parameters.
    """

    unet: UNetConfig = field(default_factory=UNetConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    corrector: CorrectorConfig = field(default_factory=CorrectorConfig)
    num_views: int = NUM_VIEWS
    geom_dim: int = 64
    geom_init_std: float = REFERENCE_GEOM_INIT_STD
    geom_features: GeomFeatureKind = "per_point"
    geom_smoothing_layers: int = 3
    residual_scale: float = REFERENCE_RESIDUAL_SCALE
    use_corrector: bool = True
    zero_init_outputs: bool = True
    device: str = "cpu"

    def __post_init__(self) -> None:
        check_positive("num_views", self.num_views)
        check_positive("geom_dim", self.geom_dim)
        _non_negative("geom_init_std", self.geom_init_std)
        if self.geom_features not in GEOM_FEATURE_KINDS:
            raise InvalidInputError(f"geom_features = {self.geom_features!r}", " | ".join(GEOM_FEATURE_KINDS))
        n = self.geom_smoothing_layers
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise InvalidInputError(f"geom_smoothing_layers = {n!r}", "an integer >= 0")
        check_positive("residual_scale", self.residual_scale, "a positive scale in metres")

    @property
    def pose_dim(self) -> int:
        """C_pose: concatenated pixel-aligned features of all views."""
        return self.num_views * self.unet.out_channels

    @property
    def resolution(self) -> int:
        return self.unet.resolution

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> AvatarNetConfig:
        """A named preset (``paper`` | ``cpu``) with top-level fields replaced by keyword."""
        if name not in AVATAR_NET_PRESETS:
            raise InvalidInputError(f"unknown avatar network preset {name!r}", " | ".join(AVATAR_NET_PRESETS))
        return replace(AVATAR_NET_PRESETS[name], **overrides)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able values."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> AvatarNetConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise :class:`InvalidInputError`."""
        return config_from_dict(cls, d, _SECTIONS, "avatar network")


def stepped_factor(step: int, total: int, start_fraction: float, every_fraction: float, rate: float) -> float:
    """``rate ** ((step - start) // every)`` from ``start`` on, 1 before (POP's ``adjust_loss_weights``
    with steps for epochs): ``start = round(start_fraction x total)``, ``every = max(1, round(every_fraction
    x total))`` steps. POP's 250 and 400 of 500 epochs are the fractions 0.5 and 0.8."""
    if total < 1 or step < 0:
        raise InvalidInputError(f"step {step} of {total}", "0 <= step and total >= 1")
    start = int(round(start_fraction * total))
    if step < start:
        return 1.0
    every = max(1, int(round(every_fraction * total)))
    return float(rate ** ((step - start) // every))


_FRACTIONS = ("normal_start_fraction", "residual_decay_start_fraction")
_PERIODS = ("normal_ramp_every_fraction", "residual_decay_every_fraction")
_RATES = ("normal_ramp", "residual_decay")


@dataclass(frozen=True)
class LossConfig:
    """Weights of paper Eq. 10-13 (the reference's values) and the schedules of the normal and residual terms.

    The schedules work on the step's fraction of the run (FITE's and POP's epochs become steps).
    With the defaults (FITE's behaviour) the normal term is ``normal_warmup`` then ``normal`` and the
    residual term is ``residual`` throughout; POP's schedule (``pop_config`` of the ``pop`` baseline) ramps
    the first and decays the second in steps (:func:`stepped_factor`).

    Attributes:
        point_to_plane: weight of the pred -> GT point-to-plane Chamfer term (squared, metres²).
        point_to_point: weight of the GT -> pred point-to-point Chamfer term (squared, metres²).
        normal: weight of the normal L1 term once it is switched on.
        normal_warmup: weight of the normal term before it is switched on ("held at ~0"; POP:
            ``normal`` x 1e-6).
        normal_start_fraction: fraction of training after which the normal term gets ``normal``
            (the reference: epoch 250 of 401; POP: 250 of 500).
        normal_ramp: from the start on, the normal weight is multiplied by this every
            ``normal_ramp_every_fraction`` of the run (1: constant, FITE; POP: 1.05 every 400 epochs).
        normal_ramp_every_fraction: the ramp's period as a fraction of the run (POP: 400 / 500 = 0.8).
        residual: weight of the L2 regulariser of the residuals r_k (metres²).
        residual_decay: from ``residual_decay_start_fraction`` on, the residual weight is multiplied by
            this every ``residual_decay_every_fraction`` of the run (1: constant, FITE; POP: 0.85 every
            400 epochs from epoch 250).
        residual_decay_start_fraction: when the decay starts (POP: 250 / 500 = 0.5).
        residual_decay_every_fraction: the decay's period as a fraction of the run (POP: 0.8).
        correction: weight of the L2 regulariser of the template corrections c_k (metres²).
        geom: weight of the L2 regulariser of the geometric features g_k.
    """

    point_to_plane: float = 1e4
    point_to_point: float = 1e4
    normal: float = 1.0
    normal_warmup: float = 0.0
    normal_start_fraction: float = REFERENCE_NORMAL_START_EPOCH / REFERENCE_EPOCHS
    normal_ramp: float = 1.0
    normal_ramp_every_fraction: float = 1.0
    residual: float = 2e3
    residual_decay: float = 1.0
    residual_decay_start_fraction: float = 1.0
    residual_decay_every_fraction: float = 1.0
    correction: float = 4e2
    geom: float = 1.0

    def __post_init__(self) -> None:
        for f in fields(self):
            _non_negative(f.name, getattr(self, f.name))
        for name in _FRACTIONS:
            if getattr(self, name) > 1:
                raise InvalidInputError(f"{name} = {getattr(self, name)}", "a fraction in [0, 1]")
        for name in _PERIODS:
            check_positive(name, getattr(self, name), "a positive fraction of the run")
        for name in _RATES:
            check_positive(name, getattr(self, name), "a positive factor (1: constant)")

    def normal_weight_at(self, epoch: int, num_epochs: int) -> float:
        """The normal term's weight in ``epoch`` (0-based) of ``num_epochs`` (or step of steps).

        ``normal_warmup`` before epoch ``round(normal_start_fraction x num_epochs)`` (250 of 401 with
        the reference's values), then ``normal`` x ``normal_ramp`` ** (periods since the start).
        """
        if num_epochs < 1 or epoch < 0:
            raise InvalidInputError(f"epoch {epoch} of {num_epochs}", "0 <= epoch and num_epochs >= 1")
        if epoch < self.normal_start_epoch(num_epochs):
            return self.normal_warmup
        ramp = stepped_factor(
            epoch, num_epochs, self.normal_start_fraction, self.normal_ramp_every_fraction, self.normal_ramp
        )
        return self.normal * ramp

    def normal_start_epoch(self, num_epochs: int) -> int:
        """First epoch with the full normal weight."""
        return int(round(self.normal_start_fraction * num_epochs))

    def residual_weight_at(self, step: int, total: int) -> float:
        """The residual regulariser's weight at ``step`` (0-based) of ``total``: ``residual``, times
        ``residual_decay`` ** (periods since ``residual_decay_start_fraction``) once the decay has started."""
        decay = stepped_factor(
            step, total, self.residual_decay_start_fraction, self.residual_decay_every_fraction, self.residual_decay
        )
        return self.residual * decay

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> LossConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise :class:`InvalidInputError`."""
        return config_from_dict(cls, d, {}, "loss")


# The cpu networks (128² maps, 6 levels), chosen by forward + backward time of 4 poses x 4 views on
# 2 (loaded) cores: the full-resolution levels dominate the U-Net's cost, so the first widths are
# small (8, 16) and the deep ones nearly free; ~0.34M parameters per U-Net. Figures:
# bench/bench_avatar_nets.py (about 0.55 s per batch for the 4 U-Nets, 1.7 s for D at 10k points,
# 1 thread).
CPU_UNET = UNetConfig(resolution=128, widths=(8, 16, 32, 64, 64, 64), out_channels=16)
CPU_DECODER = DecoderConfig(trunk_widths=(128, 128, 128, 128), head_widths=(128, 128))

AVATAR_NET_PRESETS: dict[str, AvatarNetConfig] = {
    "paper": AvatarNetConfig(),
    "cpu": AvatarNetConfig(unet=CPU_UNET, decoder=CPU_DECODER),
}


@dataclass(frozen=True)
class AvatarTrainConfig:
    """Stage two's training settings.

    Attributes:
        net: the networks (a preset of :class:`AvatarNetConfig`).
        render: the position maps (its resolution must equal the U-Nets').
        loss: loss weights and normal schedule.
        lr_net: Adam learning rate of the U-Nets, C and D (the reference: 3e-4).
        lr_geom: Adam learning rate of the geometric features (the reference: 5e-4).
        batch_size: scans per step (the reference: 4).
        epochs: passes over every training scan when ``steps`` is None (the reference: 401).
        steps: total optimizer steps (None: from ``epochs``).
        outfit_sampling: how batches draw scans from the outfits (:mod:`fite_core.avatar.batches`):
            ``"every_outfit"`` (the default: every batch holds every outfit in equal shares, the batch
            raised to the number of outfits when smaller, each outfit's scans shuffled per epoch as the
            reference shuffles them), ``"frames"`` (the reference's: one shuffled dataset of every
            outfit's scans, so a batch mixes outfits but may miss some) or ``"balanced"`` (each outfit
            equally often in the stream, whatever its scan count). Why the default: with ``frames`` an
            outfit is missing from many batches and ``pop``'s outfits leaked into each other (see the
            module :mod:`fite_core.avatar.batches`).
        points_per_step: template points used per pose per step (None: all; with outfits of
            different sizes, the smallest template's count).
        gt_points_per_step: GT points per scan per step (None: all).
        num_threads: torch threads during training (None: leave torch's setting).
        seed: seed of the features' init and of every step's sampling.
        checkpoint_every: steps between checkpoints (0: at the end / on cancellation only).
        grad_clip_norm: global gradient-norm clip (None: none).
        recalibrate_batchnorm: once training is done, replace BatchNorm's running statistics (an
            exponential average that mostly follows the last batches) by their plain mean over one
            epoch of training batches (:mod:`fite_core.avatar.batchnorm`), so that animation (eval
            mode) normalises as training did on average. Off in the presets (the reference keeps the
            running averages): with the reference's ``frames`` sampling on the tiny preset it left
            ``pop``'s train/eval gap over three outfits where it was (6.5% against 6.3%; the gap was the
            spread of the batches' own statistics, batches holding different outfits, not the average's
            lag) and its held-out Chamfer within 1% (6.58 against 6.66 x1e-5); with every outfit in
            every batch the gap is under 1% without it.
        device: torch device.
    """

    net: AvatarNetConfig = field(default_factory=lambda: AvatarNetConfig.preset("paper"))
    render: RenderConfig = field(default_factory=lambda: RenderConfig.preset("paper"))
    loss: LossConfig = field(default_factory=LossConfig)
    lr_net: float = 3e-4
    lr_geom: float = 5e-4
    batch_size: int = 4
    epochs: int = 401
    steps: int | None = None
    outfit_sampling: str = DEFAULT_OUTFIT_SAMPLING
    points_per_step: int | None = None
    gt_points_per_step: int | None = None
    num_threads: int | None = None
    seed: int = 0
    checkpoint_every: int = 0
    grad_clip_norm: float | None = None
    recalibrate_batchnorm: bool = False
    device: str = "cpu"

    def __post_init__(self) -> None:
        for name in ("lr_net", "lr_geom"):
            if not getattr(self, name) > 0:
                raise InvalidInputError(f"{name} = {getattr(self, name)!r}", "a positive learning rate")
        for name in ("batch_size", "epochs", "steps", "points_per_step", "gt_points_per_step", "num_threads"):
            value = getattr(self, name)
            low = 0 if name == "steps" else 1
            if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < low):
                what = "an integer >= 0" if name == "steps" else "a positive integer"
                raise InvalidInputError(f"{name} = {value!r}", what + ("" if name == "batch_size" else " or None"))
        if not isinstance(self.recalibrate_batchnorm, bool):
            raise InvalidInputError(f"recalibrate_batchnorm = {self.recalibrate_batchnorm!r}", "true or false")
        if self.outfit_sampling not in OUTFIT_SAMPLINGS:
            raise InvalidInputError(f"outfit_sampling = {self.outfit_sampling!r}", " | ".join(OUTFIT_SAMPLINGS))
        if self.render.resolution != self.net.resolution:
            raise InvalidInputError(
                f"render resolution {self.render.resolution} != U-Net resolution {self.net.resolution}",
                "the same resolution for the position maps and the networks",
            )
        if self.render.num_views != self.net.num_views:
            raise InvalidInputError(f"{self.render.num_views} render views", f"{self.net.num_views} (one per U-Net)")

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> AvatarTrainConfig:
        """``paper`` (reference sizes, 401 epochs), ``cpu`` or ``tiny`` (for smoke tests only;
        quality is poor), see :data:`AVATAR_TRAIN_PRESETS`; fields replaced by keyword
        (``preset("tiny", steps=12)``)."""
        if name not in AVATAR_TRAIN_PRESETS:
            raise InvalidInputError(f"unknown avatar training preset {name!r}", " | ".join(AVATAR_TRAIN_PRESETS))
        return replace(AVATAR_TRAIN_PRESETS[name], **overrides)

    def total_steps(self, scans_per_outfit: list[int]) -> int:
        """``steps``, or ``epochs`` x the batches of one pass over every outfit's scans."""
        if self.steps is not None:
            return self.steps
        return self.epochs * steps_per_epoch(scans_per_outfit, self.batch_size, self.outfit_sampling)  # type: ignore[arg-type]

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["net"] = self.net.to_dict()
        d["render"] = self.render.to_dict()
        d["loss"] = self.loss.to_dict()
        return d


# cpu: the cpu networks at 128², 2000 template and 2000 GT points per scan per step; 1 thread
# (on the shared 2-core box one thread was as fast as two). Steps chosen so that three outfits
# train in well under 45 min: see bench/bench_avatar.py (seconds per step) and the report.
CPU_STEPS = 1500
CPU_POINTS_PER_STEP = 2000
CPU_GT_POINTS_PER_STEP = 2000

# tiny: for smoke tests only; quality is poor. 32² maps and small networks (below), 30 steps of
# 500 template and 500 GT points per scan, learning rates 1e-3 (at 3e-4 the loss does not move in
# 30 steps), 1 thread, a checkpoint every 5 steps (a run killed mid-way resumes from a step > 0).
# The reference rasteriser: no OpenGL, so it runs in any process (a forked Celery worker
# included, where OSMesa may be unusable) and at 32² it costs no more than OSMesa. Measured on a
# `fite synth --outfits skirt --frames 6` tiny template (3 scans, 2 cores): about 1 s of training.
TINY_RESOLUTION = 32
TINY_STEPS = 30
TINY_LR = 1e-3
TINY_BACKEND = "reference"
TINY_NET = AvatarNetConfig(
    unet=UNetConfig(resolution=TINY_RESOLUTION, widths=(4, 8, 16, 16), out_channels=8),
    decoder=DecoderConfig(trunk_widths=(64, 64), head_widths=(64,)),
    corrector=CorrectorConfig(hidden_widths=(16, 16)),
    geom_dim=16,
)

AVATAR_TRAIN_PRESETS: dict[str, AvatarTrainConfig] = {
    "paper": AvatarTrainConfig(),
    "cpu": AvatarTrainConfig(
        net=AvatarNetConfig.preset("cpu"),
        render=RenderConfig.preset("cpu"),
        steps=CPU_STEPS,
        points_per_step=CPU_POINTS_PER_STEP,
        gt_points_per_step=CPU_GT_POINTS_PER_STEP,
        num_threads=1,
        checkpoint_every=250,
    ),
    "tiny": AvatarTrainConfig(
        net=TINY_NET,
        render=RenderConfig(resolution=TINY_RESOLUTION, backend=TINY_BACKEND),
        lr_net=TINY_LR,
        lr_geom=TINY_LR,
        batch_size=2,
        steps=TINY_STEPS,
        points_per_step=500,
        gt_points_per_step=500,
        num_threads=1,
        checkpoint_every=5,
    ),
}
