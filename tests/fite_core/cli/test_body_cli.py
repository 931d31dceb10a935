import json

from typer.testing import CliRunner

from fite_core.cli.main import app

runner = CliRunner()


def test_body_info_default_json():
    result = runner.invoke(app, ["body", "info", "default", "--json"])
    assert result.exit_code == 0, result.output
    info = json.loads(result.stdout)
    assert info["joints"] == 24
    assert info["watertight"] is True
    assert 1.6 <= info["height_m"] <= 1.9
    assert 5000 <= info["vertices"] <= 15000


def test_body_info_bad_file_is_a_clean_error(tmp_path):
    bad = tmp_path / "body.npz"
    bad.write_bytes(b"not a zip")
    result = runner.invoke(app, ["body", "info", str(bad)])
    assert result.exit_code == 2
    assert "cannot read as npz" in result.stderr
    assert "Traceback" not in result.output
