# ruff: noqa: F811 (pytest fixtures imported from avatar_stage2_fixtures)
"""`fite export` and `fite preview` through the CLI runner, on a tiny trained avatar (STAND-IN templates)."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pygltflib
import pytest
from PIL import Image
from typer.testing import CliRunner

from fite_core.cli.main import app
from fite_core.data import PoseSequence, save_pose_sequence
from fite_core.export.preview import background_mask
from tests.fite_core.avatar.avatar_stage2_fixtures import stage2_data, trained  # noqa: F401 (fixtures)

runner = CliRunner()


def _text(res) -> str:
    return " ".join(res.output.split())


@pytest.fixture(scope="module")
def avatar_file(trained, tmp_path_factory):
    return trained.avatar.save(tmp_path_factory.mktemp("export_cli") / "avatar.pt")


@pytest.fixture(scope="module")
def three_poses(tmp_path_factory):
    poses = np.zeros((3, 72))
    poses[:, 16 * 3 + 2] = [-0.5, 0.0, 0.5]
    seq = PoseSequence(poses=poses, transl=np.zeros((3, 3)), fps=24.0, source="test")
    return save_pose_sequence(tmp_path_factory.mktemp("poses") / "three.json", seq)


def test_export_glb_of_a_pose_file(avatar_file, three_poses, tmp_path):
    """The CLI's part: arguments, the file and the summary (the built-in dance's 127-frame .glb is
    test_export_mesh.py's and the service's; ``--poses dance`` is read by the same load_motion as the
    preview's below)."""
    out = tmp_path / "three.glb"
    args = ["export", str(avatar_file), "--outfit", "skirt", "--poses", str(three_poses), "--out", str(out), "--json"]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["frames"] == 3 and summary["format"] == "glb" and summary["bytes"] == out.stat().st_size
    doc = pygltflib.GLTF2().load(str(out))
    prim = doc.meshes[0].primitives[0]
    assert len(prim.targets) == 3 and doc.accessors[prim.attributes.POSITION].count == summary["vertices"]
    assert doc.asset.extras["fps"] == 24.0  # the file's frame rate


def test_export_ply_mesh_and_poisson_of_an_uploaded_sequence(avatar_file, three_poses, tmp_path):
    for fmt in ("ply_mesh", "poisson_ply"):
        out = tmp_path / f"{fmt}.zip"
        args = ["export", str(avatar_file), "--outfit", "tight", "--poses", str(three_poses), "--format", fmt]
        res = runner.invoke(app, [*args, "--out", str(out), "--no-progress"])
        assert res.exit_code == 0, res.output
        assert "3 frames" in res.output
        with zipfile.ZipFile(out) as zf:
            assert zf.namelist() == ["frame_0000.ply", "frame_0001.ply", "frame_0002.ply"]


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        ({"--format": "fbx"}, "unknown format 'fbx'; accepted: glb | ply_mesh | poisson_ply"),
        ({"--outfit": "cape"}, "no outfit 'cape'"),
        ({"--method": "magic"}, "unknown method 'magic'"),
        ({"--poses": "no_such_file.npz"}, "no_such_file.npz"),
        ({"--fps": "-3"}, "--fps -3.0"),
    ],
)
def test_export_refuses_bad_input_in_one_line(avatar_file, tmp_path, change, needle):
    opts = {"--outfit": "skirt", "--poses": "dance", "--out": str(tmp_path / "x.glb"), **change}
    res = runner.invoke(app, ["export", str(avatar_file), *[x for kv in opts.items() for x in kv], "--no-progress"])
    assert res.exit_code == 2, res.output
    assert needle in _text(res)
    assert len(res.output.strip().splitlines()) == 1, res.output
    assert not (tmp_path / "x.glb").exists()


def test_export_refuses_a_file_that_is_not_an_avatar(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not torch")
    res = runner.invoke(
        app, ["export", str(bad), "--outfit", "skirt", "--poses", "dance", "--out", str(tmp_path / "a")]
    )
    assert res.exit_code == 2 and "error:" in res.output and "Traceback" not in res.output


def test_preview_png_shows_the_avatar(avatar_file, tmp_path):
    out = tmp_path / "preview.png"
    res = runner.invoke(app, ["preview", str(avatar_file), "--out", str(out), "--size", "128", "--json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["outfit"] == "tight"
    image = np.asarray(Image.open(out).convert("RGB"))
    assert image.shape == (128, 128, 3)
    drawn = ~background_mask(image)
    assert drawn.mean() > 0.05 and drawn[16:112, 32:96].mean() > drawn.mean()
    posed = tmp_path / "frame.png"
    args = ["preview", str(avatar_file), "--outfit", "skirt", "--poses", "dance", "--frame", "50", "--size", "128"]
    assert runner.invoke(app, [*args, "--out", str(posed)]).exit_code == 0
    assert (~background_mask(np.asarray(Image.open(posed).convert("RGB")))).mean() > 0.05
    res = runner.invoke(app, [*args[:-4], "--frame", "500", "--out", str(tmp_path / "no.png")])
    assert res.exit_code == 2 and "--frame 500" in _text(res) and not (tmp_path / "no.png").exists()
