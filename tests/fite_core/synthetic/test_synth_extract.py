import math

import numpy as np
import pytest
import trimesh

from fite_core.synthetic.extract import SynthesisError, extract_closed_mesh, largest_component, section_loops
from fite_core.synthetic.sdf import Grid
from tests.fite_core.synthetic.synth_fixtures import built


def _spheres(grid: Grid, spheres: list[tuple[tuple[float, float, float], float]]) -> np.ndarray:
    pts = grid.points()
    d = np.full(pts.shape[0], np.inf)
    for centre, r in spheres:
        d = np.minimum(d, np.linalg.norm(pts - np.array(centre), axis=1) - r)
    return d.reshape(grid.shape)


def test_sphere_is_closed_outward_and_has_the_right_volume():
    g = Grid.around(np.full(3, -0.3), np.full(3, 0.3), resolution=40)
    mesh = extract_closed_mesh(_spheres(g, [((0, 0, 0), 0.3)]), g, "sphere")
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    assert tm.is_watertight and tm.is_winding_consistent
    assert tm.volume > 0 and mesh.volume == pytest.approx(tm.volume)
    assert mesh.volume == pytest.approx(4 / 3 * math.pi * 0.3**3, rel=0.02)
    assert mesh.dropped_components == 0
    # outward: the normal of each face points away from the centre
    centres = mesh.vertices[mesh.faces].mean(1)
    assert np.all(np.einsum("ij,ij->i", tm.face_normals, centres) > 0)


def test_largest_component_is_kept():
    g = Grid.around(np.array([-0.3, -0.3, -0.3]), np.array([0.6, 0.3, 0.3]), resolution=45)
    mesh = extract_closed_mesh(_spheres(g, [((0, 0, 0), 0.25), ((0.5, 0, 0), 0.06)]), g, "two spheres")
    assert mesh.dropped_components == 1
    assert mesh.vertices[:, 0].max() < 0.3
    v, f, dropped = largest_component(mesh.vertices, mesh.faces)
    assert dropped == 0 and v.shape == mesh.vertices.shape


def test_extraction_refuses_cut_or_empty_surfaces():
    g = Grid.around(np.full(3, -0.3), np.full(3, 0.3), resolution=20, padding_cells=0)
    with pytest.raises(SynthesisError, match="touches the grid border"):
        extract_closed_mesh(_spheres(g, [((0, 0, 0), 0.35)]), g, "big sphere")
    with pytest.raises(SynthesisError, match="no zero crossing"):
        extract_closed_mesh(np.ones(g.shape), g, "nothing")
    with pytest.raises(SynthesisError, match="shape"):
        extract_closed_mesh(np.ones((2, 2, 2)), g, "wrong")


def test_section_loops_counts_closed_loops():
    g = Grid.around(np.array([-0.3, -0.3, -0.3]), np.array([0.6, 0.3, 0.3]), resolution=45)
    values = _spheres(g, [((0, 0, 0), 0.2), ((0.4, 0, 0), 0.15)])
    from skimage.measure import marching_cubes

    verts, faces, _, _ = marching_cubes(values, 0.0)
    verts, faces = g.to_world(verts), faces.astype(np.int64)
    assert section_loops(verts, faces, 0.0) == 2
    assert section_loops(verts, faces, 0.17) == 1  # above the small sphere only the big one is cut
    assert section_loops(verts, faces, 0.25) == 0


def test_section_loops_agree_with_trimesh_on_the_body():
    canon, _, _ = built("default", "test")
    tm = trimesh.Trimesh(canon.vertices, canon.faces, process=False)
    for joint in ("left_knee", "spine1", "left_shoulder", "neck"):
        y = float(canon.joint(joint)[1]) + 0.013
        section = tm.section(plane_origin=[0, y, 0], plane_normal=[0, 1, 0])
        closed = [e for e in section.entities if e.closed and len(e.points) > 3]
        assert section_loops(canon.vertices, canon.faces, y) == len(closed), joint
