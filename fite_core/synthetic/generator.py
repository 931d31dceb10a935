"""The synthetic clothed-people generator: canonical clothed meshes with known geometry, posed by
a real motion, written as a FITE data set.

Output, per outfit, under ``OUT/<outfit>/``::

    train/frame_0000.npz, frame_0002.npz, ...   FITE scan npz files (even frames; frame 0 is a
                                                calibration scan in the canonical pose unless
                                                ``SynthConfig.rest_frame`` is off)
    test/frame_0001.npz, frame_0003.npz, ...    (odd frames: they lie between training frames)
    gt_canonical.ply                            the canonical clothed mesh (canonical pose)
    gt_canonical_frames.npz                     per frame, that mesh with the frame's pose-dependent
                                                deformation (hem swing, wrinkles), not skinned:
                                                ``files`` (N, as in the manifest), ``vertices``
                                                (N x M x 3 float32); faces as gt_canonical.ply
    body.npz                                    the minimal body (BodyModel.save layout), in the
                                                subject's shape (the base body shaped by the betas)
    manifest.json                               outfit, seed, frames, split, parameters, body,
                                                shape (the true betas of the base body)

Subjects of other shapes: ``betas`` (or ``shape="random"``: seeded unit-normal betas within the
body's stated range) shape the base body before anything else; every frame npz then carries the
betas beside its pose and translation (a fit of the base body: posing it with those betas gives
the body inside the clothing, equal to posing body.npz).

Every file is written atomically and its bytes depend only on the inputs (seed, outfits, frames,
body, config): every random number comes from a generator seeded by the seed, nothing depends on
time. The manifest is written last: an outfit folder with a manifest is complete.

Dimension legend: N frames, M garment vertices, J joints.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from jaxtyping import Float

from fite_core.body import BodyModel, load_body
from fite_core.data.mesh_io import save_mesh_ply
from fite_core.data.sampling import sample_surface
from fite_core.data.scan import Scan
from fite_core.errors import InvalidInputError, ResourceLimitError
from fite_core.progress import NULL_PROGRESS, Progress
from fite_core.skinning import SkinningConfig, SkinningField, compute_diffused_skinning
from fite_core.synthetic.canonical_body import CanonicalBody, synthetic_canonical
from fite_core.synthetic.files import write_json, write_npz_reproducible, write_scan
from fite_core.synthetic.garment import (
    CanonicalOutfit,
    ShapeGrid,
    build_canonical_outfit,
    deformed_canonical,
    pose_outfit,
    prepare_grid,
)
from fite_core.synthetic.garment_skinning import SKIRT_DIFFUSED, SKIRT_MODELS, WeightsFn
from fite_core.synthetic.outfits import OUTFIT_NAMES, OUTFITS, Outfit, resolve_outfits
from fite_core.synthetic.poses import FramePoses, choose_poses, load_motion

log = logging.getLogger(__name__)

MANIFEST_FORMAT = "fite-synth/1"
FRAME_NAME = "frame_{:04d}.npz"
# Independent random streams derived from the seed (numpy SeedSequence spawn keys).
POSE_STREAM = 0
SAMPLE_STREAM = 1
SHAPE_STREAM = 2
SHAPE_DEFAULT, SHAPE_RANDOM = "default", "random"
SHAPES = (SHAPE_DEFAULT, SHAPE_RANDOM)
SHAPE_GIVEN = "betas"  # the manifest's shape.how when the caller gave the betas
SPLITS = ("train", "test")  # frame k goes to SPLITS[k % 2]
MIN_RESOLUTION = 16
# Above this the grid (about resolution^3 / 4 samples of 3 float64 and their distances) needs GBs.
MAX_RESOLUTION = 384
CANONICAL_MESH_FILE = "gt_canonical.ply"
CANONICAL_FRAMES_FILE = "gt_canonical_frames.npz"


@dataclass(frozen=True)
class SynthConfig:
    """Settings of the generator.

    Attributes:
        preset: the preset these settings started from.
        resolution: marching-cubes cells along the longest side of the clothed bounding box.
        points_per_scan: uniform surface samples (scan_pc / scan_n) in every scan.
        pose_noise_rad: standard deviation of the gaussian noise added to joint angles 1..23.
        canonical_hip_deg: the canonical pose's hip spread (FITE uses 15 degrees).
        motion: motion npz (poses, trans) the frames are taken from; ``None``: the built-in dance.
        skirt_model: how skirts and dresses move (see
            :mod:`fite_core.synthetic.garment_skinning`): ``"diffused"`` (the body's diffused
            skinning field, FITE's model) or ``"blended"`` (hanging from the hips).
        skinning_resolution: grid of the diffused field the ``"diffused"`` model solves.
        rest_frame: frame 0 (a training frame) is a calibration scan in the canonical pose, with the
            usual pose noise, as capture sessions begin with one; paper Eq. 7 then extracts the
            template near the canonical pose. ``False``: every frame's joints come from the motion.
    """

    preset: str = "default"
    resolution: int = 144
    points_per_scan: int = 20_000
    pose_noise_rad: float = 0.03
    canonical_hip_deg: float = 15.0
    motion: str | None = None
    skirt_model: str = SKIRT_DIFFUSED
    skinning_resolution: int = 64
    rest_frame: bool = True

    def __post_init__(self) -> None:
        if self.resolution > MAX_RESOLUTION:
            raise ResourceLimitError(f"resolution = {self.resolution}", f"at most {MAX_RESOLUTION} cells")
        if self.resolution < MIN_RESOLUTION:
            raise InvalidInputError(f"resolution = {self.resolution}", f"at least {MIN_RESOLUTION} cells")
        if self.points_per_scan < 1:
            raise InvalidInputError(f"points_per_scan = {self.points_per_scan}", "at least 1 point per scan")
        if self.skirt_model not in SKIRT_MODELS:
            raise InvalidInputError(f"skirt_model = {self.skirt_model!r}", " | ".join(SKIRT_MODELS))
        if self.pose_noise_rad < 0:
            raise InvalidInputError(f"pose_noise_rad = {self.pose_noise_rad}", "a non-negative angle in radians")

    @classmethod
    def from_preset(cls, name: str, **overrides: object) -> SynthConfig:
        """A named preset (see :data:`SYNTH_PRESETS`), with fields overridden by keyword."""
        if name not in SYNTH_PRESETS:
            raise InvalidInputError(f"unknown synth preset {name!r}", f"one of {', '.join(SYNTH_PRESETS)}")
        fields = {f.name for f in dataclasses.fields(cls)}
        bad = sorted(set(overrides) - fields)
        if bad:
            raise InvalidInputError(f"unknown SynthConfig fields {bad}", f"fields {sorted(fields)}")
        return dataclasses.replace(SYNTH_PRESETS[name], **overrides)  # type: ignore[arg-type]


SYNTH_PRESETS: dict[str, SynthConfig] = {
    # The data set of the issue: ~35-60k faces per canonical mesh, 20k samples per scan.
    "default": SynthConfig(preset="default"),
    # Small and fast, for tests: ~5-10k faces, 2k samples.
    "test": SynthConfig(preset="test", resolution=72, points_per_scan=2000, skinning_resolution=32),
}


@dataclass(frozen=True)
class OutfitResult:
    """What was written for one outfit."""

    name: str
    directory: Path
    train_files: tuple[Path, ...]
    test_files: tuple[Path, ...]
    canonical_vertices: int
    canonical_faces: int


@dataclass(frozen=True)
class SynthResult:
    """What :func:`generate` wrote."""

    out_dir: Path
    outfits: tuple[OutfitResult, ...]
    motion_frames: tuple[int, ...]
    betas: tuple[float, ...] | None = None


def _resolve_config(config: SynthConfig | str) -> SynthConfig:
    return SynthConfig.from_preset(config) if isinstance(config, str) else config


def _check_seed(seed: int) -> int:
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise InvalidInputError(f"seed = {seed!r}", "a non-negative integer")
    return int(seed)


def _sample_seed(seed: int, outfit: str, frame: int) -> int:
    seq = np.random.SeedSequence([seed, SAMPLE_STREAM, OUTFIT_NAMES.index(outfit), frame])
    return int(seq.generate_state(1)[0])


def frame_scan(
    co: CanonicalOutfit,
    canon: CanonicalBody,
    poses: FramePoses,
    k: int,
    config: SynthConfig,
    seed: int,
    deformed: Float[np.ndarray, "M 3"] | None = None,
) -> Scan:
    """The posed scan of frame ``k`` (mesh and uniform samples with unit normals); ``deformed``: the
    frame's :func:`~fite_core.synthetic.garment.deformed_canonical`, if already computed."""
    posed = pose_outfit(co, canon, poses.poses[k], poses.transl[k], deformed)
    samples = sample_surface(posed, co.faces, config.points_per_scan, seed=_sample_seed(seed, co.outfit.name, k))
    return Scan(
        pose=poses.poses[k],
        transl=poses.transl[k],
        vertices=posed,
        faces=co.faces,
        points=samples.points,
        normals=samples.normals,
    )


def _manifest(
    co: CanonicalOutfit,
    canon: CanonicalBody,
    poses: FramePoses,
    files: list[str],
    config: SynthConfig,
    seed: int,
    motion_name: str,
    shape: SubjectShape,
) -> dict[str, object]:
    body = canon.body
    skirt = None
    if co.skirt is not None:
        loft = co.skirt.loft
        skirt = {
            "region": dataclasses.asdict(co.skirt.region),
            "loft_heights": loft.heights,
            "loft_centres": loft.centres,
            "loft_semi_axes": loft.semi_axes,
        }
    frames = [
        {
            "index": k,
            "motion_frame": int(poses.motion_frames[k]),
            "split": SPLITS[k % 2],
            "file": files[k],
            "joints": "canonical pose" if (k == 0 and poses.rest_frame) else "motion",
        }
        for k in range(len(files))
    ]
    return {
        "format": MANIFEST_FORMAT,
        "outfit": co.outfit.name,
        "seed": seed,
        "config": dataclasses.asdict(config),
        "parameters": dataclasses.asdict(co.outfit),
        "fitted_skirt": skirt,
        "body": {
            "name": body.name,
            "fingerprint": body.fingerprint(),
            "vertices": body.num_vertices,
            "faces": int(body.faces.shape[0]),
            "file": "body.npz",
        },
        "shape": shape.manifest(),
        "canonical_pose": canon.pose,
        "canonical_frames": {
            "file": CANONICAL_FRAMES_FILE,
            "what": "gt_canonical.ply with each frame's pose-dependent deformation, before skinning",
        },
        "canonical_mesh": {
            "file": CANONICAL_MESH_FILE,
            "vertices": int(co.vertices.shape[0]),
            "faces": int(co.faces.shape[0]),
            "volume_m3": co.mesh.volume,
            "dropped_components": co.mesh.dropped_components,
        },
        "motion": {"name": motion_name, "frames_used": [int(i) for i in poses.motion_frames]},
        "points_per_scan": config.points_per_scan,
        "split": {
            "rule": "frame k: even k -> train, odd k -> test",
            "train": [f["file"] for f in frames if f["split"] == "train"],
            "test": [f["file"] for f in frames if f["split"] == "test"],
        },
        "frames": frames,
    }


def _remove_stale(directory: Path, keep: set[str]) -> None:
    """Delete frame files of an earlier, longer run so a folder holds exactly this run's frames."""
    for split in SPLITS:
        for path in sorted((directory / split).glob("frame_*.npz")):
            if f"{split}/{path.name}" not in keep:
                path.unlink()


def write_outfit(
    out_dir: Path,
    co: CanonicalOutfit,
    canon: CanonicalBody,
    poses: FramePoses,
    config: SynthConfig,
    seed: int,
    motion_name: str,
    progress: Progress = NULL_PROGRESS,
    shape: SubjectShape | None = None,
) -> OutfitResult:
    """Write one outfit's data set (frames, canonical mesh, body, manifest) under ``out_dir``."""
    directory = out_dir / co.outfit.name
    shape = shape if shape is not None else SubjectShape.unshaped(canon.body)
    save_mesh_ply(directory / CANONICAL_MESH_FILE, co.vertices, co.faces)
    write_npz_reproducible(directory / "body.npz", canon.body.to_npz_dict(), compress=True)
    frames = poses.poses.shape[0]
    files: list[str] = []
    deformed = np.empty((frames, co.vertices.shape[0], 3), dtype=np.float32)
    stage = f"synth.{co.outfit.name}.frames"
    for k in range(frames):
        progress.check_cancelled()
        rel = f"{SPLITS[k % 2]}/{FRAME_NAME.format(k)}"
        canonical_k = deformed_canonical(co, canon, poses.poses[k])
        write_scan(directory / rel, frame_scan(co, canon, poses, k, config, seed, canonical_k), shape.betas)
        deformed[k] = canonical_k
        files.append(rel)
        progress.update(stage, k + 1, frames)
    _remove_stale(directory, set(files))
    write_npz_reproducible(
        directory / CANONICAL_FRAMES_FILE, {"files": np.array(files), "vertices": deformed}, compress=True
    )
    write_json(directory / "manifest.json", _manifest(co, canon, poses, files, config, seed, motion_name, shape))
    return OutfitResult(
        name=co.outfit.name,
        directory=directory,
        train_files=tuple(directory / f for f in files if f.startswith("train/")),
        test_files=tuple(directory / f for f in files if f.startswith("test/")),
        canonical_vertices=int(co.vertices.shape[0]),
        canonical_faces=int(co.faces.shape[0]),
    )


@dataclass(frozen=True)
class SubjectShape:
    """The subject's shape: the base body and the betas it was shaped by (``None``: its own shape);
    ``how``: ``"default"`` (no betas), ``"betas"`` (given) or ``"random"`` (seeded)."""

    base_name: str
    base_fingerprint: str
    betas: Float[np.ndarray, " S"] | None
    beta_limit: float | None
    how: str

    @classmethod
    def unshaped(cls, body: BodyModel) -> SubjectShape:
        return cls(body.name, body.fingerprint(), None, body.beta_limit, SHAPE_DEFAULT)

    def manifest(self) -> dict[str, object]:
        return {
            "how": self.how,
            "betas": None if self.betas is None else [float(b) for b in self.betas],
            "base_body": {"name": self.base_name, "fingerprint": self.base_fingerprint},
            "beta_limit": self.beta_limit,
        }


def subject_shape(
    base: BodyModel, betas: Sequence[float] | np.ndarray | None, shape: str, seed: int
) -> tuple[BodyModel, SubjectShape]:
    """The body the outfits are built on and its :class:`SubjectShape`: ``base`` itself
    (``shape="default"``, no betas), shaped by ``betas``, or by seeded random betas
    (``shape="random"``: unit normal, clipped to the body's range; stream ``SHAPE_STREAM``)."""
    from fite_core.body.shape_space import random_betas

    if shape not in SHAPES:
        raise InvalidInputError(f"shape = {shape!r}", " | ".join(SHAPES))
    if shape == SHAPE_RANDOM:
        if betas is not None:
            raise InvalidInputError("both betas and shape='random' given", "betas or shape='random', not both")
        rng = np.random.default_rng(np.random.SeedSequence([seed, SHAPE_STREAM]))
        betas = random_betas(base.num_betas, base.beta_limit, rng)
    if betas is None:
        return base, SubjectShape.unshaped(base)
    checked = base.check_betas(betas)
    how = SHAPE_RANDOM if shape == SHAPE_RANDOM else SHAPE_GIVEN
    return base.shaped(checked), SubjectShape(base.name, base.fingerprint(), checked, base.beta_limit, how)


_FIELD_CACHE: dict[tuple[str, bytes, int], SkinningField] = {}
_FIELD_CACHE_SIZE = 2


def diffused_weights_fn(body: BodyModel, pose: Float[np.ndarray, " 72"], resolution: int) -> WeightsFn:
    """Weights of the body's diffused skinning field (default solver settings) in ``pose``.

    Solved once per body, pose and resolution in a process (a 64³ solve takes ~10 s).
    """
    pose64 = np.asarray(pose, dtype=np.float64)
    key = (body.fingerprint(), pose64.tobytes(), int(resolution))
    if key not in _FIELD_CACHE:
        while len(_FIELD_CACHE) >= _FIELD_CACHE_SIZE:
            _FIELD_CACHE.pop(next(iter(_FIELD_CACHE)))
        _FIELD_CACHE[key] = compute_diffused_skinning(body, pose64, SkinningConfig(resolution=int(resolution)))
    return _FIELD_CACHE[key].query_numpy


def canonical_outfits(
    body: BodyModel,
    outfits: tuple[Outfit, ...],
    config: SynthConfig,
    progress: Progress = NULL_PROGRESS,
) -> tuple[CanonicalBody, ShapeGrid, tuple[CanonicalOutfit, ...]]:
    """The canonical body, its shape grid and the canonical clothed meshes of ``outfits``.

    The grid covers every built-in outfit (not only those asked for), so an outfit's canonical
    mesh does not depend on which other outfits are built with it.
    """
    canon = synthetic_canonical(body, config.canonical_hip_deg)
    progress.update("synth.body_sdf", 0, 1)
    shape_grid = prepare_grid(canon, tuple(OUTFITS.values()), config.resolution)
    progress.update("synth.body_sdf", 1, 1)
    weights_fn = None
    if config.skirt_model == SKIRT_DIFFUSED and any(o.skirt is not None for o in outfits):
        progress.update("synth.skinning", 0, 1, message="diffused skinning of the body")
        weights_fn = diffused_weights_fn(body, canon.pose, config.skinning_resolution)
        progress.update("synth.skinning", 1, 1)
    built = []
    for i, outfit in enumerate(outfits):
        progress.check_cancelled()
        built.append(build_canonical_outfit(canon, shape_grid, outfit, weights_fn))
        progress.update("synth.canonical", i + 1, len(outfits))
    return canon, shape_grid, tuple(built)


def generate(
    out_dir: str | Path,
    outfits: str | tuple[str, ...] | list[str] = OUTFIT_NAMES,
    frames: int = 24,
    seed: int = 0,
    body: str | Path | BodyModel = "default",
    config: SynthConfig | str = "default",
    progress: Progress = NULL_PROGRESS,
    betas: Sequence[float] | np.ndarray | None = None,
    shape: str = SHAPE_DEFAULT,
) -> SynthResult:
    """Build the synthetic data set (see the module docstring).

    Args:
        out_dir: output folder (created; one sub-folder per outfit).
        outfits: outfit names (comma-separated or a sequence) out of :data:`OUTFIT_NAMES`.
        frames: number of frames (>= 2), spread over the motion; even ones train, odd ones test;
            frame 0 in the canonical pose when ``config.rest_frame``.
        seed: the seed of every random choice (pose noise, surface samples).
        body: ``"default"`` (the built-in body), a body model file, or a :class:`BodyModel`.
        config: a :class:`SynthConfig` or a preset name (``"default"``, ``"test"``).
        progress: progress and cancellation.
        betas: the subject's shape, betas of ``body`` (which must have shape blendshapes; within
            its stated range); the frames and the manifest carry them.
        shape: ``"default"`` (``body`` as it is, or shaped by ``betas``) or ``"random"`` (seeded
            betas, see :func:`subject_shape`).
    """
    cfg = _resolve_config(config)
    chosen = resolve_outfits(outfits)
    seed = _check_seed(seed)
    motion = load_motion(cfg.motion)
    if isinstance(frames, bool) or not isinstance(frames, int | np.integer):
        raise InvalidInputError(f"frames = {frames!r}", "an integer number of frames (at least 2)")
    rng = np.random.default_rng(np.random.SeedSequence([seed, POSE_STREAM]))
    base = body if isinstance(body, BodyModel) else load_body(body)
    model, subject = subject_shape(base, betas, shape, seed)
    canon, _, built = canonical_outfits(model, chosen, cfg, progress)
    poses = choose_poses(motion, int(frames), cfg.pose_noise_rad, rng, canon.pose if cfg.rest_frame else None)
    out = Path(out_dir)
    results = []
    for co in built:
        log.info("outfit %s: %d vertices, %d faces", co.outfit.name, co.vertices.shape[0], co.faces.shape[0])
        results.append(write_outfit(out, co, canon, poses, cfg, seed, motion.name, progress, subject))
    return SynthResult(
        out_dir=out,
        outfits=tuple(results),
        motion_frames=tuple(int(i) for i in poses.motion_frames),
        betas=None if subject.betas is None else tuple(float(b) for b in subject.betas),
    )
