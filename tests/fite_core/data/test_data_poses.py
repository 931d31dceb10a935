"""Pose sequences: every reader, the dispatcher, the up-axis rule, the frame-rate default, bad inputs."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest
import torch

from fite_core.body.joints import SMPL_PARENTS
from fite_core.body.lbs import lbs
from fite_core.data.axes import Z_UP_TO_Y_UP, compose_root, z_up_to_y_up
from fite_core.data.pose_sequence import PoseSequence, resolve_up_axis
from fite_core.data.poses import (
    BUILTIN_MOTIONS,
    builtin_motion,
    load_pose_sequence,
    natural_key,
    save_pose_sequence,
)
from fite_core.errors import InvalidInputError, ResourceLimitError, ShapeError

DANCE = "fite_core/data/assets/motions/dance_127f.npz"


def _motion(frames: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.normal(0.0, 0.3, (frames, 72)), rng.normal(0.0, 0.5, (frames, 3)) + [0.0, 0.0, 1.0]


# ------------------------------------------------------------------------------------- up axis rule


@pytest.mark.parametrize(
    ("requested", "declared", "keys", "axis"),
    [
        ("z", None, (), "z"),
        ("y", None, ("gender",), "y"),
        ("auto", "z", (), "z"),
        ("auto", "y", ("gender", "betas"), "y"),
        ("auto", None, ("poses", "trans", "gender"), "z"),
        ("auto", None, ("poses", "trans", "betas"), "z"),
        ("auto", None, ("poses", "trans", "dmpls"), "z"),
        ("auto", None, ("poses", "trans", "mocap_framerate"), "y"),
    ],
)
def test_up_axis_rule(requested, declared, keys, axis):
    assert resolve_up_axis(requested, declared, keys).axis == axis


def test_up_axis_rule_refuses_bad_values():
    with pytest.raises(InvalidInputError, match=r"up_axis = 'x'; accepted: one of \('auto', 'y', 'z'\)"):
        resolve_up_axis("x")
    with pytest.raises(InvalidInputError, match="declares up_axis 'up'"):
        resolve_up_axis("auto", "up")


# ------------------------------------------------------------------------------------ conversion


def test_root_composition_matches_matrices():
    rng = np.random.default_rng(0)
    root = rng.normal(0, 1.0, (20, 3))
    root[0] = [np.pi, 0, 0]  # 180 degrees
    from scipy.spatial.transform import Rotation

    got = Rotation.from_rotvec(compose_root(Z_UP_TO_Y_UP, root)).as_matrix()
    want = Z_UP_TO_Y_UP @ Rotation.from_rotvec(root).as_matrix()
    np.testing.assert_allclose(got, want, atol=1e-12)
    np.testing.assert_allclose(Z_UP_TO_Y_UP @ [0, 0, 1], [0, 1, 0])


def test_conversion_rotates_the_posed_body():
    """Posing the converted motion = rotating the body posed by the Z-up motion (exact with root_joint)."""
    rng = np.random.default_rng(1)
    joints = rng.normal(0, 0.3, (24, 3))
    verts = np.repeat(joints, 5, axis=0) + rng.normal(0, 0.05, (120, 3))
    weights = np.zeros((120, 24))
    weights[np.arange(120), np.arange(120) // 5] = 0.7
    weights[np.arange(120), [max(SMPL_PARENTS[j], 0) for j in np.arange(120) // 5]] += 0.3
    poses, transl = _motion(6)

    def pose(p, t):
        t_ = torch.from_numpy
        return lbs(t_(p), t_(verts), t_(joints), t_(weights), list(SMPL_PARENTS), transl=t_(t)).vertices.numpy()

    z_up = pose(poses, transl)
    exact = z_up_to_y_up(poses, transl, root_joint=joints[0])
    np.testing.assert_allclose(pose(exact.poses, exact.transl), z_up @ Z_UP_TO_Y_UP.T, atol=1e-9)
    np.testing.assert_array_equal(exact.poses[:, 3:], poses[:, 3:])
    plain = z_up_to_y_up(poses, transl)  # AMASS practice: the same motion, shifted by (R - I) j0
    offset = (Z_UP_TO_Y_UP - np.eye(3)) @ joints[0]
    np.testing.assert_allclose(pose(plain.poses, plain.transl) + offset, z_up @ Z_UP_TO_Y_UP.T, atol=1e-9)


# ----------------------------------------------------------------------------------- AMASS npz


def test_amass_smplh_z_up_is_converted_and_padded(tmp_path):
    poses, transl = _motion(10)
    smplh = np.concatenate([poses[:, :66], np.full((10, 90), 0.2)], 1)
    path = tmp_path / "walk_poses.npz"
    np.savez(
        path,
        poses=smplh,
        trans=transl,
        mocap_framerate=np.array(120.0),
        gender=np.array("female"),
        betas=np.zeros(16),
        dmpls=np.zeros((10, 8)),
    )
    seq = load_pose_sequence(path)
    assert seq.num_frames == 10 and seq.fps == 120.0
    want = z_up_to_y_up(np.concatenate([poses[:, :66], np.zeros((10, 6))], 1), transl)
    np.testing.assert_allclose(seq.poses, want.poses)
    np.testing.assert_allclose(seq.transl, want.transl)
    assert (seq.poses[:, 66:] == 0).all()
    assert any("SMPL-H (156)" in n for n in seq.notes)
    assert any("converted to Y-up (Z-up: AMASS metadata key 'gender' present)" in n for n in seq.notes)
    same = load_pose_sequence(path, up_axis="y")
    np.testing.assert_allclose(same.transl, transl)


def test_amass_66_and_72(tmp_path):
    poses, transl = _motion(4)
    np.savez(tmp_path / "a.npz", poses=poses[:, :66], trans=transl)
    seq = load_pose_sequence(tmp_path / "a.npz")
    assert seq.poses.shape == (4, 72) and any("22-joint (66)" in n for n in seq.notes)
    np.savez(tmp_path / "b.npz", poses=poses, trans=transl, up_axis=np.array("z"))
    seq = load_pose_sequence(tmp_path / "b.npz")
    assert any("Z-up as declared in the file" in n for n in seq.notes)


def test_builtin_dance_is_y_up_and_unchanged():
    dance = builtin_motion("dance")
    raw = np.load(DANCE, allow_pickle=False)
    assert dance.num_frames == 127 and dance.fps == 60.0
    np.testing.assert_allclose(dance.poses, raw["poses"].astype(np.float64))
    np.testing.assert_allclose(dance.transl, raw["trans"].astype(np.float64))
    assert dance.notes == ("kept as is (Y-up: no AMASS metadata keys and no declared up_axis)",)
    assert sorted(BUILTIN_MOTIONS) == ["dance"]
    with pytest.raises(InvalidInputError, match=r"no built-in motion 'salsa'; accepted: one of \['dance'\]"):
        builtin_motion("salsa")
    forced = load_pose_sequence(DANCE, up_axis="z")
    np.testing.assert_allclose(forced.transl, dance.transl @ Z_UP_TO_Y_UP.T, atol=1e-6)


def test_default_frame_rate_is_30(tmp_path):
    poses, transl = _motion(3)
    np.savez(tmp_path / "a.npz", poses=poses, trans=transl)
    seq = load_pose_sequence(tmp_path / "a.npz")
    assert seq.fps == 30.0 and "no frame rate in the file: 30 fps assumed" in seq.notes
    assert load_pose_sequence(tmp_path / "a.npz", fps=24).fps == 24.0


@pytest.mark.parametrize("dim", [69, 75, 165])
def test_amass_wrong_pose_length(tmp_path, dim):
    np.savez(tmp_path / "a.npz", poses=np.zeros((5, dim)), trans=np.zeros((5, 3)))
    with pytest.raises(ShapeError, match=rf"poses have {dim} values per frame; accepted: 72 values per frame.*156.*66"):
        load_pose_sequence(tmp_path / "a.npz")


def test_mismatched_frame_counts(tmp_path):
    poses, transl = _motion(8)
    np.savez(tmp_path / "a.npz", poses=poses, trans=transl[:6])
    with pytest.raises(ShapeError, match="mismatched frame counts: poses have 8 frames, transl has 6"):
        load_pose_sequence(tmp_path / "a.npz")
    np.savez(tmp_path / "z.npz", poses=poses, trans=transl[:6], gender=np.array("male"))
    with pytest.raises(ShapeError, match="mismatched frame counts"):
        load_pose_sequence(tmp_path / "z.npz")


def test_nan_and_units_in_sequences(tmp_path):
    poses, transl = _motion(5)
    poses[2, 7] = np.inf
    np.savez(tmp_path / "a.npz", poses=poses, trans=transl)
    with pytest.raises(InvalidInputError, match=r"poses contains 1 NaN/Inf value\(s\) \(first at index \(2, 7\)\)"):
        load_pose_sequence(tmp_path / "a.npz")
    poses, transl = _motion(5)
    np.savez(tmp_path / "b.npz", poses=poses, trans=transl * 1000.0)
    with pytest.raises(InvalidInputError, match=r"centimetres or millimetres\?"):
        load_pose_sequence(tmp_path / "b.npz")
    np.savez(tmp_path / "c.npz", poses=np.degrees(poses) * 10, trans=transl)
    with pytest.raises(InvalidInputError, match=r"\(degrees\?\)"):
        load_pose_sequence(tmp_path / "c.npz")


def test_object_array_and_pickle_refused(tmp_path):
    poses, transl = _motion(3)
    np.savez(tmp_path / "a.npz", poses=poses, trans=transl, gender=np.array(["male"], dtype=object))
    with pytest.raises(InvalidInputError, match="key 'gender' holds an object array"):
        load_pose_sequence(tmp_path / "a.npz")


# ------------------------------------------------------------------------------ per-frame files


def _write_frames(folder, poses, transl, names):
    folder.mkdir(parents=True, exist_ok=True)
    for name, p, t in zip(names, poses, transl, strict=True):
        np.savez(folder / name, pose=p, transl=t)


def test_natural_key():
    assert sorted(["f10.npz", "f2.npz", "f1.npz"], key=natural_key) == ["f1.npz", "f2.npz", "f10.npz"]


def test_frame_folder_in_natural_order(tmp_path):
    poses, transl = _motion(12)
    names = [f"frame_{i}.npz" for i in range(12)]
    _write_frames(tmp_path / "seq", poses, transl, names)
    (tmp_path / "seq" / "readme.txt").write_text("ignored")
    seq = load_pose_sequence(tmp_path / "seq")
    np.testing.assert_allclose(seq.poses, poses)
    np.testing.assert_allclose(seq.transl, transl)
    assert seq.fps == 30.0


def test_frame_zip_with_subfolder(tmp_path):
    poses, transl = _motion(11)
    names = [f"{i:d}.npz" for i in range(11)]
    _write_frames(tmp_path / "frames", poses, transl, names)
    path = tmp_path / "seq.zip"
    with zipfile.ZipFile(path, "w") as zf:
        for name in reversed(names):
            zf.write(tmp_path / "frames" / name, f"motion/{name}")
        zf.writestr("__MACOSX/motion/._0.npz", b"junk")
        zf.writestr("motion/.hidden.npz", b"junk")
    seq = load_pose_sequence(path, fps=50)
    np.testing.assert_allclose(seq.poses, poses)
    assert seq.fps == 50.0


def test_frame_with_wrong_pose_length_names_the_file(tmp_path):
    poses, transl = _motion(3)
    _write_frames(tmp_path / "seq", poses, transl, ["a.npz", "b.npz", "c.npz"])
    np.savez(tmp_path / "seq" / "b.npz", pose=np.zeros(69), transl=np.zeros(3))
    with pytest.raises(ShapeError, match=r"b\.npz: pose has 69 values; accepted: 72 axis-angle"):
        load_pose_sequence(tmp_path / "seq")


def test_empty_folder_zip_and_bad_zip(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(InvalidInputError, match="the folder holds no .npz frame files"):
        load_pose_sequence(tmp_path / "empty")
    (tmp_path / "bad.zip").write_bytes(b"not a zip")
    with pytest.raises(InvalidInputError, match="cannot be parsed as a zip archive"):
        load_pose_sequence(tmp_path / "bad.zip")
    with zipfile.ZipFile(tmp_path / "none.zip", "w") as zf:
        zf.writestr("a.txt", "x")
    with pytest.raises(InvalidInputError, match="the zip holds no .npz frame files"):
        load_pose_sequence(tmp_path / "none.zip")


def test_frame_zip_member_limit(tmp_path, monkeypatch):
    import fite_core.data.poses as poses_mod

    poses, transl = _motion(2)
    _write_frames(tmp_path / "f", poses, transl, ["0.npz", "1.npz"])
    with zipfile.ZipFile(tmp_path / "s.zip", "w") as zf:
        zf.write(tmp_path / "f" / "0.npz", "0.npz")
    monkeypatch.setattr(poses_mod, "MAX_FRAME_MEMBER_BYTES", 10)
    with pytest.raises(ResourceLimitError, match="frames of at most 10"):
        load_pose_sequence(tmp_path / "s.zip")


# ------------------------------------------------------------------------------------------ JSON


def test_json_layouts(tmp_path):
    poses, transl = _motion(4)
    a = tmp_path / "a.json"
    a.write_text(json.dumps({"poses": poses.tolist(), "transl": transl.tolist(), "fps": 25}))
    b = tmp_path / "b.json"
    b.write_text(json.dumps([{"pose": p.tolist(), "transl": t.tolist()} for p, t in zip(poses, transl, strict=True)]))
    c = tmp_path / "c.json"
    c.write_text(json.dumps({"frames": json.loads(b.read_text()), "fps": 24, "up_axis": "z"}))
    sa, sb, sc = (load_pose_sequence(p) for p in (a, b, c))
    np.testing.assert_allclose(sa.poses, poses)
    np.testing.assert_allclose(sb.transl, transl)
    assert (sa.fps, sb.fps, sc.fps) == (25.0, 30.0, 24.0)
    np.testing.assert_allclose(sc.transl, transl @ Z_UP_TO_Y_UP.T)


def test_json_bad_inputs(tmp_path):
    p = tmp_path / "a.json"
    p.write_text("[{")
    with pytest.raises(InvalidInputError, match=r"cannot be parsed as JSON.*accepted: \{\"poses\""):
        load_pose_sequence(p)
    p.write_text(json.dumps({"poses": np.zeros((3, 72)).tolist(), "transl": np.zeros((2, 3)).tolist()}))
    with pytest.raises(ShapeError, match="mismatched frame counts: poses have 3 frames, transl has 2"):
        load_pose_sequence(p)
    p.write_text(json.dumps({"poses": np.zeros((3, 66)).tolist(), "transl": np.zeros((3, 3)).tolist()}))
    with pytest.raises(ShapeError, match=r"poses have 66 values per frame; accepted: 72 values per frame"):
        load_pose_sequence(p)
    p.write_text(json.dumps([{"pose": [0] * 72}]))
    with pytest.raises(InvalidInputError, match="frame 0: has no 'transl'"):
        load_pose_sequence(p)


def test_unknown_type_lists_accepted(tmp_path):
    p = tmp_path / "walk.bvh"
    p.write_text("HIERARCHY")
    with pytest.raises(
        InvalidInputError, match=r"unknown pose-sequence file type '\.bvh'; accepted: a folder or \.zip"
    ):
        load_pose_sequence(p)


# ------------------------------------------------------------------------------------ the dataclass


def test_sequence_save_round_trip_and_helpers(tmp_path):
    poses, transl = _motion(9)
    seq = PoseSequence(poses, transl, fps=60.0)
    for name in ("s.npz", "s.json"):
        back = load_pose_sequence(save_pose_sequence(tmp_path / name, seq))
        np.testing.assert_allclose(back.poses, poses, atol=1e-6)
        np.testing.assert_allclose(back.transl, transl, atol=1e-6)
        assert back.fps == 60.0
        assert any("Y-up as declared" in n for n in back.notes)
    half = seq.subsample(2, start=1)
    assert half.num_frames == 4 and half.fps == 30.0
    np.testing.assert_array_equal(half.poses, poses[1::2])
    assert seq.frame(3).pose.shape == (72,)
    assert seq.duration_s == pytest.approx(9 / 60)
    with pytest.raises(ShapeError, match="mismatched frame counts"):
        PoseSequence(poses, transl[:3])
    with pytest.raises(InvalidInputError, match="no frames"):
        PoseSequence(np.zeros((0, 72)), np.zeros((0, 3)))
    with pytest.raises(InvalidInputError, match=r"frame rate is \[0.0\]"):
        PoseSequence(poses, transl, fps=0.0)
