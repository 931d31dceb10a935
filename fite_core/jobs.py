"""One library entry per job: what ``fite`` (the CLI) and the service's workers both call.

Each function takes loaded inputs, the user's few choices (preset, steps, threads, baseline...), a
progress and the checkpoint to write / resume from; it builds the stage's typed config, checks the
inputs against each other and runs the stage. The callers add only their own concerns: the CLI its
arguments, files and printing; a worker its job row, ids and the artefact store. A job's context
then goes down the layers once and comes back once.

- :func:`template_job`: stage one of an outfit (the implicit template) on the body's skinning field;
- :func:`avatar_job`: stage two over outfits of a subject, FITE or the ``pop`` baseline;
- :func:`fit_scan_job`: a new outfit fitted to one scan, networks frozen (paper 4.4);
- :func:`skinning_job`: the diffused skinning field of a body in its canonical pose (Eq. 4-6);
- :func:`animation_job`: an outfit of an avatar in a pose sequence, one PLY per frame;
- :func:`export_job`: the same as an animated mesh file (glb, PLY mesh zip, Poisson PLY zip);
- :func:`preview_job`: a picture of an outfit, canonical or in a frame of a pose sequence;
- :func:`register_job`: pose, translation and shape of a subject's bare scans (no fits given).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from jaxtyping import UInt8

from fite_core.avatar.animate import DEFAULT_BATCH, AnimationFrames, animate, write_animation
from fite_core.avatar.artefact import Avatar
from fite_core.avatar.config import AvatarTrainConfig
from fite_core.avatar.fit_scan import FitScanConfig, FitScanResult, fit_scan
from fite_core.avatar.train import AvatarTrainResult, TaskMonitor, train_avatar
from fite_core.body.canonical import canonical_pose, pose_canonical
from fite_core.body.model import BodyModel
from fite_core.data.pose_sequence import PoseSequence
from fite_core.data.scan import Scan
from fite_core.errors import InvalidInputError
from fite_core.eval.baselines import animate_lbs, check_trained_baseline, pop_points_for_preset, train_pop_baseline
from fite_core.export.formats import METHODS, ExportResult, export_format, export_motion
from fite_core.export.mesh import animate_mesh, canonical_mesh
from fite_core.export.preview import PreviewConfig, render_mesh
from fite_core.progress import NULL_PROGRESS, Progress
from fite_core.register.config import RegisterConfig
from fite_core.register.fit import register_scans
from fite_core.register.inputs import RegisterScan, load_register_scan
from fite_core.register.result import RegistrationResult
from fite_core.skinning.config import SKINNING_PRESETS, SkinningConfig
from fite_core.skinning.field import SkinningField
from fite_core.skinning.metrics import SkinningFigures, evaluate_field
from fite_core.skinning.solver import compute_diffused_skinning
from fite_core.template.artefact import Template
from fite_core.template.config import StageOneConfig
from fite_core.template.inputs import OutfitScans
from fite_core.template.train import StageOneResult, train_template

Checkpoint = str | Path | None


def _positive(name: str, value: int | None) -> None:
    if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
        raise InvalidInputError(f"{name} = {value!r}", "a positive integer, or leave it out for the preset's")


def template_config(
    preset: str = "cpu", steps: int | None = None, threads: int | None = None, mode: str | None = None
) -> StageOneConfig:
    """Stage one's config: the preset with the steps, torch threads and correspondence mode replaced."""
    _positive("steps", steps)
    _positive("threads", threads)
    config = StageOneConfig.preset(preset)
    if steps is not None:
        config = config.with_steps(steps)
    if threads is not None:
        config = replace(config, train=replace(config.train, num_threads=threads))
    if mode is not None:
        corr = replace(config.model.correspondence, mode=mode)
        config = replace(config, model=replace(config.model, correspondence=corr))
    return config


def template_job(
    scans: OutfitScans,
    body: BodyModel,
    field: SkinningField,
    config: StageOneConfig,
    progress: Progress = NULL_PROGRESS,
    checkpoint_path: Checkpoint = None,
    resume_from: Checkpoint = None,
) -> StageOneResult:
    """Stage one of ``scans`` on ``body`` and its skinning ``field`` (checked to be the body's)."""
    field.check_body(body)
    progress.check_cancelled()
    return train_template(scans, body, field, config, progress, checkpoint_path, resume_from)


def avatar_config(preset: str = "cpu", steps: int | None = None, threads: int | None = None) -> AvatarTrainConfig:
    """Stage two's config: the preset with the steps and torch threads replaced."""
    _positive("steps", steps)
    _positive("threads", threads)
    overrides: dict[str, int] = {}
    if steps is not None:
        overrides["steps"] = steps
    if threads is not None:
        overrides["num_threads"] = threads
    return AvatarTrainConfig.preset(preset, **overrides)


def pop_point_counts(templates: Sequence[Template], outfits: int, points: int | None, preset: str) -> int | list[int]:
    """How many body points each outfit of the ``pop`` baseline gets: as many as its FITE template when
    every outfit has one, else ``points``, else the points of the same preset's stage-one template."""
    _positive("points", points)
    if templates and len(templates) == outfits:
        return [int(t.points.shape[0]) for t in templates]
    return points if points is not None else pop_points_for_preset(preset)


