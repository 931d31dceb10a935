"""The two baselines of the evaluation, built from stage two's own code.

- ``pop``: a POP-like point avatar (Ma et al. 2021; its settings in FITE_NOTES "POP"). What it
  shares with POP:

  - its points lie on the minimally-clothed body in the canonical pose (spread evenly, with the
    body's own skinning weights, interpolated barycentrically);
  - its geometric features live on the body's surface (``geom_features="body_surface"``,
    :mod:`fite_core.avatar.surface_features`): per outfit, auto-decoded codes (C_geom as FITE's,
    init N(0, 0.01²), the geometric features' learning rate), smoothed by three trainable layers
    without bias or activation shared across outfits (the networks' learning rate), read at each
    point; every point of an outfit is moved, through the codes, by each step that uses the outfit;
  - its pose feature is read from a U-Net over a position map of the posed *body*; a per-point MLP
    predicts a residual in the point's local frame, 0.02 m per unit (POP's ``transf_scaling``),
    and a normal; no template corrector;
  - POP's losses (the same terms and weights as FITE's data and residual terms, averaged the same
    way) and POP's schedule (``adjust_loss_weights``, epochs as fractions of the run): normal
    weight x 1e-6 until half the run, then x 1.05 every 0.8 of the run (400 of 500 epochs);
    residual weight constant until half the run, then x 0.85 every 0.8 of the run. As in POP's own
    500 epochs ((499 - 250) // 400 = 0), neither step is reached within the run: the normal weight
    is 1e-6 x, then 1 x; the residual weight stays 2e3.

  Where it differs from POP, and why:

  - no UV map: the default body has no UV layout, so the pose encoder reads the 4-view
    orthographic position maps FITE uses (of the body mesh, not of a template) instead of POP's UV
    position map, and the geometric features are codes on the body's vertices (the default body:
    13,348), interpolated barycentrically, instead of a 128² UV feature map read bilinearly;
  - smoothing: graph convolutions over the mesh's one-ring (``x' = W_self x + W_nbr A x``, A the
    neighbour mean) instead of 5 x 5 convolutions on the UV map; the geometric regulariser is
    taken on the interpolated rows a step uses (POP: on the raw feature map);
  - the local frame is the blended LBS rotation at the point, not the body surface's tangent frame;
  - the point count is that of the FITE template it is compared with (6,000 at ``cpu``,
    :func:`pop_points_for_preset` when no template is at hand), not POP's ~50k UV points at 256²;
  - the budget is FITE's (the same :class:`~fite_core.avatar.config.AvatarTrainConfig`: steps,
    batch, learning rates, points per step), not POP's 500 epochs of batch 16; only the settings
    above change (:func:`pop_config`);
  - batches: POP's data loader shuffles every outfit's frames into one dataset, so a batch may miss
    an outfit; here (for ``fite`` as for ``pop``) every batch holds every outfit in equal shares
    (``outfit_sampling="every_outfit"``, :mod:`fite_core.avatar.batches`), because with POP's way
    the outfits, which share the body's points and position maps and differ only in their codes,
    leaked into each other (tiny preset, 120 steps: tight beside a skirt and a dress +24% of tight
    alone; every outfit in every batch: +10% at one scan of each a step, +5.5% to +16.5% over
    three seeds at two, +6% to +9% with every scan in every step, where fite is within +2%; see
    tests/fite_core/avatar/test_outfit_leakage.py); that residual gap stays, as only the codes tell
    pop's outfits apart;
  - the decoder normalises with BatchNorm over the batch's points of all outfits, as FITE's does;
    with every outfit in every batch its running statistics are those of the same mixture, and the
    training batches' Chamfer in train and eval mode agree within 1% (tiny preset, three outfits);
  - the trained avatar stores each point's interpolated row (as FITE's per-point features), so a
    novel-scan fit of a ``pop`` avatar (:mod:`fite_core.avatar.fit_scan`) optimises per-point rows,
    not vertex codes (POP optimises its feature map).
- ``lbs``: the learned template posed by LBS only, no residuals (:func:`lbs_frames`).

Both give :class:`~fite_core.avatar.animate.AnimationFrames`, the format of ``animate``.

Dimension legend: T frames, N template points, V body vertices, J joints.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import trimesh

from fite_core.avatar.animate import DEFAULT_BATCH, AnimationFrames
from fite_core.avatar.artefact import Avatar, OutfitEntry
from fite_core.avatar.config import AvatarTrainConfig
from fite_core.avatar.posing import Skeleton, canonical_transforms, check_motion, pose_normals, pose_template
from fite_core.avatar.train import AvatarTrainResult, TaskMonitor, train_avatar
from fite_core.body.canonical import canonical_pose, pose_canonical
from fite_core.body.model import BodyModel
from fite_core.errors import InvalidInputError
from fite_core.progress import NULL_PROGRESS, Progress
from fite_core.skinning.reference import nearest_point_skinning
from fite_core.template.artefact import Template
from fite_core.template.config import STAGE_ONE_PRESETS
from fite_core.template.extract import even_surface_points
from fite_core.template.inputs import OutfitScans

POP = "pop"
LBS = "lbs"
BASELINES: tuple[str, ...] = (POP, LBS)
TRAINED_BASELINES: tuple[str, ...] = (POP,)  # the ones `fite avatar train --baseline` / the API train
POP_RESIDUAL_SCALE = 0.02  # metres per unit of the residual head: POP's transf_scaling
POP_SKINNING = "body-weights"
POP_SMOOTHING_LAYERS = 3  # POP's GeomConvLayers: three convolutions
# POP's loss schedule (qianlim/POP config_parser and adjust_loss_weights): 500 epochs; normal x 1e-6 before
# epoch 250, then x 1.05 every 400 epochs; residual weight constant until epoch 250, then x 0.85 every 400.
POP_EPOCHS = 500
POP_SCHEDULE_START = 250
POP_SCHEDULE_EVERY = 400
POP_NORMAL_WARMUP = 1e-6  # times the normal weight
POP_NORMAL_RAMP = 1.05
POP_RESIDUAL_DECAY = 0.85


def check_trained_baseline(name: object) -> str:
    """``name`` if it is a baseline that is trained (``pop``), else :class:`InvalidInputError`."""
    if name not in TRAINED_BASELINES:
        raise InvalidInputError(f"unknown baseline {name!r}", " | ".join(TRAINED_BASELINES))
    return str(name)


def pop_points_for_preset(preset: str) -> int:
    """Points of the FITE template the stage-one preset of the same name makes (cpu 6000, paper 50000)."""
    if preset not in STAGE_ONE_PRESETS:
        raise InvalidInputError(f"unknown preset {preset!r}", " | ".join(STAGE_ONE_PRESETS))
    return STAGE_ONE_PRESETS[preset].extraction.num_points


def pop_config(config: AvatarTrainConfig) -> AvatarTrainConfig:
    """FITE's training config with POP's differences: residual scale 0.02 m, no corrector, features on
    the body's surface (three smoothing layers), POP's normal and residual schedules."""
    net = replace(
        config.net,
        residual_scale=POP_RESIDUAL_SCALE,
        use_corrector=False,
        geom_features="body_surface",
        geom_smoothing_layers=POP_SMOOTHING_LAYERS,
    )
    loss = replace(
        config.loss,
        normal_warmup=POP_NORMAL_WARMUP * config.loss.normal,
        normal_start_fraction=POP_SCHEDULE_START / POP_EPOCHS,
        normal_ramp=POP_NORMAL_RAMP,
        normal_ramp_every_fraction=POP_SCHEDULE_EVERY / POP_EPOCHS,
        residual_decay=POP_RESIDUAL_DECAY,
        residual_decay_start_fraction=POP_SCHEDULE_START / POP_EPOCHS,
        residual_decay_every_fraction=POP_SCHEDULE_EVERY / POP_EPOCHS,
    )
    return replace(config, net=net, loss=loss)


def pop_template(body: BodyModel, num_points: int, seed: int = 0) -> Template:
    """The minimal body in the canonical pose as a template: ``num_points`` points spread evenly on it."""
    if isinstance(num_points, bool) or not isinstance(num_points, int) or num_points < 1:
        raise InvalidInputError(f"num_points = {num_points!r}", "a positive number of points")
    canon = pose_canonical(body, canonical_pose())
    mesh = trimesh.Trimesh(canon.vertices, canon.faces, process=False)
    points, normals = even_surface_points(mesh, num_points, seed)
    return Template(
        vertices=canon.vertices,
        faces=canon.faces,
        vertex_weights=canon.weights,
        points=points,
        normals=normals,
        point_weights=nearest_point_skinning(canon, points),  # points lie on the faces: barycentric weights
        body_vertices=canon.vertices,
        template_pose=canonical_pose().astype(np.float64),
        meta={
            "outfit": "body",
            "baseline": POP,
            "body_fingerprint": body.fingerprint(),
            "skinning_fingerprint": POP_SKINNING,
        },
    )


def _points_per_outfit(num_points: int | Sequence[int], count: int) -> list[int]:
    if isinstance(num_points, int) and not isinstance(num_points, bool):
        return [num_points] * count
    points = list(num_points)
    if len(points) != count:
        raise InvalidInputError(f"{len(points)} point counts for {count} outfits", "one point count per outfit")
    return points


def train_pop_baseline(
    outfits: list[OutfitScans],
    config: AvatarTrainConfig,
    body: BodyModel,
    num_points: int | Sequence[int],
    progress: Progress = NULL_PROGRESS,
    checkpoint_path: str | Path | None = None,
    resume_from: str | Path | None = None,
    monitors: Sequence[TaskMonitor] = (),
) -> AvatarTrainResult:
    """The ``pop`` baseline on every outfit: one body template per outfit (``num_points`` each, or
    one count per outfit: those of the FITE templates), own features, FITE's budget (``config``)
    with :func:`pop_config`'s changes."""
    counts = _points_per_outfit(num_points, len(outfits))
    templates = {n: pop_template(body, n, config.seed) for n in sorted(set(counts))}
    cfg = pop_config(config)
    return train_avatar(
        outfits,
        [templates[n] for n in counts],
        cfg,
        body,
        progress,
        checkpoint_path,
        resume_from,
        summary={"baseline": POP, "template_points": dict(zip([o.name for o in outfits], counts, strict=True))},
        monitors=monitors,
    )


