"""`--betas` on the commands that make the body's rest shape (fite skinning, fite template)."""

from typer.testing import CliRunner

from fite_core.body import load_body
from fite_core.cli.main import app

runner = CliRunner()


def test_skinning_of_a_shaped_default_body(tmp_path):
    out = tmp_path / "field.npz"
    res = runner.invoke(app, ["skinning", "default", str(out), "--res", "16", "--betas", "1.5,0,-1", "--no-progress"])
    assert res.exit_code == 0, res.output
    shaped = load_body("default").shaped([1.5, 0.0, -1.0])
    assert shaped.fingerprint() in res.output and "anny-default-shaped" in res.output


def test_bad_betas_exit_2_with_what_is_accepted(tmp_path):
    for betas, says in (("3", "beta 0 is 3, outside"), ("a,b", "not a list of numbers")):
        res = runner.invoke(app, ["skinning", "default", str(tmp_path / "f.npz"), "--res", "16", "--betas", betas])
        assert res.exit_code == 2 and says in res.output and "Traceback" not in res.output
        assert not (tmp_path / "f.npz").exists()
    res = runner.invoke(
        app, ["template", str(tmp_path), "--out", str(tmp_path / "t.npz"), "--skinning", "x.npz", "--betas", "0,9"]
    )
    assert res.exit_code == 2 and "beta 1 is 9, outside" in res.output
