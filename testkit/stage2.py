"""Shared inputs of the stage-two training / animation tests and benchmarks.

STAND-IN TEMPLATES: stage one is not run here. A template is built from a synthetic outfit's
ground-truth canonical mesh (gt_canonical.ply): its mesh, points spread evenly on it and
nearest-body-point skinning weights. Good enough to exercise stage two, not a learned template.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import trimesh

from fite_core.avatar.config import AvatarNetConfig, AvatarTrainConfig, CorrectorConfig, DecoderConfig, UNetConfig
from fite_core.avatar.render import RenderConfig
from fite_core.body.canonical import canonical_pose, pose_canonical
from fite_core.body.loaders import load_body
from fite_core.body.model import BodyModel
from fite_core.skinning.reference import nearest_point_skinning
from fite_core.synthetic import generate
from fite_core.template.artefact import Template
from fite_core.template.extract import even_surface_points
from fite_core.template.inputs import OutfitScans, load_outfit_scans

STANDIN_POINTS = 600
TINY_RES = 16

TINY_NET = AvatarNetConfig(
    unet=UNetConfig(resolution=TINY_RES, widths=(4, 8, 8), out_channels=4),
    decoder=DecoderConfig(trunk_widths=(32, 32), head_widths=(32,)),
    corrector=CorrectorConfig(hidden_widths=(16, 16)),
    geom_dim=8,
)

TINY_TRAIN = AvatarTrainConfig(
    net=TINY_NET,
    render=RenderConfig(resolution=TINY_RES, backend="reference"),
    steps=4,
    batch_size=2,
    points_per_step=300,
    gt_points_per_step=300,
    num_threads=1,
)


def mesh_template(mesh: trimesh.Trimesh, body: BodyModel, outfit: str, num_points: int, seed: int = 0) -> Template:
    """A stand-in template on a canonical mesh of ``outfit``: ``num_points`` points spread evenly on it,
    nearest-body-point skinning weights for them and for the mesh vertices."""
    canon = pose_canonical(body, canonical_pose())
    points, normals = even_surface_points(mesh, num_points, seed)
    verts = np.asarray(mesh.vertices, np.float64)
    return Template(
        vertices=verts,
        faces=np.asarray(mesh.faces, np.int64),
        vertex_weights=nearest_point_skinning(canon, verts),
        points=points,
        normals=normals,
        point_weights=nearest_point_skinning(canon, points),
        body_vertices=canon.vertices,
        template_pose=np.zeros(72),
        meta={"outfit": outfit, "body_fingerprint": body.fingerprint(), "skinning_fingerprint": "nearest"},
    )


def standin_template(outfit_dir: Path, body: BodyModel, num_points: int = STANDIN_POINTS, seed: int = 0) -> Template:
    """A stand-in template from the outfit's ground-truth canonical mesh (see the module docstring)."""
    mesh = trimesh.load(outfit_dir / "gt_canonical.ply", process=False)
    return mesh_template(mesh, body, outfit_dir.name, num_points, seed)


def with_steps(config: AvatarTrainConfig, steps: int) -> AvatarTrainConfig:
    return replace(config, steps=steps)


@dataclass(frozen=True)
class Stage2Data:
    """Two synthetic outfits (test preset), their body, stand-in templates and training scans."""

    root: Path
    dirs: list[Path]
    body: BodyModel
    templates: list[Template]
    scans: list[OutfitScans]


def make_stage2_data(root: Path, outfits: tuple[str, ...], frames: int, num_points: int = STANDIN_POINTS) -> Stage2Data:
    """The synthetic subject (test preset, seed 0) generated in ``root/synth``, with stand-in templates of
    ``num_points`` points."""
    generate(root / "synth", outfits=outfits, frames=frames, seed=0, config="test")
    return load_stage2_data(root / "synth", outfits, num_points)


def load_stage2_data(synth: Path, outfits: tuple[str, ...], num_points: int = STANDIN_POINTS) -> Stage2Data:
    """:class:`Stage2Data` of a synthetic subject generated before in ``synth`` (read only)."""
    dirs = [synth / o for o in outfits]
    body = load_body(dirs[0] / "body.npz")
    return Stage2Data(
        root=synth.parent,
        dirs=dirs,
        body=body,
        templates=[standin_template(d, body, num_points) for d in dirs],
        scans=[load_outfit_scans(d, body) for d in dirs],
    )