def lbs_frames(
    entry: OutfitEntry | Template,
    skeleton: Skeleton,
    poses: object,
    transl: object | None = None,
    batch_size: int = DEFAULT_BATCH,
    progress: Progress = NULL_PROGRESS,
) -> AnimationFrames:
    """The template points (and normals) posed by LBS only, translation added (the ``lbs`` baseline)."""
    p, t = check_motion(poses, transl)
    pts = torch.as_tensor(np.asarray(entry.points), dtype=torch.float32)
    nrm = torch.as_tensor(np.asarray(entry.normals), dtype=torch.float32)
    w = torch.as_tensor(np.asarray(entry.point_weights), dtype=torch.float32)
    points = np.empty((p.shape[0], pts.shape[0], 3), np.float32)
    normals = np.empty_like(points)
    progress.update("avatar.lbs", 0, p.shape[0])
    with torch.no_grad():
        for lo in range(0, p.shape[0], batch_size):
            progress.check_cancelled()
            hi = min(lo + batch_size, p.shape[0])
            tf = canonical_transforms(skeleton, torch.as_tensor(p[lo:hi], dtype=torch.float32))
            points[lo:hi] = (
                pose_template(pts, w, tf) + torch.as_tensor(t[lo:hi], dtype=torch.float32)[:, None]
            ).numpy()
            normals[lo:hi] = pose_normals(nrm, w, tf).numpy()
            progress.update("avatar.lbs", hi, p.shape[0])
    return AnimationFrames(points=points, normals=normals)


