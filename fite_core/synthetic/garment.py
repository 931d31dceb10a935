"""A clothed person: the canonical clothed mesh of an outfit, and posing it.

Posing a canonical point p (FITE's convention): q = Σ_j w_j(p) A_j(θ) A_j(canonical)^-1 (p + δ(p, θ)),
where δ is the pose-dependent deformation (wrinkles along the canonical normal, hem swing) and
A_j includes the frame's translation.

Dimension legend: N grid points, K grid points near the body, M garment vertices, F garment faces,
J joints.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from jaxtyping import Float, Int

from fite_core.body.lbs import relative_transforms, skin_points
from fite_core.data.sampling import vertex_normals
from fite_core.synthetic.canonical_body import POSE_DTYPE, CanonicalBody
from fite_core.synthetic.deformation import hem_swing_offsets, wrinkle_offsets
from fite_core.synthetic.extract import ClosedMesh, extract_closed_mesh
from fite_core.synthetic.garment_skinning import GarmentSkinning, WeightsFn, garment_skinning
from fite_core.synthetic.layers import max_thickness
from fite_core.synthetic.outfits import Outfit
from fite_core.synthetic.sdf import BodySDF, Grid, body_sdf, closest_point_weights
from fite_core.synthetic.shapes import SkirtShape, clothed_field, fit_skirt, loft_bounds

# Truncation band of the body SDF and the band with closest-point data, in grid cells beyond the
# thickest layer and the widest fillet (marching cubes interpolates between neighbouring samples).
BAND_EXTRA_CELLS = 3.0
NEAR_EXTRA_CELLS = 2.5


@dataclass(frozen=True, eq=False)
class ShapeGrid:
    """The grid all of a body's outfits are built on, with the body's SDF sampled on it.

    Attributes:
        grid: the lattice.
        points: its sample positions.
        sdf: the canonical body's (truncated) signed distance.
        near_weights: body skinning weights at the closest body point of ``sdf.near`` samples.
    """

    grid: Grid
    points: Float[np.ndarray, "N 3"]
    sdf: BodySDF
    near_weights: Float[np.ndarray, "K J"]


def prepare_grid(canon: CanonicalBody, outfits: tuple[Outfit, ...], resolution: int) -> ShapeGrid:
    """A grid covering the body and every outfit in ``outfits``, with the body's SDF on it."""
    thick = max((max_thickness(o.layers) for o in outfits), default=0.0)
    blend = max((o.skirt.blend_m for o in outfits if o.skirt is not None), default=0.0)
    lo, hi = canon.vertices.min(0) - thick, canon.vertices.max(0) + thick
    for outfit in outfits:
        if outfit.skirt is not None:
            slo, shi = loft_bounds(fit_skirt(canon, outfit.skirt).loft, outfit.skirt.edge_radius_m)
            lo, hi = np.minimum(lo, slo), np.maximum(hi, shi)
    grid = Grid.around(lo, hi, resolution)
    points = grid.points()
    band = thick + blend + BAND_EXTRA_CELLS * grid.spacing
    near_band = thick + NEAR_EXTRA_CELLS * grid.spacing
    sdf = body_sdf(points, canon.vertices, canon.faces, band=band, near_band=near_band)
    near_w = closest_point_weights(canon.vertices, canon.faces, canon.weights, sdf.near_face, sdf.near_closest)
    return ShapeGrid(grid=grid, points=points, sdf=sdf, near_weights=near_w)


@dataclass(frozen=True, eq=False)
class CanonicalOutfit:
    """An outfit's canonical clothed mesh with everything needed to pose it.

    Attributes:
        outfit: the recipe.
        mesh: the closed canonical clothed mesh.
        normals: unit vertex normals of the canonical mesh.
        skinning: garment weights and per-vertex fields.
        skirt: the fitted skirt (``None`` without one).
    """

    outfit: Outfit
    mesh: ClosedMesh
    normals: Float[np.ndarray, "M 3"]
    skinning: GarmentSkinning
    skirt: SkirtShape | None

    @property
    def vertices(self) -> Float[np.ndarray, "M 3"]:
        return self.mesh.vertices

    @property
    def faces(self) -> Int[np.ndarray, "F 3"]:
        return self.mesh.faces


