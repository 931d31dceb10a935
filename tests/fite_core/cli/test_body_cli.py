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


def test_body_info_reports_the_shape_space():
    result = runner.invoke(app, ["body", "info", "default", "--json"])
    assert result.exit_code == 0, result.output
    space = json.loads(result.stdout)["shape_space"]
    assert space["components"] == 10 and space["beta_limit"] == 2.0 and space["samples"] == 400
    assert 0.99 < space["variance_explained"] <= 1.0
    comps = space["per_component"]
    assert [c["index"] for c in comps] == list(range(10))
    assert all(c["watertight"] == [True, True] for c in comps)
    short, tall = comps[0]["height_m"]
    assert tall - short > 0.3  # beta 0 is height: -2 short, +2 tall
    assert comps[0]["phenotype"]["height"][1] > comps[0]["phenotype"]["height"][0]
    text = runner.invoke(app, ["body", "info", "default"])
    assert text.exit_code == 0 and "10 components, betas in ±2" in text.output


def test_body_info_of_a_body_without_a_shape_space(tmp_path):
    import dataclasses

    from fite_core.body import load_body

    plain = dataclasses.replace(load_body(), shape_dirs=None, joint_regressor=None, shape_space=None, _cache={})
    path = plain.save(tmp_path / "plain.npz")
    result = runner.invoke(app, ["body", "info", str(path), "--json"])
    assert result.exit_code == 0, result.output
    info = json.loads(result.stdout)
    assert info["shape_space"] is None and info["shape_blendshapes"] == 0
