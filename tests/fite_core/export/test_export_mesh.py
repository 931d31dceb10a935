# ruff: noqa: F811 (pytest fixtures imported from avatar_stage2_fixtures)
"""fite_core.export: the template mesh decoded per frame, .glb (read back with pygltflib and trimesh),
PLY mesh zips, screened-Poisson zips and PNG previews, on a tiny trained avatar (STAND-IN templates)."""

from __future__ import annotations

import io
import zipfile
from dataclasses import replace

import numpy as np
import pygltflib
import pytest
import torch
import trimesh

from fite_core.avatar.animate import animate, batch_inputs
from fite_core.avatar.render import PosMapCache
from fite_core.data import builtin_motion
from fite_core.data.poisson import PoissonConfig
from fite_core.errors import InvalidInputError, ShapeError
from fite_core.eval.baselines import animate_lbs
from fite_core.export import (
    MeshAnimation,
    animate_mesh,
    canonical_mesh,
    export_motion,
    glb_bytes,
    lbs_mesh,
    vertex_inputs,
    vertex_normals,
    write_ply_mesh_zip,
    write_poisson_zip,
)
from fite_core.export.mesh import vertex_normals_reference
from fite_core.export.preview import PreviewConfig, background_mask, png_bytes, render_mesh, render_points
from tests.fite_core.avatar.avatar_stage2_fixtures import stage2_data, trained  # noqa: F401 (fixtures)

OUTFIT = "skirt"
# the frames of the dance that the tests of the decoded mesh look at: ``dance_mesh`` decodes these only (the
# whole dance, 127 frames, is decoded once, by export_motion in test_dance_glb_reads_back_...)
FRAMES = (*range(10), 63, 64, 100, 126)


def at(frame: int) -> int:
    """The index in ``dance_mesh`` of frame ``frame`` of the dance."""
    return FRAMES.index(frame)


@pytest.fixture(scope="module")
def avatar(trained):
    return trained.avatar


@pytest.fixture(scope="module")
def dance():
    return builtin_motion("dance")


@pytest.fixture(scope="module")
def dance_mesh(avatar, dance) -> MeshAnimation:
    """The dance's ``FRAMES`` decoded (its frame ``k`` at index ``at(k)``)."""
    frames = list(FRAMES)
    return animate_mesh(avatar, OUTFIT, dance.poses[frames], dance.transl[frames], fps=dance.fps)


