"""Exports of animated avatars: fixed-topology meshes (glTF .glb, PLY mesh sequences), screened-Poisson
meshes per frame, and PNG previews (see the modules)."""

from fite_core.export.formats import EXPORT_FORMATS, ExportFormat, ExportResult, export_format, export_motion
from fite_core.export.gltf import glb_bytes, write_glb
from fite_core.export.mesh import (
    MeshAnimation,
    VertexInputs,
    animate_mesh,
    canonical_mesh,
    lbs_mesh,
    vertex_inputs,
    vertex_normals,
)
from fite_core.export.plyseq import mesh_ply_bytes, write_ply_mesh_zip, write_poisson_zip

__all__ = [
    "EXPORT_FORMATS",
    "ExportFormat",
    "ExportResult",
    "MeshAnimation",
    "VertexInputs",
    "animate_mesh",
    "canonical_mesh",
    "export_format",
    "export_motion",
    "glb_bytes",
    "lbs_mesh",
    "mesh_ply_bytes",
    "vertex_inputs",
    "vertex_normals",
    "write_glb",
    "write_ply_mesh_zip",
    "write_poisson_zip",
]
