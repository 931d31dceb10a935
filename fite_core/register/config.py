"""Typed settings of the registration (pose, translation and shape fitted to bare scans), with presets.

- ``fast``: small grids and few steps, for tests and quick looks (a second or two per scan);
- ``default``: what ``fite register`` and the benchmark use.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from fite_core.config_io import check_positive, config_from_dict
from fite_core.errors import InvalidInputError


@dataclass(frozen=True)
class ScanPrepConfig:
    """How a scan is turned into what the fit reads.

    Attributes:
        points: surface samples drawn from a mesh (a point set is used as it is, subsampled to this).
        fit_points: scan points the scan-to-body term reads each step (a fixed random subset).
        sdf_voxel_m: voxel side of the scan's signed-distance grid, metres.
        sdf_margin_m: the grid's margin around the scan's bounding box, metres.
        sdf_neighbours: scan points whose planes average into each grid value.
        remove_floor: drop an upward-facing plane under the person (a floor the scanner saw).
        floor_tolerance_m: points this close above the floor plane go with it.
        min_height_m: a scan shorter than this (after units and up axis) is refused.
        max_height_m: a scan taller than this is refused (wrong units, most likely).
    """

    points: int = 20_000
    fit_points: int = 3000
    sdf_voxel_m: float = 0.02
    sdf_margin_m: float = 0.12
    sdf_neighbours: int = 8
    remove_floor: bool = True
    floor_tolerance_m: float = 0.012
    min_height_m: float = 0.5
    max_height_m: float = 2.6


@dataclass(frozen=True)
class LossWeights:
    """Weights and scales of the terms (see :mod:`fite_core.register.losses`).

    Attributes:
        outside: body points outside the scan surface (one-sided, squared metres).
        outside_start: the outside weight's factor at the start of a full stage; it grows geometrically
            to 1 over ``anneal_fraction`` of the steps.
        scan_to_body: scan points pulled onto the body where the clothing is tight (robust).
        robust_scale_m: scale of the robust scan-to-body term at the end of a fit: residuals much
            larger than this (loose clothing) pull little.
        robust_scale_start_m: its scale at the start of a fit (and in the rigid stage): a wide scale
            pulls limbs from afar; it shrinks geometrically to ``robust_scale_m`` over
            ``anneal_fraction`` of the steps.
        robust_cutoff: scan-to-body residuals are clamped to this many robust scales (0: not clamped): a
            scan point of loose clothing farther out costs the same wherever the body is.
        anneal_fraction: share of a stage's steps over which the scale shrinks.
        body_to_scan: body points pulled onto their nearest scan points (squared metres), at the start of
            a stage only: it brings limbs into the scan's limbs from afar, and fades to zero over
            ``anneal_fraction`` of the steps (loose clothing would keep the body off its place).
        cloth_offset_m: expected gap between the body and tight clothing, subtracted from the
            scan-to-body residual.
        joint_limits: pose components beyond their joint limits (squared radians).
        pose_l2: all joint rotations but the root, toward zero (squared radians).
        temporal: the pose toward the previous frame's in a sequence (squared radians).
        betas: the shape coefficients toward zero (the mean shape).
    """

    outside: float = 2.0e4
    outside_start: float = 0.05
    scan_to_body: float = 1.0
    robust_scale_m: float = 0.015
    robust_scale_start_m: float = 0.08
    robust_cutoff: float = 3.0
    anneal_fraction: float = 0.6
    body_to_scan: float = 1.0e3
    cloth_offset_m: float = 0.005
    joint_limits: float = 10.0
    pose_l2: float = 1.0e-3
    temporal: float = 2.0e-3
    betas: float = 1.0e-3


@dataclass(frozen=True)
class OptimConfig:
    """The optimisation of one scan.

    Attributes:
        body_points: body vertices posed each step (a fixed, evenly spread subset).
        yaw_candidates: facings tried from the scan's principal axes (2 or 4: every 180 or 90 degrees).
        rigid_steps: steps of the rigid stage (root orientation, translation) per candidate facing.
        full_candidates: the best rigid results that go on to the full stage (the best full fit is kept;
            in a sequence the neighbour's fit goes on as well).
        pose_steps: steps of the full stage (all joints, translation, betas) of a scan started afresh.
        sequence_steps: steps of the full stage of a frame started from the previous frame's fit.
        lr_rigid: Adam's learning rate in the rigid stage.
        lr_pose: Adam's learning rate for the joint rotations (radians) in the full stage.
        lr_transl: Adam's learning rate for the translation (metres) in the full stage.
        lr_betas: Adam's learning rate for the betas.
        final_lr_fraction: the learning rates decay (cosine) to this fraction at the last step.
        limb_search: after the full stage, search each limb's configuration over a fixed set
            (:mod:`fite_core.register.limbs`) and refine the moved pose for ``sequence_steps`` steps,
            kept when its objective is lower.
        correspondence_every: the nearest-point correspondences of the scan-to-body and body-to-scan
            terms are found again every this many steps (held in between; the last step always).
        num_threads: torch threads while fitting (``None``: torch's own setting).
        device: torch device of the fit.
        seed: seed of the point subsets.
    """

    body_points: int = 4000
    yaw_candidates: int = 4
    rigid_steps: int = 40
    full_candidates: int = 2
    pose_steps: int = 400
    sequence_steps: int = 200
    lr_rigid: float = 0.03
    lr_pose: float = 0.02
    lr_transl: float = 0.01
    lr_betas: float = 0.05
    final_lr_fraction: float = 0.1
    limb_search: bool = True
    correspondence_every: int = 1
    num_threads: int | None = None
    device: str = "cpu"
    seed: int = 0


@dataclass(frozen=True)
class RegisterConfig:
    """Settings of :func:`fite_core.register.fit.register_scans`.

    Attributes:
        preset: the preset these settings started from.
        prep: how scans are read (points, signed-distance grid, floor).
        loss: weights of the terms.
        optim: the optimisation.
        fit_betas: fit the shape (betas shared by all scans of the subject) when the body has a shape
            space; ``False`` keeps the body's mean shape.
        num_betas: shape coefficients fitted (at most the body's; ``None``: all of them).
    """

    preset: str = "default"
    prep: ScanPrepConfig = field(default_factory=ScanPrepConfig)
    loss: LossWeights = field(default_factory=LossWeights)
    optim: OptimConfig = field(default_factory=OptimConfig)
    fit_betas: bool = True
    num_betas: int | None = None

    def __post_init__(self) -> None:
        for section in (self.prep, self.loss, self.optim):
            for f in dataclasses.fields(section):
                value = getattr(section, f.name)
                if isinstance(value, bool) or f.name in ("device", "num_threads", "seed"):
                    continue
                if f.name in (
                    "pose_l2",
                    "temporal",
                    "betas",
                    "joint_limits",
                    "cloth_offset_m",
                    "scan_to_body",
                    "body_to_scan",
                    "robust_cutoff",
                ):
                    if not isinstance(value, int | float) or value < 0:
                        raise InvalidInputError(f"loss.{f.name} = {value!r}", "a non-negative number")
                    continue
                check_positive(f"{type(section).__name__}.{f.name}", value)
        if self.optim.yaw_candidates not in (1, 2, 4):
            raise InvalidInputError(f"optim.yaw_candidates = {self.optim.yaw_candidates}", "1, 2 or 4")
        if not 0 < self.optim.final_lr_fraction <= 1:
            raise InvalidInputError(f"optim.final_lr_fraction = {self.optim.final_lr_fraction}", "in (0, 1]")
        if self.prep.min_height_m >= self.prep.max_height_m:
            raise InvalidInputError("prep.min_height_m >= prep.max_height_m", "min_height_m < max_height_m")
        if self.optim.num_threads is not None:
            check_positive("optim.num_threads", self.optim.num_threads, "a positive number of threads, or None")
        if self.num_betas is not None:
            check_positive("num_betas", self.num_betas, "a positive number of shape coefficients, or None")

    @classmethod
    def preset_config(cls, name: str, **overrides: Any) -> RegisterConfig:
        """A named preset (:data:`REGISTER_PRESETS`) with top-level fields replaced."""
        if name not in REGISTER_PRESETS:
            raise InvalidInputError(f"unknown register preset {name!r}", f"one of {', '.join(REGISTER_PRESETS)}")
        return dataclasses.replace(REGISTER_PRESETS[name], **overrides)

    def with_optim(self, **changes: Any) -> RegisterConfig:
        """The same config with fields of :attr:`optim` replaced."""
        return dataclasses.replace(self, optim=dataclasses.replace(self.optim, **changes))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RegisterConfig:
        return config_from_dict(cls, d, {"prep": ScanPrepConfig, "loss": LossWeights, "optim": OptimConfig}, "register")


REGISTER_PRESETS: dict[str, RegisterConfig] = {
    "default": RegisterConfig(preset="default", optim=OptimConfig(correspondence_every=3)),
    "fast": RegisterConfig(
        preset="fast",
        prep=ScanPrepConfig(points=5000, fit_points=1500, sdf_voxel_m=0.03),
        optim=OptimConfig(
            body_points=1500,
            yaw_candidates=4,
            rigid_steps=25,
            full_candidates=1,
            pose_steps=200,
            sequence_steps=100,
            correspondence_every=3,
        ),
    ),
}
