# ruff: noqa: F811 (pytest fixtures imported from avatar_stage2_fixtures)
"""`fite eval` on a tiny avatar (STAND-IN templates, `fite synth` test preset, fast preset, 1 frame)."""

import json

import pytest
from typer.testing import CliRunner

from fite_core.avatar.train import train_avatar
from fite_core.cli.main import app
from tests.fite_core.avatar.avatar_fixtures import single_thread
from tests.fite_core.avatar.avatar_stage2_fixtures import TINY_TRAIN, stage2_data, with_steps  # noqa: F401

runner = CliRunner()
TRAIN_STEPS = 2


def _text(res) -> str:
    """The output with rich's line wrapping undone."""
    return " ".join(res.output.split())


@pytest.fixture(scope="module")
def tiny_avatar(stage2_data, tmp_path_factory):
    root = tmp_path_factory.mktemp("eval_cli")
    with single_thread():
        result = train_avatar(
            stage2_data.scans, stage2_data.templates, with_steps(TINY_TRAIN, TRAIN_STEPS), stage2_data.body
        )
    return root, result.avatar.save(root / "avatar.pt")


def test_eval_writes_table(tiny_avatar, stage2_data):
    root, avatar = tiny_avatar
    tight = stage2_data.dirs[0]
    prefix = root / "out" / "table"
    args = ["eval", str(avatar), str(tight), "--methods", "fite,lbs", "--preset", "fast", "--max-frames", "1"]
    with single_thread():
        res = runner.invoke(app, [*args, "--out", str(prefix), "--no-progress"])
    assert res.exit_code == 0, res.output
    md, js = prefix.with_suffix(".md"), prefix.with_suffix(".json")
    assert md.is_file() and js.is_file()
    lines = [line for line in md.read_text().splitlines() if line.startswith("|")]  # a floor note may follow
    assert lines[0].split("|")[1:-1] == [" Method ", " tight ", " Training budget "]
    rows = {line.split("|")[1].strip(): line.split("|")[2].strip() for line in lines[2:]}
    budgets = {line.split("|")[1].strip(): line.split("|")[3].strip() for line in lines[2:]}
    assert list(rows) == ["fite", "lbs"]
    assert all(cell != "n/a" for cell in rows.values())
    assert budgets["fite"].startswith(f"{TRAIN_STEPS} steps x batch 2") and ", corrector" in budgets["fite"]
    assert "600 points per outfit" in budgets["fite"] and "residual 0.01 m/unit" in budgets["fite"]
    assert budgets["lbs"] == "no stage-two training: fite's templates posed by LBS"
    assert md.read_text() in res.stdout
    data = json.loads(js.read_text())
    assert data["methods"] == ["fite", "lbs"] and data["outfits"] == ["tight"]
    for method in ("fite", "lbs"):
        cell = data["results"][method]["tight"]
        assert cell["num_frames"] == 1 and cell["chamfer"] > 0 and 0 <= cell["cosine"] <= 1
    assert data["config"]["mode"] == "protocol"
    assert data["budgets"] == budgets


def test_eval_bad_inputs_write_nothing(tiny_avatar, stage2_data, tmp_path):
    _, avatar = tiny_avatar
    prefix = tmp_path / "bad" / "table"
    coat = tmp_path / "coat"
    (coat / "test").mkdir(parents=True)
    res = runner.invoke(app, ["eval", str(avatar), str(coat), "--out", str(prefix), "--preset", "fast"])
    assert res.exit_code == 2
    assert "no outfit 'coat'" in _text(res) and "tight, skirt" in _text(res)
    tight = str(stage2_data.dirs[0])
    res = runner.invoke(app, ["eval", str(avatar), tight, "--methods", "pop", "--out", str(prefix)])
    assert res.exit_code == 2 and "needs --pop-baseline" in _text(res)
    res = runner.invoke(app, ["eval", str(avatar), tight, "--methods", "fite,coat", "--out", str(prefix)])
    assert res.exit_code == 2 and "unknown methods ['coat']" in _text(res) and "fite, lbs, pop, body" in _text(res)
    assert not (tmp_path / "bad").exists()