def animate_lbs(
    avatar: Avatar, outfit: str, poses: object, transl: object | None = None, **kwargs: Any
) -> AnimationFrames:
    """The ``lbs`` baseline of an avatar's outfit (its template, no residuals, no corrections)."""
    return lbs_frames(avatar.outfit(outfit), avatar.skeleton, poses, transl, **kwargs)


def training_budget(avatar: Avatar) -> str:
    """One line stating how a trained avatar (``fite`` or ``pop``) was trained, from its summary."""
    s = avatar.summary or {}
    cfg = s.get("config") or {}
    net = cfg.get("net") or {}
    points = {name: avatar.outfit(name).num_points for name in avatar.outfit_names}
    counts = sorted(set(points.values()))
    sampling = cfg.get("outfit_sampling")
    parts = [
        f"{s.get('steps', '?')} steps x batch {s.get('batch', cfg.get('batch_size', '?'))}",
        f"lr {cfg.get('lr_net', '?')}/{cfg.get('lr_geom', '?')} (net/geom)",
        f"{cfg.get('points_per_step') or 'all'} points/step",
        f"{'/'.join(str(c) for c in counts)} points per outfit",
        f"residual {net.get('residual_scale', '?')} m/unit",
        "corrector" if net.get("use_corrector", True) else "no corrector",
    ]
    if sampling == "every_outfit" and len(points) > 1:
        parts.insert(1, "every outfit in every batch")
    if net.get("geom_features") == "body_surface":
        parts.append(f"body-surface features ({net.get('geom_smoothing_layers', '?')} smoothing layers)")
    seconds = s.get("seconds")
    if isinstance(seconds, int | float):
        parts.append(f"{seconds / 60:.1f} min" if seconds >= 60 else f"{seconds:.0f} s")
    stage_one = [
        f"{n} {avatar.outfit(n).meta['train_steps']}"
        for n in avatar.outfit_names
        if "train_steps" in avatar.outfit(n).meta
    ]
    if stage_one:
        parts.append(f"after stage one ({', '.join(stage_one)} template steps)")
    return ", ".join(parts)


__all__ = [
    "BASELINES",
    "LBS",
    "POP",
    "POP_RESIDUAL_SCALE",
    "TRAINED_BASELINES",
    "animate_lbs",
    "check_trained_baseline",
    "lbs_frames",
    "pop_config",
    "pop_points_for_preset",
    "pop_template",
    "train_pop_baseline",
    "training_budget",
]
