# ruff: noqa: F811 (pytest fixtures imported from avatar_stage2_fixtures)
"""`fite avatar train`, `fite animate`, `fite fit-scan` (cpu preset, 2 steps; STAND-IN templates)."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from fite_core.cli.main import app
from fite_core.data import PoseSequence, builtin_motion, save_pose_sequence
from tests.fite_core.avatar.avatar_stage2_fixtures import stage2_data  # noqa: F401 (fixture)

runner = CliRunner()


def _text(res) -> str:
    """The output with rich's line wrapping undone."""
    return " ".join(res.output.split())


@pytest.fixture(scope="module")
def cli_avatar(stage2_data, tmp_path_factory):
    root = tmp_path_factory.mktemp("cli")
    tpls = []
    for d, t in zip(stage2_data.dirs, stage2_data.templates, strict=True):
        tpls += ["--templates", str(t.save(root / f"{d.name}.npz"))]
    out = root / "avatar.pt"
    dirs = [str(d) for d in stage2_data.dirs]
    res = runner.invoke(
        app, ["avatar", "train", *dirs, *tpls, "--preset", "cpu", "--steps", "2", "--out", str(out), "--json"]
    )
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["outfits"] == ["tight", "skirt"]
    return root, out


def test_animate_and_fit_scan(cli_avatar, stage2_data):
    root, avatar = cli_avatar
    dance = builtin_motion("dance")
    seq = save_pose_sequence(root / "seq.npz", PoseSequence(dance.poses[:2], dance.transl[:2], dance.fps))
    res = runner.invoke(
        app, ["animate", str(avatar), "--outfit", "tight", "--poses", str(seq), "--out", str(root / "anim")]
    )
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in (root / "anim").iterdir()) == ["frame_0000.ply", "frame_0001.ply"]
    res = runner.invoke(
        app,
        ["animate", str(avatar), "--outfit", "tight", "--poses", str(seq), "--out", str(root / "l"), "--method", "lbs"],
    )
    assert res.exit_code == 0, res.output
    scan = sorted((stage2_data.dirs[1] / "test").glob("*.npz"))[0]
    out2 = root / "avatar2.pt"
    res = runner.invoke(
        app,
        [
            "fit-scan",
            str(avatar),
            str(scan),
            "--outfit",
            "skirt",
            "--out",
            str(out2),
            "--name",
            "novel",
            "--steps",
            "2",
            "--json",
        ],
    )
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["outfits"] == ["tight", "skirt", "novel"]


def test_animate_takes_the_builtin_dance_by_name(cli_avatar, tmp_path, monkeypatch):
    _, avatar = cli_avatar
    monkeypatch.chdir(tmp_path)  # no file called "dance" here
    res = runner.invoke(
        app,
        ["animate", str(avatar), "--outfit", "tight", "--poses", "dance", "--out", "d", "--method", "lbs", "--json"],
    )
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["frames"] == 127 and len(list((tmp_path / "d").glob("frame_*.ply"))) == 127


def test_bad_inputs_write_nothing(cli_avatar, stage2_data):
    root, avatar = cli_avatar
    bad = root / "bad"
    nan_seq = root / "nan.npz"
    poses = np.zeros((3, 72), np.float32)
    poses[1, 4] = np.nan
    np.savez(nan_seq, poses=poses, trans=np.zeros((3, 3), np.float32))
    res = runner.invoke(
        app, ["animate", str(avatar), "--outfit", "tight", "--poses", str(nan_seq), "--out", str(bad / "a")]
    )
    assert res.exit_code == 2 and "NaN" in _text(res)
    short = root / "short.npz"
    np.savez(short, poses=np.zeros((3, 69), np.float32), trans=np.zeros((3, 3), np.float32))
    res = runner.invoke(
        app, ["animate", str(avatar), "--outfit", "tight", "--poses", str(short), "--out", str(bad / "b")]
    )
    assert res.exit_code == 2
    res = runner.invoke(
        app, ["animate", str(avatar), "--outfit", "coat", "--poses", str(short), "--out", str(bad / "c")]
    )
    assert res.exit_code == 2 and "tight, skirt" in _text(res)
    dirs = [str(d) for d in stage2_data.dirs]
    res = runner.invoke(
        app, ["avatar", "train", *dirs, "--templates", str(root / "tight.npz"), "--out", str(bad / "x.pt")]
    )
    assert res.exit_code == 2 and "2 outfit folders but 1 templates" in _text(res)
    other = stage2_data.templates[1]
    other.meta["body_fingerprint"] = "0123"
    try:
        other.save(root / "other.npz")
    finally:
        other.meta["body_fingerprint"] = stage2_data.body.fingerprint()
    tpls = ["--templates", str(root / "tight.npz"), "--templates", str(root / "other.npz")]
    res = runner.invoke(app, ["avatar", "train", *dirs, *tpls, "--steps", "1", "--out", str(bad / "y.pt")])
    assert res.exit_code == 2 and "made for body 0123" in _text(res)
    assert not bad.exists()


def test_templates_after_one_option_are_taken_in_order(tmp_path):
    from fite_core.cli.avatar_cmd import split_folders_and_templates

    (tmp_path / "tight").mkdir()
    (tmp_path / "dress").mkdir()
    args = [tmp_path / "tight", tmp_path / "dress", tmp_path / "d.npz"]
    folders, templates = split_folders_and_templates(args, [tmp_path / "t.npz"])
    assert folders == [tmp_path / "tight", tmp_path / "dress"]
    assert templates == [tmp_path / "t.npz", tmp_path / "d.npz"]
