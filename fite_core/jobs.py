"""One library entry per job: what ``fite`` (the CLI) and the service's workers both call.

Each function takes loaded inputs, the user's few choices (preset, steps, threads, baseline...), a
progress and the checkpoint to write / resume from; it builds the stage's typed config, checks the
inputs against each other and runs the stage. The callers add only their own concerns: the CLI its
arguments, files and printing; a worker its job row, ids and the artefact store. A job's context
then goes down the layers once and comes back once.

- :func:`template_job`: stage one of an outfit (the implicit template) on the body's skinning field;
- :func:`avatar_job`: stage two over outfits of a subject, FITE or the ``pop`` baseline;
- :func:`fit_scan_job`: a new outfit fitted to one scan, networks frozen (paper 4.4);
- :func:`register_job`: pose, translation and shape of a subject's bare scans (no fits given).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

from fite_core.avatar.artefact import Avatar
from fite_core.avatar.config import AvatarTrainConfig
from fite_core.avatar.fit_scan import FitScanConfig, FitScanResult, fit_scan
from fite_core.avatar.train import AvatarTrainResult, TaskMonitor, train_avatar
from fite_core.body.model import BodyModel
from fite_core.data.scan import Scan
from fite_core.errors import InvalidInputError
from fite_core.eval.baselines import check_trained_baseline, pop_points_for_preset, train_pop_baseline
from fite_core.progress import NULL_PROGRESS, Progress
from fite_core.register.config import RegisterConfig
from fite_core.register.fit import register_scans
from fite_core.register.inputs import RegisterScan, load_register_scan
from fite_core.register.result import RegistrationResult
from fite_core.skinning.field import SkinningField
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
    "RegisterOutcome",
    "avatar_config",
    "avatar_job",
    "fit_scan_job",
    "pop_point_counts",
    "register_config",
    "register_job",
    "template_config",
    "template_job",
]
