"""Scans as depth cameras and photogrammetry give them: oriented points, no faces, often a floor.

Dimension legend: N points, V vertices, F faces.

:func:`reconstruct_point_scan` turns such a point set into the closed mesh the rest of the project
reads, in four steps, each recorded in words (:attr:`ReconstructedScan.actions`, which the intake
stores as the scan's repairs):

1. **Units and up axis** (:func:`to_project_frame`): the points as the user declared them
   (metres, centimetres or millimetres; Y or Z up) into the project's frame (metres, Y up).
2. **The floor** (:func:`find_floor`): a RANSAC plane among the lowest points whose normal is within
   :attr:`FloorConfig.max_tilt_deg` of up and whose inliers' normals point up as well. The soles of
   the feet are flat and low too, but their normals point down, so a scan without a floor keeps
   them. Every point on or below the plane is removed.
3. **Screened Poisson** (:func:`fite_core.data.poisson.poisson_reconstruct`): a watertight surface
   through the remaining points; where the cameras saw nothing (under the arms, the top of the
   head, between the legs of a partial scan) the surface is interpolated.
4. **Trimming where no data supports it**: Poisson also closes pieces of surface that no point
   supports (bubbles in empty space); each connected piece is kept only when most of its area lies
   within :attr:`ReconstructConfig.support_distance` of a point. Where the floor was, Poisson
   rounds the unseen soles off below it: vertices under the floor are moved onto it, so the feet
   stand on it flat. The kept surface stays closed:
   its interpolated share (faces farther than that from every point) is measured and reported, and
   a scan whose surface would be mostly interpolated is refused
   (:attr:`ReconstructConfig.max_interpolated`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from jaxtyping import Bool, Float, Int

from fite_core.config_io import check_positive, check_positive_int
from fite_core.data.axes import Z_UP_TO_Y_UP
from fite_core.data.poisson import PoissonConfig, poisson_reconstruct
from fite_core.data.repair import edge_report, triangle_areas
from fite_core.data.validate import check_cloud
from fite_core.errors import InvalidInputError
from fite_core.progress import NULL_PROGRESS, Progress

Units = Literal["m", "cm", "mm"]
UpAxis = Literal["y", "z"]
UNIT_METRES: dict[str, float] = {"m": 1.0, "cm": 0.01, "mm": 0.001}
UP_AXES: tuple[str, ...] = ("y", "z")
ACCEPTED_POINTS = "a PLY of points with normals (x y z nx ny nz), at least 1,000 points of one person"
MIN_SCAN_POINTS = 1000
STAGE = "intake.reconstruct"


@dataclass(frozen=True)
class FloorConfig:
    """How the floor plane is found (:func:`find_floor`).

    Attributes:
        enabled: look for a floor at all.
        distance: points closer to the plane than this (metres) are on it; every point below it too.
        max_tilt_deg: the plane's normal is at most this far from up (degrees).
        band: only points at most this high above the lowest point are candidates (metres).
        normal_agreement: an inlier's own normal must point up at least this much (cosine).
        min_inliers: a floor needs at least this many inliers (and :attr:`min_fraction` of the points).
        min_fraction: ... and at least this share of all points.
        iterations: RANSAC samples.
        seed: RANSAC's seed (the same points give the same plane).
    """

    enabled: bool = True
    distance: float = 0.01
    max_tilt_deg: float = 15.0
    band: float = 0.15
    normal_agreement: float = 0.8
    min_inliers: int = 200
    min_fraction: float = 0.01
    iterations: int = 256
    seed: int = 0

    def __post_init__(self) -> None:
        check_positive("floor.distance", self.distance)
        check_positive("floor.band", self.band)
        check_positive_int("floor.min_inliers", self.min_inliers)
        check_positive_int("floor.iterations", self.iterations, 100_000)
        if not 0 < self.max_tilt_deg < 90:
            raise InvalidInputError(f"floor.max_tilt_deg = {self.max_tilt_deg!r}", "degrees in (0, 90)")
        if not 0 <= self.normal_agreement <= 1:
            raise InvalidInputError(f"floor.normal_agreement = {self.normal_agreement!r}", "a cosine in [0, 1]")
        if not 0 <= self.min_fraction < 1:
            raise InvalidInputError(f"floor.min_fraction = {self.min_fraction!r}", "a fraction in [0, 1)")


@dataclass(frozen=True)
class ReconstructConfig:
    """How a point scan becomes a closed mesh (:func:`reconstruct_point_scan`).

    Attributes:
        floor: the floor's removal.
        poisson: screened Poisson; depth 8 puts ~7 mm cells on a person (coarser than the few
            millimetres of noise a depth camera adds, finer than clothing folds), and 4 samples per
            node smooth that noise.
        support_distance: a face is supported by the data when a point lies within this (metres).
        min_piece_support: a connected piece of the surface is kept when at least this share of
            its area is supported.
        max_interpolated: refuse a scan whose kept surface is interpolated over more than this share.
    """

    floor: FloorConfig = field(default_factory=FloorConfig)
    poisson: PoissonConfig = field(default_factory=lambda: PoissonConfig(depth=8, samples_per_node=4.0))
    support_distance: float = 0.02
    min_piece_support: float = 0.5
    max_interpolated: float = 0.5

    def __post_init__(self) -> None:
        check_positive("support_distance", self.support_distance)
        for name in ("min_piece_support", "max_interpolated"):
            value = getattr(self, name)
            if not 0 < value <= 1:
                raise InvalidInputError(f"{name} = {value!r}", "a fraction in (0, 1]")


@dataclass(frozen=True, eq=False)
class FloorPlane:
    """A floor: the points ``x`` with ``normal . x == offset`` (``normal`` unit, pointing up)."""

    normal: Float[np.ndarray, " 3"]
    offset: float
    inliers: int

    def height(self, points: Float[np.ndarray, "N 3"]) -> Float[np.ndarray, " N"]:
        """Signed distance of ``points`` above the plane (metres)."""
        return np.asarray(points, dtype=np.float64) @ self.normal - self.offset


@dataclass(frozen=True, eq=False)
class ReconstructedScan:
    """A point scan made a closed mesh (metres, Y up).

    Attributes:
        vertices: the kept surface's vertices.
        faces: its triangles, oriented outward.
        actions: what was done, in words (the scan's repairs).
        floor: the floor that was removed, if one was found.
        num_points: points the surface was reconstructed from (after the floor's removal).
        interpolated_fraction: share of the kept surface's area farther than the support distance
            from every point (where the surface was filled in).
    """

    vertices: Float[np.ndarray, "V 3"]
    faces: Int[np.ndarray, "F 3"]
    actions: tuple[str, ...]
    floor: FloorPlane | None
    num_points: int
    interpolated_fraction: float


def to_project_frame(
    points: Float[np.ndarray, "N 3"], normals: Float[np.ndarray, "N 3"], units: str = "m", up: str = "y"
) -> tuple[Float[np.ndarray, "N 3"], Float[np.ndarray, "N 3"]]:
    """Points in ``units`` with ``up`` as the up axis, as metres with Y up (normals rotated alike)."""
    if units not in UNIT_METRES:
        raise InvalidInputError(f"units {units!r}", " | ".join(UNIT_METRES))
    if up not in UP_AXES:
        raise InvalidInputError(f"up axis {up!r}", " | ".join(UP_AXES))
    p = np.asarray(points, dtype=np.float64) * UNIT_METRES[units]
    n = np.asarray(normals, dtype=np.float64)
    if up == "z":
        p, n = p @ Z_UP_TO_Y_UP.T, n @ Z_UP_TO_Y_UP.T
    return p, n


def _plane_through(tri: Float[np.ndarray, "3 3"]) -> tuple[Float[np.ndarray, " 3"], float] | None:
    n = np.cross(tri[1] - tri[0], tri[2] - tri[0])
    length = float(np.linalg.norm(n))
    if length < 1e-12:
        return None
    n = n / length
    if n[1] < 0:
        n = -n
    return n, float(n @ tri[0])


def find_floor(
    points: Float[np.ndarray, "N 3"], normals: Float[np.ndarray, "N 3"], config: FloorConfig | None = None
) -> FloorPlane | None:
    """The floor plane under a Y-up scan (see the module docstring), or None when there is none."""
    cfg = config or FloorConfig()
    if not cfg.enabled or len(points) < 3:
        return None
    p = np.asarray(points, dtype=np.float64)
    n = np.asarray(normals, dtype=np.float64)
    low = p[:, 1] <= p[:, 1].min() + cfg.band
    up_facing = n[:, 1] >= cfg.normal_agreement
    candidates = np.flatnonzero(low & up_facing)
    needed = max(cfg.min_inliers, int(np.ceil(cfg.min_fraction * len(p))))
    if len(candidates) < max(needed, 3):
        return None
    cp = p[candidates]
    min_up = float(np.cos(np.deg2rad(cfg.max_tilt_deg)))
    rng = np.random.default_rng(cfg.seed)
    best: tuple[int, Float[np.ndarray, " 3"], float] | None = None
    for _ in range(cfg.iterations):
        plane = _plane_through(cp[rng.choice(len(cp), 3, replace=False)])
        if plane is None or plane[0][1] < min_up:
            continue
        count = int(np.count_nonzero(np.abs(cp @ plane[0] - plane[1]) <= cfg.distance))
        if best is None or count > best[0]:
            best = (count, plane[0], plane[1])
    if best is None or best[0] < needed:
        return None
    # least-squares refinement over the inliers: the plane through their centroid, normal = least variance
    inl = cp[np.abs(cp @ best[1] - best[2]) <= cfg.distance]
    centre = inl.mean(0)
    normal = np.linalg.svd(inl - centre, full_matrices=False)[2][-1]
    if normal[1] < 0:
        normal = -normal
    if normal[1] < min_up:
        normal = best[1]
    return FloorPlane(normal=normal, offset=float(normal @ centre), inliers=len(inl))


def _face_pieces(faces: Int[np.ndarray, "F 3"], num_vertices: int) -> Int[np.ndarray, " F"]:
    """Connected piece of each face (faces sharing a vertex are in one piece)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    f = len(faces)
    rows = np.repeat(np.arange(f), 3)
    # faces and vertices as the nodes of one bipartite graph: a face's piece is its component
    graph = coo_matrix((np.ones(3 * f), (rows, faces.reshape(-1) + f)), shape=(f + num_vertices,) * 2)
    _, labels = connected_components(graph, directed=False)
    return labels[:f]


def supported_faces(
    vertices: Float[np.ndarray, "V 3"],
    faces: Int[np.ndarray, "F 3"],
    points: Float[np.ndarray, "N 3"],
    distance: float,
) -> Bool[np.ndarray, " F"]:
    """Whether a point lies within ``distance`` of each face (of its centroid or one of its corners)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(points)
    near_vertex = tree.query(vertices, k=1, distance_upper_bound=distance)[0] <= distance
    centroids = vertices[faces].mean(1)
    near_centroid = tree.query(centroids, k=1, distance_upper_bound=distance)[0] <= distance
    return near_centroid | near_vertex[faces].any(1)


@dataclass(frozen=True, eq=False)
class TrimmedSurface:
    """A surface without its unsupported pieces (:func:`trim_unsupported`).

    Attributes:
        vertices: kept vertices (re-indexed).
        faces: kept faces.
        dropped_pieces: connected pieces removed.
        dropped_area: their area (square metres).
        interpolated_fraction: share of the kept area whose faces no point supports.
    """

    vertices: Float[np.ndarray, "V 3"]
    faces: Int[np.ndarray, "F 3"]
    dropped_pieces: int
    dropped_area: float
    interpolated_fraction: float


def trim_unsupported(
    vertices: Float[np.ndarray, "V 3"],
    faces: Int[np.ndarray, "F 3"],
    points: Float[np.ndarray, "N 3"],
    support_distance: float,
    min_piece_support: float,
) -> TrimmedSurface:
    """Drop each connected piece of a surface whose supported share of area is under
    ``min_piece_support`` (the best-supported piece is always kept); whole pieces go, so a closed
    surface stays closed."""
    area = triangle_areas(vertices, faces)
    supported = supported_faces(vertices, faces, points, support_distance)
    pieces = _face_pieces(faces, len(vertices))
    num_pieces = int(pieces.max()) + 1
    piece_area = np.bincount(pieces, weights=area, minlength=num_pieces)
    piece_support = np.bincount(pieces, weights=area * supported, minlength=num_pieces)
    keep_piece = piece_support >= min_piece_support * piece_area
    keep_piece[int(np.argmax(piece_support))] = True
    kept = keep_piece[pieces]
    f = faces[kept]
    used = np.unique(f)
    remap = np.full(len(vertices), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    kept_area = float(area[kept].sum())
    return TrimmedSurface(
        vertices=vertices[used],
        faces=remap[f],
        dropped_pieces=int(num_pieces - np.count_nonzero(keep_piece)),
        dropped_area=float(piece_area[~keep_piece].sum()),
        interpolated_fraction=float((area[kept] * ~supported[kept]).sum() / max(kept_area, 1e-300)),
    )


def reconstruct_point_scan(
    points: Float[np.ndarray, "N 3"],
    normals: Float[np.ndarray, "N 3"],
    config: ReconstructConfig | None = None,
    source: str | None = None,
    progress: Progress = NULL_PROGRESS,
) -> ReconstructedScan:
    """A closed mesh from an oriented point scan in the project's frame (see the module docstring).

    Raises:
        InvalidInputError: too few points, no surface, a surface mostly not supported by the points,
            or a reconstruction that does not close.
    """
    cfg = config or ReconstructConfig()
    cloud = check_cloud(points, normals, source)
    if len(cloud.points) < MIN_SCAN_POINTS:
        raise InvalidInputError(f"{len(cloud.points)} points", ACCEPTED_POINTS, source)
    actions: list[str] = []
    progress.update(STAGE, 0, 3, message="floor")
    floor = find_floor(cloud.points, cloud.normals, cfg.floor)
    p, n = cloud.points, cloud.normals
    if floor is not None:
        keep = floor.height(p) > cfg.floor.distance
        removed = int(len(p) - np.count_nonzero(keep))
        p, n = p[keep], n[keep]
        tilt = float(np.degrees(np.arccos(np.clip(floor.normal[1], -1.0, 1.0))))
        actions.append(
            f"removed a floor plane ({removed} points on or below it, {tilt:.1f} degrees from level, "
            f"at height {floor.offset:.3f} m)"
        )
        if len(p) < MIN_SCAN_POINTS:
            raise InvalidInputError(f"only {len(p)} points are left above the floor", ACCEPTED_POINTS, source)
    progress.check_cancelled()
    progress.update(STAGE, 1, 3, message="screened Poisson")
    mesh = poisson_reconstruct(p, n, cfg.poisson, source)
    actions.append(f"reconstructed a surface from {len(p)} points (screened Poisson, octree depth {cfg.poisson.depth})")
    progress.check_cancelled()
    progress.update(STAGE, 2, 3, message="trimming")
    trimmed = trim_unsupported(mesh.vertices, mesh.faces, p, cfg.support_distance, cfg.min_piece_support)
    if trimmed.dropped_pieces:
        actions.append(
            f"trimmed {trimmed.dropped_pieces} piece(s) of surface that no point supports "
            f"({trimmed.dropped_area:.3f} m^2)"
        )
    v, f, interpolated = trimmed.vertices, trimmed.faces, trimmed.interpolated_fraction
    if floor is not None:
        below = floor.height(v) < 0.0
        if below.any():
            v = v.copy()
            v[below] -= floor.height(v[below])[:, None] * floor.normal[None]
            actions.append(f"moved {int(below.sum())} vertices below the floor onto it (the soles rest on the floor)")
    if interpolated > cfg.max_interpolated:
        raise InvalidInputError(
            f"{100 * interpolated:.0f}% of the reconstructed surface is farther than "
            f"{1000 * cfg.support_distance:g} mm from every point (the scan sees too little of the person)",
            f"a scan that covers at least {100 * (1 - cfg.max_interpolated):.0f}% of the surface",
            source,
        )
    actions.append(f"{100 * interpolated:.1f}% of the surface interpolated where the scan has no points")
    report = edge_report(f)
    if not report.closed:
        raise InvalidInputError(
            f"the reconstructed surface is not closed ({report.describe()})",
            "points that sample the whole person (a closed surface), normals pointing outward",
            source,
        )
    progress.update(STAGE, 3, 3, message="done")
    return ReconstructedScan(
        vertices=v,
        faces=f,
        actions=tuple(actions),
        floor=floor,
        num_points=len(p),
        interpolated_fraction=interpolated,
    )
