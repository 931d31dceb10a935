"""`fite synth --betas / --shape random`: clothed subjects of other shapes, with the true betas in the
manifest and in every frame's fit, consistent with the shaped body."""

import json

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree
from typer.testing import CliRunner

from fite_core.body.loaders import load_body_npz
from fite_core.cli.main import app
from fite_core.data.fit import read_fit_betas
from fite_core.data.scan import load_scan
from fite_core.errors import InvalidInputError
from fite_core.synthetic import generate
from tests.fite_core.synthetic.synth_fixtures import default_body

BETAS = [2.0, 0.0, 0.0, 1.5]  # tall (beta 0: height) and heavier (beta 3: weight)
# metres: the tight outfit's scan points lie this close to the body they were made on (p95)
TIGHT_P95 = 0.03


@pytest.fixture(scope="module")
def shaped_set(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth-shaped")
    result = generate(out, "tight", frames=2, seed=0, body=default_body(), config="test", betas=BETAS)
    return out / "tight", result


def _p95_distance(points: np.ndarray, body_vertices: np.ndarray) -> float:
    return float(np.percentile(cKDTree(body_vertices).query(points)[0], 95))


def test_the_manifest_and_the_fits_carry_the_true_betas(shaped_set):
    directory, result = shaped_set
    manifest = json.loads((directory / "manifest.json").read_text())
    base = default_body()
    assert manifest["shape"]["betas"] == BETAS and manifest["shape"]["how"] == "betas"
    assert manifest["shape"]["base_body"] == {"name": base.name, "fingerprint": base.fingerprint()}
    assert manifest["shape"]["beta_limit"] == 2.0
    assert result.betas == tuple(BETAS)
    for rel in manifest["split"]["train"] + manifest["split"]["test"]:
        np.testing.assert_array_equal(read_fit_betas(directory / rel), BETAS)
    shaped = load_body_npz(directory / "body.npz")
    assert manifest["body"]["fingerprint"] == shaped.fingerprint() == base.shaped(BETAS).fingerprint()


def test_the_fits_pose_the_shaped_body_inside_the_clothing(shaped_set):
    directory, _ = shaped_set
    base, shaped = default_body(), load_body_npz(directory / "body.npz")
    scan = load_scan(directory / "test" / "frame_0001.npz")
    betas = read_fit_betas(directory / "test" / "frame_0001.npz")
    with_betas = base.pose(scan.pose, scan.transl, betas=betas[None], dtype=torch.float64).vertices[0].numpy()
    from_file = shaped.pose(scan.pose, scan.transl, dtype=torch.float64).vertices[0].numpy()
    np.testing.assert_allclose(with_betas, from_file, atol=1e-5)
    # the tight clothing hugs the shaped body, not the default one in the same pose
    plain = base.pose(scan.pose, scan.transl, dtype=torch.float64).vertices[0].numpy()
    assert _p95_distance(scan.points, with_betas) < TIGHT_P95 < _p95_distance(scan.points, plain)


def test_random_shapes_are_seeded_and_written(tmp_path):
    runner = CliRunner()
    args = ["--outfits", "tight", "--frames", "2", "--preset", "test", "--points", "300", "--shape", "random", "--json"]
    first = runner.invoke(app, ["synth", str(tmp_path / "a"), *args, "--seed", "3"])
    assert first.exit_code == 0, first.output
    betas = json.loads(first.stdout)["betas"]
    assert len(betas) == 10 and max(abs(b) for b in betas) <= 2.0 and any(b != 0 for b in betas)
    manifest = json.loads((tmp_path / "a" / "tight" / "manifest.json").read_text())
    assert manifest["shape"]["how"] == "random" and manifest["shape"]["betas"] == betas
    np.testing.assert_array_equal(read_fit_betas(tmp_path / "a" / "tight" / "train" / "frame_0000.npz"), betas)
    again = runner.invoke(app, ["synth", str(tmp_path / "b"), *args, "--seed", "3"])
    other = runner.invoke(app, ["synth", str(tmp_path / "c"), *args, "--seed", "4"])
    assert json.loads(again.stdout)["betas"] == betas != json.loads(other.stdout)["betas"]


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--betas", "2.5"], "beta 0 is 2.5, outside"),
        (["--betas", "1,x"], "not a list of numbers"),
        (["--betas", ",".join(["0"] * 11)], "11 betas"),
        (["--betas", "1", "--shape", "random"], "not both"),
        (["--shape", "round"], "shape = 'round'"),
    ],
)
def test_bad_shapes_are_refused_before_anything_is_written(tmp_path, extra, message):
    res = CliRunner().invoke(app, ["synth", str(tmp_path / "s"), "--outfits", "tight", "--frames", "2", *extra])
    assert res.exit_code == 2, res.output
    assert message in res.output and "Traceback" not in res.output
    assert not (tmp_path / "s").exists() or not any((tmp_path / "s").iterdir())


def test_the_default_shape_is_recorded_as_such(tmp_path):
    generate(tmp_path, "tight", frames=2, seed=0, body=default_body(), config="test")
    manifest = json.loads((tmp_path / "tight" / "manifest.json").read_text())
    assert manifest["shape"]["how"] == "default" and manifest["shape"]["betas"] is None
    assert read_fit_betas(tmp_path / "tight" / "train" / "frame_0000.npz") is None


def test_betas_of_a_body_without_shape_blendshapes_are_refused(tmp_path):
    from tests.fite_core.synthetic.synth_fixtures import standin

    with pytest.raises(InvalidInputError, match="no shape blendshapes"):
        generate(tmp_path, "tight", frames=2, body=standin(), config="test", betas=[1.0])
