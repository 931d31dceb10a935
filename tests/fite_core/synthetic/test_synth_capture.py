"""`fite synth --capture-views`: training scans replaced by the intake's mesh of their camera capture."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from fite_core.cli.main import app
from fite_core.data.scan import load_scan
from fite_core.errors import InvalidInputError
from fite_core.synthetic.capture import CaptureConfig, capture_outfit
from fite_core.template.quality import volumetric_iou

pytestmark = pytest.mark.xdist_group("pointscan")


@pytest.fixture(scope="module")
def captured_set(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth")
    args = ["synth", str(out), "--outfits", "tight", "--frames", "2", "--preset", "test", "--no-progress"]
    result = CliRunner().invoke(app, [*args, "--capture-views", "3", "--capture-noise-mm", "2", "--json"])
    assert result.exit_code == 0, result.output
    return out, json.loads(result.output)


def test_the_captured_outfit_keeps_fits_and_test_scans_and_differs_in_its_training_meshes(captured_set) -> None:
    out, summary = captured_set
    clean, captured = out / "tight", out / "tight-captured"
    assert summary["captured"][0]["directory"] == str(captured) and summary["captured"][0]["scans"] == 1
    manifest = json.loads((captured / "manifest.json").read_text())
    assert manifest["capture"]["settings"]["views"] == 3
    assert manifest["capture"]["settings"]["noise"] == pytest.approx(0.002)
    for frame in manifest["frames"]:
        a, b = load_scan(clean / frame["file"]), load_scan(captured / frame["file"])
        np.testing.assert_array_equal(a.pose, b.pose)
        np.testing.assert_array_equal(a.transl, b.transl)
        if frame["split"] == "test":
            assert (clean / frame["file"]).read_bytes() == (captured / frame["file"]).read_bytes()
        else:
            assert len(a.vertices) != len(b.vertices)  # a new mesh, from points
            assert a.points.shape == b.points.shape
            assert volumetric_iou(b.vertices, b.faces, a.vertices, a.faces, num_points=20_000).iou > 0.9
    scans = manifest["capture"]["scans"]
    assert all(s["repairs"][0].startswith("removed a floor plane") for s in scans)
    assert all(0.6 < s["seen_fraction"] < 1.0 for s in scans)
    assert (captured / "gt_canonical.ply").read_bytes() == (clean / "gt_canonical.ply").read_bytes()


def test_capture_refuses_an_existing_output(captured_set) -> None:
    out, _ = captured_set
    with pytest.raises(InvalidInputError, match="exists"):
        capture_outfit(out / "tight", out / "tight-captured", CaptureConfig(samples=1000))
