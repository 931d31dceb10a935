"""The watertight test and the repairs that provably close a mesh."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from fite_core.data.repair import RepairConfig, edge_report, repair_mesh, signed_volume
from fite_core.data.validate import validate_mesh
from fite_core.errors import InvalidInputError
from tests.fite_core.data.data_fixtures import person_box, person_mesh


def _trimesh_closed(v, f) -> bool:
    m = trimesh.Trimesh(v, f, process=False)
    return bool(m.is_watertight and m.is_winding_consistent)


@pytest.mark.parametrize("drop", [0, 1, 5])
def test_edge_report_agrees_with_trimesh(drop):
    mesh = person_mesh(subdivisions=1)
    faces = mesh.faces[drop:]
    assert edge_report(faces).closed == _trimesh_closed(mesh.vertices, faces)
    flipped = mesh.faces.copy()
    flipped[:3] = flipped[:3, ::-1]
    rep = edge_report(flipped)
    assert not rep.closed and rep.misoriented_edges > 0 and rep.boundary_edges == 0
    assert not _trimesh_closed(mesh.vertices, flipped)


def test_closed_mesh_needs_nothing():
    mesh = person_mesh()
    out = repair_mesh(mesh.vertices, mesh.faces)
    assert out.watertight and out.actions == ()
    np.testing.assert_array_equal(out.faces, mesh.faces)


def test_hole_around_a_vertex_is_filled_by_a_fan():
    mesh = person_mesh(subdivisions=4)
    fan = np.flatnonzero((mesh.faces == 0).any(1))  # the 5 faces around an icosahedron corner
    faces = np.delete(mesh.faces, fan, axis=0)
    out = repair_mesh(mesh.vertices, faces)
    assert out.watertight and _trimesh_closed(out.vertices, out.faces)
    assert out.actions == ("filled 1 small hole(s)",)
    assert signed_volume(out.vertices, out.faces) > 0
    # the new centre vertex sits where the removed corner was, roughly
    assert len(out.vertices) == len(mesh.vertices)  # corner 0 unreferenced, dropped; one centre added


def test_large_hole_is_left_open():
    mesh = person_mesh()
    keep = mesh.triangles_center[:, 1] < 0.0
    out = repair_mesh(mesh.vertices, mesh.faces[keep])
    assert not out.watertight and out.report.boundary_edges > 0
    # allowing big holes closes it (the limit is what decides)
    big = repair_mesh(mesh.vertices, mesh.faces[keep], RepairConfig(max_hole_edges=1000, max_hole_perimeter=10.0))
    assert big.watertight


def test_inward_faces_are_turned_outward():
    mesh = person_mesh()
    out = repair_mesh(mesh.vertices, mesh.faces[:, ::-1])
    assert out.actions == ("turned inward-facing faces outward",)
    assert signed_volume(out.vertices, out.faces) > 0


def test_inconsistent_orientation_is_fixed():
    mesh = person_mesh()
    faces = mesh.faces.copy()
    faces[10:20] = faces[10:20, ::-1]
    out = repair_mesh(mesh.vertices, faces)
    assert out.watertight and "made the face orientation consistent" in out.actions
    assert _trimesh_closed(out.vertices, out.faces)


def test_duplicate_faces_and_soup():
    box = person_box()
    soup_v = box.vertices[box.faces.reshape(-1)]
    soup_f = np.arange(len(soup_v)).reshape(-1, 3)
    faces = np.concatenate([soup_f, soup_f[:2]])
    out = repair_mesh(soup_v, faces)
    assert out.watertight
    assert out.actions == ("merged 28 duplicate vertices", "removed 2 duplicate faces")


def test_nonmanifold_mesh_is_refused_with_counts():
    box = person_box()
    # a fin: one extra triangle on an existing edge, which then has three faces
    a, b = box.faces[0, :2]
    v = np.concatenate([box.vertices, [[1.0, 0.0, 0.0]]])
    f = np.concatenate([box.faces, [[a, b, 8]]])
    with pytest.raises(InvalidInputError, match=r"not watertight: 2 boundary \(hole\) edges, 1 non-manifold edges"):
        validate_mesh(v, f)
