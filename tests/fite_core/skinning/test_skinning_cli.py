"""``fite skinning``: writes a loadable field, prints the figures, refuses bad input cleanly."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from fite_core.cli.main import app
from fite_core.skinning import load_skinning_field
from tests.fite_core.skinning.skinning_fixtures import make_body

runner = CliRunner()


def test_skinning_cli_json(tmp_path):
    body_path = make_body().save(tmp_path / "body.npz")
    out = tmp_path / "skin.npz"
    result = runner.invoke(app, ["skinning", str(body_path), str(out), "--res", "16", "--float16", "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["resolution"] == 16 and summary["float16"] is True
    fig = summary["figures"]
    assert fig["max_sum_error"] <= 1e-3  # float16 grid on disk, renormalised on load
    assert 0.0 <= fig["min_weight"] and fig["max_weight"] <= 1.0
    assert set(fig["offset_l1_mean"]) == {"2cm", "5cm"}
    field = load_skinning_field(out)
    assert field.resolution == 16 and field.body_fingerprint == summary["body_fingerprint"]


def test_skinning_cli_refuses_small_resolution(tmp_path):
    body_path = make_body().save(tmp_path / "body.npz")
    result = runner.invoke(app, ["skinning", str(body_path), str(tmp_path / "s.npz"), "--res", "8", "--no-progress"])
    assert result.exit_code == 2
    assert "below the minimum 16" in result.stderr and "GiB" in result.stderr
    assert "Traceback" not in result.output
    assert not (tmp_path / "s.npz").exists()