def avatar_job(
    scans: list[OutfitScans],
    templates: Sequence[Template],
    body: BodyModel,
    config: AvatarTrainConfig,
    baseline: str | None = None,
    points: int | None = None,
    preset: str = "cpu",
    progress: Progress = NULL_PROGRESS,
    checkpoint_path: Checkpoint = None,
    resume_from: Checkpoint = None,
    monitors: Sequence[TaskMonitor] = (),
) -> AvatarTrainResult:
    """Stage two over ``scans`` (one entry per outfit): FITE on one template per outfit, or with
    ``baseline="pop"`` the POP-like baseline on the minimal body (:func:`pop_point_counts` points per
    outfit; ``preset`` names the stage-one template size it falls back on)."""
    if baseline is not None:
        check_trained_baseline(baseline)
        counts = pop_point_counts(templates, len(scans), points, preset)
        return train_pop_baseline(
            scans,
            config,
            body,
            counts,
            progress=progress,
            checkpoint_path=checkpoint_path,
            resume_from=resume_from,
            monitors=monitors,
        )
    if points is not None:
        raise InvalidInputError(f"points = {points} without a baseline", "points only with the pop baseline")
    return train_avatar(
        scans,
        list(templates),
        config,
        body,
        progress,
        checkpoint_path=checkpoint_path,
        resume_from=resume_from,
        monitors=monitors,
    )


def fit_scan_job(
    avatar: Avatar,
    scan: Scan,
    outfit: str,
    name: str,
    steps: int | None = None,
    progress: Progress = NULL_PROGRESS,
) -> FitScanResult:
    """A new outfit ``name`` of ``avatar`` fitted to ``scan`` on ``outfit``'s template (``steps``: the
    fit's optimizer steps, default :class:`FitScanConfig`'s)."""
    _positive("steps", steps)
    avatar.outfit(outfit)  # an unknown outfit: the error lists the avatar's
    config = FitScanConfig() if steps is None else FitScanConfig(steps=steps)
    return fit_scan(avatar, scan, outfit, name, config, progress)


@dataclass(frozen=True)
class SkinningJobResult:
    """What :func:`skinning_job` made: the ``field`` and, when asked for, its ``figures`` against the body."""

    field: SkinningField
    figures: SkinningFigures | None = None


def skinning_config(resolution: int, margin: float | None = None) -> SkinningConfig:
    """The skinning field's config: the resolution's preset (64, 128; else the defaults) at ``resolution``,
    with the cube ``margin`` replaced when given."""
    _positive("resolution", resolution)
    changes: dict[str, float | int] = {"resolution": resolution}
    if margin is not None:
        changes["margin"] = margin
    return SKINNING_PRESETS.get(str(resolution), SkinningConfig()).replace(**changes)


def skinning_job(
    body: BodyModel, config: SkinningConfig, progress: Progress = NULL_PROGRESS, figures: bool = False
) -> SkinningJobResult:
    """The diffused skinning field of ``body`` in its canonical pose; with ``figures`` also measured
    against the body (surface error, normal-offset change, shells, mirror symmetry)."""
    pose = canonical_pose()
    field = compute_diffused_skinning(body, pose, config, progress)
    measured = evaluate_field(field, pose_canonical(body, pose)) if figures else None
    return SkinningJobResult(field, measured)


def _check_method(method: str) -> None:
    if method not in METHODS:
        raise InvalidInputError(f"unknown method {method!r}", " | ".join(METHODS))


@dataclass(frozen=True)
class AnimationConfig:
    """How :func:`animation_job` runs: ``method`` (``"fite"``: the avatar; ``"lbs"``: its template posed by
    LBS only) and ``batch_size`` (frames per forward pass). Checked when made."""

    method: str = "fite"
    batch_size: int = DEFAULT_BATCH

    def __post_init__(self) -> None:
        _check_method(self.method)
        _positive("batch_size", self.batch_size)


@dataclass(frozen=True)
class ExportConfig:
    """How :func:`export_job` writes: ``fmt`` (``glb``, ``ply_mesh``, ``poisson_ply``), ``method`` (as
    :class:`AnimationConfig`'s), ``normals`` (per-frame normals in a glb), ``fps`` (the file's frame rate;
    None: the motion's) and ``batch_size``. Checked when made."""

    fmt: str = "glb"
    method: str = "fite"
    normals: bool = True
    fps: float | None = None
    batch_size: int = DEFAULT_BATCH

    def __post_init__(self) -> None:
        export_format(self.fmt)
        _check_method(self.method)
        _positive("batch_size", self.batch_size)
        if self.fps is not None and not self.fps > 0:
            raise InvalidInputError(f"fps {self.fps}", "a positive frame rate, or leave it out for the sequence's")


@dataclass(frozen=True)
class AnimationJobResult:
    """What :func:`animation_job` made: the ``frames`` and the PLY ``paths`` they were written to, in order."""

    frames: AnimationFrames
    paths: list[Path]
    method: str


