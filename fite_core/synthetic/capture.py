"""Point scans as a few depth cameras would capture a mesh: seen points only, noise, a floor.

Dimension legend: N points, V vertices, F faces.

:func:`simulate_capture` samples the mesh densely, keeps the samples that one of ``views`` cameras
sees (cameras evenly spaced around the person at chest height, looking at it horizontally; a point
is seen when it faces the camera and lies at the front of a depth buffer of
:attr:`CaptureConfig.pixel` metres), moves each by Gaussian noise of :attr:`CaptureConfig.noise`
metres along its normal, and optionally adds a floor: a square of points with upward normals just
under the lowest vertex. The result is what :func:`fite_core.data.pointscan.reconstruct_point_scan`
takes (holes where no camera looks: under the arms, the soles, the top of the head with level views).
"""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
from jaxtyping import Float, Int

from fite_core.config_io import check_positive, check_positive_int
from fite_core.data.fit import Fit
from fite_core.data.pointscan import ReconstructConfig, reconstruct_point_scan
from fite_core.data.sampling import sample_surface
from fite_core.data.scan import load_scan, scan_from_reconstruction
from fite_core.errors import InvalidInputError
from fite_core.progress import NULL_PROGRESS, Progress
from fite_core.synthetic.files import write_json, write_scan


@dataclass(frozen=True)
class CaptureConfig:
    """A simulated capture (see the module docstring).

    Attributes:
        views: cameras around the person (evenly spaced in azimuth, the first one in front, +Z).
        noise: standard deviation of the depth noise along each normal (metres).
        floor: add a floor plane under the feet.
        floor_size: side of the floor square (metres).
        samples: dense surface samples before visibility (the captured points are a subset).
        floor_spacing: distance between floor points (metres).
        pixel: the depth buffer's pixel size (metres); a point within :attr:`depth_tolerance` of
            its pixel's nearest depth is seen.
        depth_tolerance: metres.
        facing: a point is seen only when its normal faces the camera by at least this cosine.
        seed: samples and noise.
    """

    views: int = 3
    noise: float = 0.003
    floor: bool = True
    floor_size: float = 1.6
    samples: int = 200_000
    floor_spacing: float = 0.01
    pixel: float = 0.006
    depth_tolerance: float = 0.01
    facing: float = 0.1
    seed: int = 0

    def __post_init__(self) -> None:
        check_positive_int("views", self.views, 64)
        check_positive_int("samples", self.samples, 20_000_000)
        for name in ("floor_size", "floor_spacing", "pixel", "depth_tolerance"):
            check_positive(name, getattr(self, name))
        if not (isinstance(self.noise, int | float) and 0 <= self.noise < 0.1):
            raise InvalidInputError(f"noise = {self.noise!r}", "a standard deviation in [0, 0.1) metres")
        if not 0 <= self.facing < 1:
            raise InvalidInputError(f"facing = {self.facing!r}", "a cosine in [0, 1)")


@dataclass(frozen=True, eq=False)
class CapturedPoints:
    """A simulated point scan.

    Attributes:
        points: captured points (metres, Y up), the floor's included.
        normals: unit normals.
        num_floor: how many of them (the last ones) are the floor's.
        seen_fraction: share of the dense surface samples that some camera saw.
    """

    points: Float[np.ndarray, "N 3"]
    normals: Float[np.ndarray, "N 3"]
    num_floor: int
    seen_fraction: float


def _seen_from(
    points: Float[np.ndarray, "N 3"], normals: Float[np.ndarray, "N 3"], azimuth: float, cfg: CaptureConfig
) -> np.ndarray:
    """Which points a horizontal orthographic camera at ``azimuth`` (radians, 0 = in front, +Z) sees."""
    view = np.array([np.sin(azimuth), 0.0, np.cos(azimuth)])  # from the person towards the camera
    right = np.array([np.cos(azimuth), 0.0, -np.sin(azimuth)])
    facing = normals @ view >= cfg.facing
    depth = -(points @ view)  # smaller is nearer the camera
    u = np.floor(points @ right / cfg.pixel).astype(np.int64)
    v = np.floor(points[:, 1] / cfg.pixel).astype(np.int64)
    key = (u - u.min()) * (int(v.max() - v.min()) + 1) + (v - v.min())
    nearest = np.full(int(key.max()) + 1, np.inf)
    np.minimum.at(nearest, key, depth)
    return facing & (depth <= nearest[key] + cfg.depth_tolerance)