def test_evaluate_avatar_pop_method(tiny_avatar, stage2_data, tmp_path):
    """The library path and the CLI of `pop` (a pop avatar trained 1 step) and their checks."""
    from fite_core.avatar.artefact import load_avatar
    from fite_core.errors import InvalidInputError
    from fite_core.eval.baselines import train_pop_baseline
    from fite_core.eval.run import evaluate_avatar, load_test_set

    d = stage2_data
    model = load_avatar(tiny_avatar[1])
    with single_thread():
        pop = train_pop_baseline(d.scans, with_steps(TINY_TRAIN, 1), d.body, 600).avatar
    tests = [load_test_set(x, max_frames=1) for x in d.dirs]
    with single_thread():
        table = evaluate_avatar(model, tests, ("lbs", "pop"), pop_avatar=pop, config="points")
    assert table.methods == ("lbs", "pop") and table.outfits == ("tight", "skirt")
    assert table.cell("pop", "skirt") is not None
    assert table.budgets is not None and "no corrector" in table.budgets["pop"]
    assert "residual 0.02 m/unit" in table.budgets["pop"]
    with pytest.raises(InvalidInputError, match="needs the pop-baseline avatar"):
        evaluate_avatar(model, tests, ("pop",))
    with pytest.raises(InvalidInputError, match="not trained as the pop baseline"):
        evaluate_avatar(model, tests, ("pop",), pop_avatar=model)
    with pytest.raises(InvalidInputError, match="unknown methods"):
        evaluate_avatar(model, tests, ("fite", "coat"))
    with pytest.raises(InvalidInputError, match="'body' needs the body model"):
        evaluate_avatar(model, tests, ("fite", "body"))
    prefix = tmp_path / "t"
    args = ["eval", str(tiny_avatar[1]), str(d.dirs[0]), "--pop-baseline", str(pop.save(tmp_path / "pop.pt"))]
    with single_thread():
        res = runner.invoke(
            app, [*args, "--preset", "points", "--max-frames", "1", "--out", str(prefix), "--no-progress"]
        )
    assert res.exit_code == 0, res.output
    lines = prefix.with_suffix(".md").read_text().splitlines()
    rows = [line.split("|")[1].strip() for line in lines[2:6]]
    assert rows == ["fite", "lbs", "pop", "body"]  # with --pop-baseline: pop and its floor
    assert json.loads(prefix.with_suffix(".json").read_text())["floors"] == {"fite": "lbs", "pop": "body"}
    with pytest.raises(InvalidInputError, match="max_frames"):
        load_test_set(stage2_data.dirs[0], max_frames=0)


def test_body_floor_is_pop_before_training(stage2_data):
    """`body` is pop's starting point: the body's points posed by LBS, the same from the pop avatar's
    own points and from the body model; pop trained 0 steps (zero-initialised residuals) scores the same."""
    from fite_core.eval.baselines import train_pop_baseline
    from fite_core.eval.run import evaluate_avatar, load_test_set

    d = stage2_data
    with single_thread():
        pop = train_pop_baseline(d.scans, with_steps(TINY_TRAIN, 0), d.body, 600).avatar
        tests = [load_test_set(d.dirs[1], max_frames=1)]
        with_pop = evaluate_avatar(pop, tests, ("fite", "body"), pop_avatar=pop, config="points")
        from_body = evaluate_avatar(pop, tests, ("lbs", "body"), body=d.body, config="points")
    untrained, floor = with_pop.cell("fite", "skirt"), with_pop.cell("body", "skirt")
    assert untrained is not None and floor is not None and from_body.cell("body", "skirt") is not None
    assert floor.chamfer == pytest.approx(untrained.chamfer, rel=1e-6)
    assert from_body.cell("body", "skirt").chamfer == pytest.approx(floor.chamfer, rel=1e-6)
    assert with_pop.budgets["body"].startswith("no training: the minimal body")
