# ruff: noqa: F811 (pytest fixtures imported from avatar_stage2_fixtures)
"""Convergence curves of stage two (fite_core.eval.convergence, `fite avatar train --curve`, `fite plot-curves`)."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from fite_core.avatar.train import train_avatar
from fite_core.cli.main import app
from fite_core.errors import InvalidInputError
from fite_core.eval.convergence import ConvergenceCurve, ConvergenceMonitor, CurvePoint, load_curve, plot_curves
from fite_core.eval.run import evaluate_avatar, load_test_set
from tests.fite_core.avatar.avatar_fixtures import single_thread
from tests.fite_core.avatar.avatar_stage2_fixtures import TINY_TRAIN, stage2_data, with_steps  # noqa: F401

STEPS = 4
EVERY = 2


def test_the_curve_scores_the_run_from_its_floor_to_its_end(stage2_data):
    d = stage2_data
    tests = [load_test_set(x, max_frames=1) for x in d.dirs]
    monitor = ConvergenceMonitor(tests, "fite", every=EVERY, frames=1)
    cfg = with_steps(TINY_TRAIN, STEPS)
    with single_thread():
        watched = train_avatar(d.scans, d.templates, cfg, d.body, monitors=[monitor])
        plain = train_avatar(d.scans, d.templates, cfg, d.body)
        start = evaluate_avatar(watched.avatar, tests, ["lbs"], config="points")
        end = evaluate_avatar(watched.avatar, tests, ["fite"], config="points")
    curve = monitor.curve
    assert [p.step for p in curve.points] == [0, 2, 4] and curve.total_steps == STEPS
    assert watched.train.final_loss == plain.train.final_loss  # scoring leaves the training untouched
    for o in ("tight", "skirt"):
        # zero-initialised residual and corrector outputs: step 0 is the template posed by LBS, fite's floor
        assert curve.points[0].chamfer[o] == pytest.approx(start.cell("lbs", o).chamfer_scaled, rel=1e-5)
        assert curve.points[-1].chamfer[o] == pytest.approx(end.cell("fite", o).chamfer_scaled, rel=1e-5)


def test_verdict_json_and_plot(tmp_path):
    flat = ConvergenceCurve("fite", [CurvePoint(s, {"tight": 1.0 + 1.0 / (1 + s)}) for s in range(0, 1001, 100)])
    flat.total_steps = 1000
    falling = ConvergenceCurve("pop", [CurvePoint(s, {"tight": 10.0 - 0.008 * s}) for s in range(0, 1001, 100)])
    falling.total_steps = 1000
    assert flat.converged().converged and flat.converged().window_start == 800
    v = falling.converged()
    assert not v.converged and v.change == pytest.approx((2.0 - 3.6) / 3.6) and "not converged" in v.describe()
    path = flat.write_json(tmp_path / "fite.json")
    back = load_curve(path)
    assert back.points == flat.points and back.method == "fite" and back.total_steps == 1000
    png = plot_curves([back, falling], tmp_path / "curves.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000
    (tmp_path / "bad.json").write_text(json.dumps({"format": "x"}))
    with pytest.raises(InvalidInputError, match="not a convergence curve"):
        load_curve(tmp_path / "bad.json")
    with pytest.raises(InvalidInputError, match="positive integer"):
        ConvergenceMonitor([], every=0)


def test_cli_writes_the_curve_and_plots_it(stage2_data, tmp_path):
    d = stage2_data
    runner = CliRunner()
    args = ["avatar", "train", str(d.dirs[0]), "--out", str(tmp_path / "a.pt"), "--baseline", "pop", "--points", "300"]
    args += ["--preset", "tiny", "--steps", "2", "--curve", str(tmp_path / "pop.json"), "--curve-every", "1"]
    with single_thread():
        res = runner.invoke(app, [*args, "--curve-frames", "1", "--no-progress", "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["curve"] == str(tmp_path / "pop.json") and "converged" in summary["converged"]
    curve = load_curve(tmp_path / "pop.json")
    assert curve.method == "pop" and [p.step for p in curve.points] == [0, 1, 2]
    res = runner.invoke(app, ["plot-curves", str(tmp_path / "pop.json"), "--out", str(tmp_path / "c.png")])
    assert res.exit_code == 0, res.output
    assert res.stdout.startswith("pop: ") and (tmp_path / "c.png").is_file()
    res = runner.invoke(app, ["plot-curves", str(tmp_path / "missing.json"), "--out", str(tmp_path / "d.png")])
    assert res.exit_code == 2 and not (tmp_path / "d.png").exists()