def animation_job(
    avatar: Avatar,
    outfit: str,
    motion: PoseSequence,
    out_dir: str | Path,
    config: AnimationConfig = AnimationConfig(),  # noqa: B008 (frozen, checked once)
    progress: Progress = NULL_PROGRESS,
) -> AnimationJobResult:
    """``outfit`` of ``avatar`` in every frame of ``motion`` (by ``config.method``), written as
    ``frame_0000.ply`` ... into ``out_dir`` at the end."""
    avatar.outfit(outfit)  # an unknown outfit: the error lists the avatar's
    poses, transl, batch = motion.poses, motion.transl, config.batch_size
    if config.method == "lbs":
        frames = animate_lbs(avatar, outfit, poses, transl, batch_size=batch, progress=progress)
    else:
        frames = animate(avatar, outfit, poses, transl, batch, progress)
    paths = write_animation(out_dir, frames, progress)
    return AnimationJobResult(frames, paths, config.method)


def export_job(
    avatar: Avatar,
    outfit: str,
    motion: PoseSequence,
    path: str | Path,
    config: ExportConfig = ExportConfig(),  # noqa: B008 (frozen, checked once)
    progress: Progress = NULL_PROGRESS,
) -> ExportResult:
    """``outfit`` of ``avatar`` in ``motion`` written to ``path`` as ``config`` says."""
    avatar.outfit(outfit)
    return export_motion(
        avatar,
        outfit,
        motion.poses,
        motion.transl,
        float(config.fps or motion.fps),
        config.fmt,
        path,
        method=config.method,
        normals=config.normals,
        batch_size=config.batch_size,
        progress=progress,
    )


@dataclass(frozen=True)
class PreviewResult:
    """What :func:`preview_job` drew: the ``image``, the ``outfit``, the ``frame`` of the motion (None: the
    canonical pose) and the mesh's vertex count."""

    image: UInt8[np.ndarray, "H W 3"]
    outfit: str
    frame: int | None
    vertices: int


def preview_job(
    avatar: Avatar,
    outfit: str | None = None,
    motion: PoseSequence | None = None,
    frame: int = 0,
    config: PreviewConfig | None = None,
) -> PreviewResult:
    """A shaded picture of ``outfit`` (default: the avatar's first) decoded in the canonical pose, or in
    ``frame`` of ``motion`` when one is given."""
    name = outfit if outfit is not None else avatar.outfit_names[0]
    avatar.outfit(name)
    if motion is None:
        mesh = canonical_mesh(avatar, name)
    else:
        if isinstance(frame, bool) or not isinstance(frame, int) or not 0 <= frame < motion.num_frames:
            raise InvalidInputError(f"frame {frame!r}", f"a frame of the sequence, 0..{motion.num_frames - 1}")
        poses, transl = motion.poses[frame : frame + 1], motion.transl[frame : frame + 1]
        mesh = animate_mesh(avatar, name, poses, transl, motion.fps)
    image = render_mesh(mesh.vertices[0], mesh.faces, config)
    return PreviewResult(image, name, None if motion is None else frame, mesh.num_vertices)


def register_config(preset: str = "default", steps: int | None = None, threads: int | None = None) -> RegisterConfig:
    """The registration's config: the preset with the full stage's steps (a sequence frame gets half)
    and the torch threads replaced."""
    _positive("steps", steps)
    _positive("threads", threads)
    config = RegisterConfig.preset_config(preset)
    if steps is not None:
        config = config.with_optim(pose_steps=steps, sequence_steps=max(1, steps // 2))
    if threads is not None:
        config = config.with_optim(num_threads=threads)
    return config


@dataclass(frozen=True, eq=False)
class RegisterOutcome:
    """What :func:`register_job` found, with the scans as it read them (in the body's frame)."""

    result: RegistrationResult
    scans: tuple[RegisterScan, ...]


def register_job(
    scans: Sequence[str | Path | RegisterScan],
    body: BodyModel,
    config: RegisterConfig,
    up: str = "y",
    units: str = "m",
    calibration: str | None = None,
    progress: Progress = NULL_PROGRESS,
) -> RegisterOutcome:
    """Register a subject's scans (files of :data:`fite_core.register.inputs.SCAN_SUFFIXES`, read with the
    scan's ``up`` axis and ``units``, or scans already read), in sequence order; ``calibration`` names
    the scan fitted first (default: chosen by the fit)."""
    loaded = []
    for item in scans:
        progress.check_cancelled()
        loaded.append(
            item
            if isinstance(item, RegisterScan)
            else load_register_scan(item, config.prep, up, units, config.optim.seed)
        )
    result = register_scans(loaded, body, config, calibration, progress)
    return RegisterOutcome(result, tuple(loaded))


__all__ = [
    "AnimationConfig",
    "AnimationJobResult",
    "ExportConfig",
    "PreviewResult",
    "RegisterOutcome",
    "SkinningJobResult",
    "animation_job",
    "avatar_config",
    "avatar_job",
    "export_job",
    "fit_scan_job",
    "pop_point_counts",
    "preview_job",
    "register_config",
    "register_job",
    "skinning_config",
    "skinning_job",
    "template_config",
    "template_job",
]