def simulate_capture(
    vertices: Float[np.ndarray, "V 3"], faces: Int[np.ndarray, "F 3"], config: CaptureConfig | None = None
) -> CapturedPoints:
    """What ``config.views`` depth cameras capture of a closed mesh (see the module docstring)."""
    cfg = config or CaptureConfig()
    dense = sample_surface(vertices, faces, cfg.samples, seed=cfg.seed)
    seen = np.zeros(len(dense.points), dtype=bool)
    for k in range(cfg.views):
        seen |= _seen_from(dense.points, dense.normals, 2.0 * np.pi * k / cfg.views, cfg)
    rng = np.random.default_rng(cfg.seed + 1)
    p, n = dense.points[seen], dense.normals[seen]
    if cfg.noise > 0:
        p = p + n * rng.normal(0.0, cfg.noise, size=(len(p), 1))
    num_floor = 0
    if cfg.floor:
        lo = np.asarray(vertices).min(0)
        centre = np.asarray(vertices).mean(0)
        ticks = np.arange(-cfg.floor_size / 2, cfg.floor_size / 2, cfg.floor_spacing)
        gx, gz = np.meshgrid(centre[0] + ticks, centre[2] + ticks)
        floor = np.stack([gx.ravel(), np.full(gx.size, lo[1] - 0.002), gz.ravel()], 1)
        if cfg.noise > 0:
            floor[:, 1] += rng.normal(0.0, cfg.noise, size=len(floor))
        p = np.concatenate([p, floor])
        n = np.concatenate([n, np.tile([0.0, 1.0, 0.0], (len(floor), 1))])
        num_floor = len(floor)
    return CapturedPoints(points=p, normals=n, num_floor=num_floor, seen_fraction=float(seen.mean()))


@dataclass(frozen=True, eq=False)
class CapturedScan:
    """One training scan of :func:`capture_outfit`: its file and what the intake did to it."""

    file: str
    captured_points: int
    seen_fraction: float
    interpolated_fraction: float
    repairs: tuple[str, ...]


@dataclass(frozen=True, eq=False)
class CapturedOutfit:
    """An outfit folder whose training scans were replaced by their simulated captures, meshed again."""

    out_dir: Path
    scans: tuple[CapturedScan, ...]


def capture_outfit(
    outfit_dir: str | Path,
    out_dir: str | Path,
    capture: CaptureConfig | None = None,
    reconstruct: ReconstructConfig | None = None,
    progress: Progress = NULL_PROGRESS,
) -> CapturedOutfit:
    """A copy of a ``fite synth`` outfit folder whose *training* scans are what the intake makes of
    their camera captures: each scan mesh captured by :func:`simulate_capture` (its own seed per
    scan), then meshed by :func:`fite_core.data.pointscan.reconstruct_point_scan` and sampled again
    with the scan's fit (:func:`fite_core.data.scan.scan_from_reconstruction`). The test scans and the ground
    truth stay as they are, so templates and avatars trained from either folder are scored alike.
    ``manifest.json`` gains a ``capture`` section (the settings and each scan's figures)."""
    src, dst = Path(outfit_dir), Path(out_dir)
    cap = capture or CaptureConfig()
    manifest = json.loads((src / "manifest.json").read_text())
    if dst.exists():
        raise InvalidInputError(f"{dst} exists", "a new output folder")
    train = [f for f in manifest["frames"] if f["split"] == "train"]
    points = int(manifest["config"]["points_per_scan"])
    shutil.copytree(src, dst)
    done: list[CapturedScan] = []
    for k, frame in enumerate(train):
        progress.update("synth.capture", k, len(train), message=frame["file"])
        progress.check_cancelled()
        scan = load_scan(src / frame["file"])
        shot = simulate_capture(scan.vertices, scan.faces, replace(cap, seed=cap.seed + 1000 * k))
        fit = Fit(pose=scan.pose, transl=scan.transl)
        seed = int(manifest.get("seed", 0)) + k
        rec = reconstruct_point_scan(shot.points, shot.normals, reconstruct, frame["file"])
        made = scan_from_reconstruction(rec, fit, points, seed, frame["file"])
        write_scan(dst / frame["file"], made)
        done.append(
            CapturedScan(
                file=frame["file"],
                captured_points=len(shot.points),
                seen_fraction=shot.seen_fraction,
                interpolated_fraction=rec.interpolated_fraction,
                repairs=made.repairs,
            )
        )
    progress.update("synth.capture", len(train), len(train))
    manifest["capture"] = {
        "settings": asdict(cap),
        "what": "training scans replaced by the intake's mesh of their simulated camera capture",
        "scans": [asdict(s) for s in done],
    }
    write_json(dst / "manifest.json", manifest)
    return CapturedOutfit(out_dir=dst, scans=tuple(done))