def build_canonical_outfit(
    canon: CanonicalBody, shape_grid: ShapeGrid, outfit: Outfit, skirt_weights_fn: WeightsFn | None = None
) -> CanonicalOutfit:
    """Build the closed canonical clothed mesh of ``outfit`` and its skinning (``skirt_weights_fn``:
    see :func:`fite_core.synthetic.garment_skinning.garment_skinning`)."""
    skirt = fit_skirt(canon, outfit.skirt) if outfit.skirt is not None else None
    blend = outfit.skirt.blend_m if outfit.skirt is not None else 0.0
    values = clothed_field(
        shape_grid.points, shape_grid.sdf, shape_grid.near_weights, outfit.layers, skirt, blend
    ).reshape(shape_grid.grid.shape)
    mesh = extract_closed_mesh(values, shape_grid.grid, what=f"outfit {outfit.name!r}")
    skinning = garment_skinning(
        mesh.vertices, canon, outfit.layers, skirt.region if skirt else None, outfit.skirt_skinning, skirt_weights_fn
    )
    return CanonicalOutfit(
        outfit=outfit,
        mesh=mesh,
        normals=vertex_normals(mesh.vertices, mesh.faces),
        skinning=skinning,
        skirt=skirt,
    )


def deformed_canonical(co: CanonicalOutfit, canon: CanonicalBody, pose: Float[np.ndarray, " 72"]) -> np.ndarray:
    """Canonical vertices plus the pose-dependent deformation of ``pose``."""
    sk = co.skinning
    offsets = wrinkle_offsets(co.vertices, co.normals, sk.cloth, co.outfit.wrinkles, canon.joints, pose)
    if co.outfit.hem_swing is not None and co.skirt is not None:
        offsets = offsets + hem_swing_offsets(
            sk.depth, sk.skirt, sk.left, co.outfit.hem_swing, pose, canon.pose, canon.body.joints
        )
    return co.vertices + offsets


def frame_transforms(
    canon: CanonicalBody, pose: Float[np.ndarray, " 72"], transl: Float[np.ndarray, " 3"]
) -> Float[np.ndarray, "J 4 4"]:
    """A_j(θ, t) A_j(canonical)^-1 for every joint."""
    posed = canon.body.pose(np.asarray(pose, np.float64), np.asarray(transl, np.float64), dtype=POSE_DTYPE)
    canonical = torch.as_tensor(canon.transforms, dtype=POSE_DTYPE)[None]
    return relative_transforms(canonical, posed.transforms)[0].numpy()


def pose_outfit(
    co: CanonicalOutfit,
    canon: CanonicalBody,
    pose: Float[np.ndarray, " 72"],
    transl: Float[np.ndarray, " 3"],
    deformed: Float[np.ndarray, "M 3"] | None = None,
) -> Float[np.ndarray, "M 3"]:
    """Posed vertices of the clothed mesh for one frame (deformation, then garment LBS).

    ``deformed``: :func:`deformed_canonical` of ``pose`` when the caller already has it.
    """
    if deformed is None:
        deformed = deformed_canonical(co, canon, pose)
    points = torch.as_tensor(deformed, dtype=POSE_DTYPE)[None]
    weights = torch.as_tensor(co.skinning.weights, dtype=POSE_DTYPE)
    rel = torch.as_tensor(frame_transforms(canon, pose, transl), dtype=POSE_DTYPE)[None]
    return skin_points(points, weights, rel)[0].numpy()


def pose_outfit_reference(
    co: CanonicalOutfit, canon: CanonicalBody, pose: Float[np.ndarray, " 72"], transl: Float[np.ndarray, " 3"]
) -> Float[np.ndarray, "M 3"]:
    """Slow reference of :func:`pose_outfit`: one 4x4 blend per vertex, in numpy."""
    deformed = deformed_canonical(co, canon, pose)
    rel = frame_transforms(canon, pose, transl)
    out = np.zeros_like(deformed)
    for i, (p, w) in enumerate(zip(deformed, co.skinning.weights, strict=True)):
        blended = np.tensordot(w, rel, axes=1)
        out[i] = blended[:3, :3] @ p + blended[:3, 3]
    return out
