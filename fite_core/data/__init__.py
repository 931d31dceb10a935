"""Formats in and out: scans, fits, pose sequences, meshes; validation with clear errors.

Importing this package loads numpy only (trimesh and scipy are imported when first needed).
"""

from fite_core.data.check import CheckReport, check_file, detect_kind
from fite_core.data.fit import Fit, fit_from_arrays, load_fit, read_fit_betas, save_fit
from fite_core.data.mesh_io import (
    LoadedMesh,
    PointCloud,
    load_mesh,
    load_points_ply,
    points_ply_bytes,
    save_mesh_ply,
    save_points_ply,
)
from fite_core.data.pose_sequence import DEFAULT_FPS, PoseSequence, resolve_up_axis
from fite_core.data.poses import builtin_motion, load_pose_sequence, save_pose_sequence
from fite_core.data.sampling import SurfaceSamples, resample_points, sample_surface
from fite_core.data.scan import (
    Scan,
    ScanFile,
    load_scan,
    load_scan_from_mesh,
    load_validated_scan,
    read_scan_file,
    save_scan,
    scan_from_mesh,
)
from fite_core.data.validate import MESH_CHECK_PRESETS, MeshCheckConfig, ValidMesh, validate_mesh

__all__ = [
    "DEFAULT_FPS",
    "MESH_CHECK_PRESETS",
    "CheckReport",
    "Fit",
    "LoadedMesh",
    "MeshCheckConfig",
    "PointCloud",
    "PoseSequence",
    "Scan",
    "SurfaceSamples",
    "ValidMesh",
    "builtin_motion",
    "check_file",
    "detect_kind",
    "fit_from_arrays",
    "load_fit",
    "load_mesh",
    "load_points_ply",
    "load_pose_sequence",
    "load_scan",
    "load_validated_scan",
    "read_scan_file",
    "ScanFile",
    "load_scan_from_mesh",
    "points_ply_bytes",
    "read_fit_betas",
    "resample_points",
    "resolve_up_axis",
    "sample_surface",
    "save_fit",
    "save_mesh_ply",
    "save_points_ply",
    "save_pose_sequence",
    "save_scan",
    "scan_from_mesh",
    "validate_mesh",
]