def glb_frames(doc: pygltflib.GLTF2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(base positions V x 3, morph target positions T x V x 3, faces F x 3) of a .glb read by pygltflib."""
    blob = doc.binary_blob()

    def read(index: int, dtype: str, width: int) -> np.ndarray:
        acc = doc.accessors[index]
        view = doc.bufferViews[acc.bufferView]
        start = (view.byteOffset or 0) + (acc.byteOffset or 0)
        data = np.frombuffer(blob, dtype=dtype, count=acc.count * width, offset=start)
        return data.reshape(acc.count, width) if width > 1 else data

    prim = doc.meshes[0].primitives[0]
    base = read(prim.attributes.POSITION, "<f4", 3)
    targets = np.stack([read(t["POSITION"], "<f4", 3) for t in prim.targets])
    faces = read(prim.indices, "<u4", 1).reshape(-1, 3)
    return base, targets, faces


# ---- the decoded mesh ----------------------------------------------------------------------------


def test_vertex_codes_match_a_brute_force_inverse_distance_weighting(avatar):
    entry = avatar.outfit(OUTFIT)
    for k in (1, 4):
        got = vertex_inputs(entry, neighbours=k)
        some = np.arange(0, len(entry.vertices), 97)
        for i in some:
            d = np.linalg.norm(entry.points - entry.vertices[i], axis=1)
            near = np.argsort(d, kind="stable")[:k]
            w = 1.0 / d[near]
            want = (w[:, None] * entry.geom[near]).sum(0) / w.sum()
            np.testing.assert_allclose(got.geom[i], want, rtol=1e-4, atol=1e-6)
        assert got.neighbours == k and got.geom.shape == (len(entry.vertices), entry.geom.shape[1])
        np.testing.assert_array_equal(got.weights, entry.vertex_weights.astype(np.float32))


def test_a_vertex_on_a_template_point_takes_that_points_code(avatar):
    entry = avatar.outfit(OUTFIT)
    moved = entry.vertices.copy()
    moved[:5] = entry.points[[3, 10, 20, 30, 40]]
    got = vertex_inputs(replace(entry, vertices=moved, _mesh=[]), neighbours=4)
    np.testing.assert_allclose(got.geom[:5], entry.geom[[3, 10, 20, 30, 40]], atol=1e-6)
    with pytest.raises(InvalidInputError, match="neighbours"):
        vertex_inputs(entry, neighbours=0)


def test_every_frame_is_the_decoders_output_at_the_vertices(avatar, dance, dance_mesh):
    entry = avatar.outfit(OUTFIT)
    assert dance.num_frames == 127 and dance_mesh.num_frames == len(FRAMES)
    assert dance_mesh.vertices.shape == (len(FRAMES), len(entry.vertices), 3)
    np.testing.assert_array_equal(dance_mesh.faces, entry.faces)
    assert np.isfinite(dance_mesh.vertices).all() and np.isfinite(dance_mesh.normals).all()
    inputs = vertex_inputs(entry)
    model = avatar.build_model()
    t = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
    for k in (0, 63, 126):
        x = batch_inputs(entry, avatar.skeleton, avatar.render_config, dance.poses[k : k + 1], dance.transl[k : k + 1])
        with torch.no_grad():
            out = model(x.posmaps, t(inputs.vertices), t(inputs.weights), t(inputs.geom), x.transforms, x.transl)
        np.testing.assert_allclose(dance_mesh.vertices[at(k)], out.points[0].numpy(), atol=1e-5)
        np.testing.assert_allclose(dance_mesh.normals[at(k)], out.normals[0].numpy(), atol=1e-5)


def test_the_mesh_lies_on_the_decoded_point_cloud_of_the_same_frame(avatar, dance, dance_mesh):
    from scipy.spatial import cKDTree

    entry = avatar.outfit(OUTFIT)
    spacing = cKDTree(entry.points).query(entry.vertices)[0].mean()  # vertex -> template point, canonical
    clouds = animate(avatar, OUTFIT, dance.poses[[0, 100]], dance.transl[[0, 100]])
    for i, k in enumerate((0, 100)):
        d = cKDTree(clouds.points[i]).query(dance_mesh.vertices[at(k)])[0]
        assert d.mean() < 1.5 * spacing + 0.002, (k, d.mean(), spacing)
    other = cKDTree(clouds.points[1]).query(dance_mesh.vertices[at(0)])[0].mean()
    assert other > 3 * spacing  # a wrong frame would not fit


def test_lbs_mesh_poses_the_template_mesh_by_lbs_only(avatar, dance):
    mesh = lbs_mesh(avatar, OUTFIT, dance.poses[:2], dance.transl[:2], fps=dance.fps)
    entry = avatar.outfit(OUTFIT)
    canon = lbs_mesh(avatar, OUTFIT, avatar.skeleton.canonical_pose[None], None)
    np.testing.assert_allclose(canon.vertices[0], entry.vertices, atol=1e-5)
    assert mesh.num_frames == 2 and not np.allclose(mesh.vertices[0], mesh.vertices[1])


def test_vertex_normals_of_a_cube_point_outward_and_match_the_reference(avatar):
    box = trimesh.creation.box()
    n = vertex_normals(box.vertices, box.faces)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-6)
    assert (np.einsum("ij,ij->i", n, box.vertices) > 0).all()
    entry = avatar.outfit(OUTFIT)
    fast = vertex_normals(entry.vertices, entry.faces)
    np.testing.assert_allclose(fast, vertex_normals_reference(entry.vertices, entry.faces), atol=1e-6)
    unused = np.concatenate([box.vertices, [[5.0, 5.0, 5.0]]])
    np.testing.assert_array_equal(vertex_normals(unused, box.faces)[-1], 0.0)


def test_mesh_animation_refuses_bad_shapes():
    with pytest.raises(ShapeError):
        MeshAnimation(np.zeros((2, 4, 3)), np.zeros((2, 5, 3)), np.array([[0, 1, 2]]), 30.0)
    with pytest.raises(InvalidInputError, match="face indices"):
        MeshAnimation(np.zeros((1, 3, 3)), np.zeros((1, 3, 3)), np.array([[0, 1, 3]]), 30.0)
    with pytest.raises(InvalidInputError, match="fps"):
        MeshAnimation(np.zeros((1, 3, 3)), np.zeros((1, 3, 3)), np.array([[0, 1, 2]]), 0.0)


# ---- .glb ------------------------------------------------------------------------------------------


def test_dance_glb_reads_back_with_127_frames_of_the_same_vertex_count(avatar, dance, tmp_path):
    """The issue's done-when: a .glb of the built-in dance reads back with 127 frames of the same vertex count."""
    entry = avatar.outfit(OUTFIT)
    result = export_motion(avatar, OUTFIT, dance.poses, dance.transl, dance.fps, "glb", tmp_path / "dance.glb")
    assert (result.frames, result.vertices, result.faces) == (127, len(entry.vertices), len(entry.faces))
    doc = pygltflib.GLTF2().load(str(result.path))
    base, targets, faces = glb_frames(doc)
    assert targets.shape == (127, len(entry.vertices), 3)
    assert base.shape == (len(entry.vertices), 3) and faces.shape == entry.faces.shape
    assert np.isfinite(base).all() and np.isfinite(targets).all()
    np.testing.assert_array_equal(faces, entry.faces)
    np.testing.assert_array_equal(targets[0], 0.0)
    (anim,) = doc.animations
    sampler = anim.samplers[anim.channels[0].sampler]
    assert anim.channels[0].target.path == "weights" and sampler.interpolation == "STEP"
    assert doc.accessors[sampler.input].count == 128 and doc.accessors[sampler.output].count == 128 * 127
    assert doc.accessors[sampler.input].max == [pytest.approx(127 / dance.fps)]  # the last frame lasts 1 / fps
    assert doc.meshes[0].extras["targetNames"][126] == "frame_0126"
    assert doc.asset.extras["fps"] == dance.fps
    scene = trimesh.load(str(result.path))
    (geom,) = scene.geometry.values()
    assert geom.vertices.shape == (len(entry.vertices), 3) and geom.faces.shape == entry.faces.shape


def test_glb_frame_k_is_the_decoded_frame_k(dance_mesh):
    doc = pygltflib.GLTF2().load_from_bytes(glb_bytes(dance_mesh))
    base, targets, _ = glb_frames(doc)
    for k in (0, 1, 64, 126):
        np.testing.assert_allclose(base + targets[at(k)], dance_mesh.vertices[at(k)], atol=1e-5)
    prim = doc.meshes[0].primitives[0]
    acc = doc.accessors[prim.targets[at(64)]["POSITION"]]
    np.testing.assert_allclose(acc.max, targets[at(64)].max(0), atol=1e-6)  # the bounds glTF requires
    assert "NORMAL" in prim.targets[0] and prim.attributes.NORMAL is not None


def test_glb_without_normals_is_about_half_the_size(dance_mesh):
    small = dance_mesh.vertices[:10]
    anim = MeshAnimation(small, dance_mesh.normals[:10], dance_mesh.faces, 30.0)
    with_n, without = glb_bytes(anim), glb_bytes(anim, normals=False)
    doc = pygltflib.GLTF2().load_from_bytes(without)
    assert "NORMAL" not in doc.meshes[0].primitives[0].targets[0]
    assert 0.4 < len(without) / len(with_n) < 0.7


# ---- PLY mesh zips -----------------------------------------------------------------------------


def test_ply_mesh_zip_reads_back_with_trimesh(dance_mesh, tmp_path):
    anim = MeshAnimation(dance_mesh.vertices[:5], dance_mesh.normals[:5], dance_mesh.faces, 30.0)
    path = write_ply_mesh_zip(tmp_path / "frames.zip", anim)
    with zipfile.ZipFile(path) as zf:
        names = zf.namelist()
        assert names == [f"frame_{k:04d}.ply" for k in range(5)]
        for k in (0, 4):
            mesh = trimesh.load(io.BytesIO(zf.read(names[k])), file_type="ply", process=False)
            np.testing.assert_allclose(mesh.vertices, anim.vertices[k], atol=1e-6)
            np.testing.assert_array_equal(mesh.faces, anim.faces)
            np.testing.assert_allclose(mesh.vertex_normals, anim.vertex_normals(k), atol=1e-5)


def test_poisson_zip_has_a_mesh_per_frame_near_the_points(avatar, dance, tmp_path):
    # the template points posed by LBS (their normals are exact; the 6-step avatar's predicted ones are not yet)
    frames = animate_lbs(avatar, OUTFIT, dance.poses[:2], dance.transl[:2])
    path = write_poisson_zip(tmp_path / "poisson.zip", frames, PoissonConfig(depth=6, full_depth=4))
    from scipy.spatial import cKDTree

    with zipfile.ZipFile(path) as zf:
        assert zf.namelist() == ["frame_0000.ply", "frame_0001.ply"]
        for k in range(2):
            mesh = trimesh.load(io.BytesIO(zf.read(f"frame_{k:04d}.ply")), file_type="ply", process=False)
            assert len(mesh.faces) > 100 and np.isfinite(mesh.vertices).all()
            assert cKDTree(frames.points[k]).query(mesh.vertices)[0].mean() < 0.03


def test_export_refuses_unknown_formats_methods_and_outfits(avatar, dance, tmp_path):
    p, t = dance.poses[:1], dance.transl[:1]
    with pytest.raises(InvalidInputError, match="glb | ply_mesh | poisson_ply"):
        export_motion(avatar, OUTFIT, p, t, 30.0, "fbx", tmp_path / "x")
    with pytest.raises(InvalidInputError, match="method"):
        export_motion(avatar, OUTFIT, p, t, 30.0, "glb", tmp_path / "x", method="magic")
    with pytest.raises(InvalidInputError, match="no outfit 'cape'"):
        export_motion(avatar, "cape", p, t, 30.0, "glb", tmp_path / "x")
    with pytest.raises(ShapeError):
        export_motion(avatar, OUTFIT, np.zeros((2, 71)), None, 30.0, "glb", tmp_path / "x")
    assert not (tmp_path / "x").exists()


# ---- previews ----------------------------------------------------------------------------------


def _drawn_box(image: np.ndarray) -> tuple[float, int, int, int, int]:
    drawn = ~background_mask(image)
    rows, cols = np.nonzero(drawn)
    return float(drawn.mean()), rows.min(), rows.max(), cols.min(), cols.max()


def test_mesh_preview_shows_the_body_in_the_middle(avatar):
    mesh = canonical_mesh(avatar, OUTFIT)
    image = render_mesh(mesh.vertices[0], mesh.faces, PreviewConfig(width=256, height=256))
    assert image.shape == (256, 256, 3) and image.dtype == np.uint8
    share, top, bottom, left, right = _drawn_box(image)
    assert share > 0.05
    assert bottom - top > 0.7 * 256  # the body's height fills the picture (margin 1.15)
    assert abs((top + bottom) / 2 - 128) < 20 and abs((left + right) / 2 - 128) < 30
    assert len(np.unique(image[~background_mask(image)].reshape(-1, 3), axis=0)) > 20  # shaded, not flat


def test_points_preview_is_coloured_by_normal(dance):
    sphere = trimesh.creation.icosphere(subdivisions=4)
    image = render_points(
        sphere.vertices * 0.5 + [0, 1, 0], sphere.vertex_normals, PreviewConfig(width=128, height=128)
    )
    share, top, bottom, left, right = _drawn_box(image)
    assert share > 0.2 and abs((top + bottom) / 2 - 64) < 8 and abs((left + right) / 2 - 64) < 8
    top_px = image[top + 3, (left + right) // 2].astype(int)  # normals up: green (+Y) dominates
    assert top_px[1] > top_px[0] and top_px[1] > top_px[2]
    assert png_bytes(image)[:8] == b"\x89PNG\r\n\x1a\n"


def test_preview_refuses_bad_input():
    with pytest.raises(InvalidInputError, match="width"):
        PreviewConfig(width=3)
    with pytest.raises(InvalidInputError, match="NaN"):
        render_points(np.full((4, 3), np.nan), np.ones((4, 3)))
    with pytest.raises(ShapeError):
        render_mesh(np.zeros((3, 3)), np.array([[0, 1, 5]]))


def test_posmap_cache_is_shared_between_points_and_mesh(avatar, dance):
    cache = PosMapCache()
    animate(avatar, OUTFIT, dance.poses[:3], dance.transl[:3], cache=cache)
    rendered = cache.stats.rendered
    mesh = animate_mesh(avatar, OUTFIT, dance.poses[:3], dance.transl[:3], cache=cache)
    assert mesh.num_frames == 3 and cache.stats.rendered == rendered  # the same position maps: no new render


def test_pyrender_previews_and_the_float_osmesa_renderer_share_a_process(avatar, dance):
    """A worker renders position maps (fite_core's OSMesa context) and previews (pyrender's) in turn."""
    osmesa = replace(avatar, render_config=replace(avatar.render_config, backend="osmesa"))
    reference = replace(avatar, render_config=replace(avatar.render_config, backend="reference"))
    before = animate(osmesa, OUTFIT, dance.poses[:2], dance.transl[:2])
    first = render_points(before.points[0], before.normals[0], PreviewConfig(width=64, height=64))
    after = animate(osmesa, OUTFIT, dance.poses[2:4], dance.transl[2:4])
    want = animate(reference, OUTFIT, dance.poses[2:4], dance.transl[2:4])
    np.testing.assert_allclose(after.points, want.points, atol=1e-5)
    second = render_points(before.points[0], before.normals[0], PreviewConfig(width=64, height=64))
    np.testing.assert_array_equal(first, second)
