"""The two baselines of the evaluation, built from stage two's own code.

- ``body`` (the POP-like setting): stage two trained on the bare minimal body instead of the
  learned template: the body in the canonical pose is the template mesh (position maps), points
  spread evenly on it, with the body's own skinning weights (interpolated barycentrically).
  Trained with :func:`train_body_baseline` and animated with :func:`~fite_core.avatar.animate.animate`.
- ``lbs``: the learned template posed by LBS only, no residuals (:func:`lbs_frames`).

Both give :class:`~fite_core.avatar.animate.AnimationFrames`, the format of ``animate``.

Dimension legend: T frames, N template points, V body vertices, J joints.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
import trimesh

from fite_core.avatar.animate import DEFAULT_BATCH, AnimationFrames
from fite_core.avatar.artefact import Avatar, OutfitEntry
from fite_core.avatar.posing import Skeleton, canonical_transforms, check_motion, pose_normals, pose_template
from fite_core.avatar.train import AvatarTrainConfig, AvatarTrainResult, OutfitScans, train_avatar
from fite_core.body.canonical import canonical_pose
from fite_core.body.model import BodyModel
from fite_core.progress import NULL_PROGRESS, Progress
from fite_core.skinning.reference import nearest_point_skinning
from fite_core.skinning.surface import pose_canonical
from fite_core.template.artefact import Template
from fite_core.template.extract import even_surface_points

BASELINES = ("body", "lbs")
BODY_TEMPLATE_POINTS = 10_000
BODY_SKINNING = "body-weights"


def body_template(body: BodyModel, num_points: int = BODY_TEMPLATE_POINTS, seed: int = 0) -> Template:
    """The minimal body in the canonical pose as a template (the ``body`` baseline)."""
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
            "baseline": "body",
            "body_fingerprint": body.fingerprint(),
            "skinning_fingerprint": BODY_SKINNING,
        },
    )


def train_body_baseline(
    outfits: list[OutfitScans],
    config: AvatarTrainConfig,
    body: BodyModel,
    num_points: int = BODY_TEMPLATE_POINTS,
    progress: Progress = NULL_PROGRESS,
    checkpoint_path: str | Path | None = None,
    resume_from: str | Path | None = None,
) -> AvatarTrainResult:
    """Stage two on the bare body for every outfit (one body template per outfit, own features)."""
    template = body_template(body, num_points, config.seed)
    return train_avatar(
        outfits,
        [template] * len(outfits),
        config,
        body,
        progress,
        checkpoint_path,
        resume_from,
        summary={"baseline": "body"},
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
