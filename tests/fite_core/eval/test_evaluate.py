import numpy as np
import pytest

from fite_core.data.poisson import PoissonConfig
from fite_core.errors import CancelledError, InvalidInputError
from fite_core.eval.config import EvalConfig
from fite_core.eval.evaluate import evaluate_predictions
from fite_core.eval.inputs import TriangleMesh
from fite_core.progress import Progress
from tests.fite_core.eval.eval_fixtures import box, cloud, scaled, sphere

POINTS = EvalConfig(mode="points", num_samples=5000)
PROTOCOL = EvalConfig(mode="protocol", num_samples=5000, poisson=PoissonConfig(depth=6))
FRAMES = 2


def _gt() -> dict:
    return {
        "tight": [(m.vertices, m.faces) for m in (sphere(subdivisions=4), scaled(sphere(subdivisions=4), 1.1))],
        "dress": [(m.vertices, m.faces) for m in (box(), scaled(box(), 0.9))],
    }


def _pred(gt: dict, growth: float, n: int = 5000) -> dict:
    """Each GT frame sampled, scaled by ``growth`` (1: perfect)."""
    out = {}
    for outfit, frames in gt.items():
        out[outfit] = []
        for k, (v, f) in enumerate(frames):
            c = cloud(scaled(TriangleMesh(v, f), growth), n, seed=k)
            out[outfit].append((c.points, c.normals))
    return out


@pytest.fixture(scope="module")
def gt() -> dict:
    return _gt()


@pytest.mark.parametrize("config", [POINTS, PROTOCOL], ids=["points", "protocol"])
def test_a_better_method_scores_better(gt, config) -> None:
    pred = {"good": _pred(gt, 1.0), "bad": _pred(gt, 1.03)}
    events = []
    table = evaluate_predictions(pred, gt, config, progress=Progress(events.append))
    assert table.methods == ("good", "bad") and table.outfits == ("tight", "dress")
    for outfit in table.outfits:
        good, bad = table.cell("good", outfit), table.cell("bad", outfit)
        assert len(good.frames) == FRAMES and all(f.mode == config.mode for f in good.frames)
        assert good.chamfer < bad.chamfer / 3
        assert good.cosine > 0.95
    assert table.config == config.to_dict()
    assert events[-1].step == events[-1].total == 2 * 2 * FRAMES
    assert table.to_markdown().count("\n") == 2 + 2


def test_a_method_may_leave_out_an_outfit(gt) -> None:
    pred = {"only_tight": {"tight": _pred(gt, 1.0)["tight"]}}
    table = evaluate_predictions(pred, gt, POINTS)
    assert table.cell("only_tight", "dress") is None
    assert "n/a" in table.to_markdown()


def test_presets_by_name(gt) -> None:
    with pytest.raises(InvalidInputError, match="unknown evaluation preset"):
        evaluate_predictions(_pred(gt, 1.0), gt, "nope")


def test_cancellation(gt) -> None:
    with pytest.raises(CancelledError):
        evaluate_predictions({"m": _pred(gt, 1.0)}, gt, POINTS, progress=Progress(cancel_requested=lambda: True))


def _replace_frame(pred: dict, outfit: str, k: int, frame: object) -> dict:
    frames = list(pred[outfit])
    frames[k] = frame
    return {**pred, outfit: frames}


def _bad_cases(gt: dict) -> list[tuple[dict, dict, str]]:
    good = _pred(gt, 1.0, n=200)
    p, n = good["dress"][1]
    nan_points = p.copy()
    nan_points[3, 1] = np.nan
    return [
        (
            {"m": _replace_frame(good, "dress", 1, (np.zeros((0, 3)), np.zeros((0, 3))))},
            gt,
            r"pred\[m\]\[dress\] frame 1.*empty",
        ),
        ({"m": _replace_frame(good, "dress", 1, (nan_points, n))}, gt, r"frame 1.*NaN/Inf.*\(3, 1\)"),
        ({"m": _replace_frame(good, "dress", 1, (p, n[:-1]))}, gt, "one normal per point"),
        ({"m": _replace_frame(good, "dress", 1, p)}, gt, r"a pair \(points, normals\)"),
        ({"m": {**good, "dress": good["dress"][:1]}}, gt, r"pred\[m\]\[dress\] has 1 frames but gt\[dress\] has 2"),
        ({"m": {**good, "skirt": good["dress"]}}, gt, "no ground truth for outfit 'skirt'"),
        ({"m": {**good, "dress": []}}, gt, "has no frames"),
        ({"m": {}}, gt, "has no outfits"),
        ({}, gt, "no predictions"),
        ({"m": good}, {}, "no ground truth"),
        (
            {"m": good},
            {**gt, "dress": [gt["dress"][0], (gt["dress"][1][0], gt["dress"][1][1] + 10_000)]},
            "out of range",
        ),
        (
            {"m": good},
            {**gt, "tight": [gt["tight"][0], (gt["tight"][1][0] * np.nan, gt["tight"][1][1])]},
            r"gt\[tight\]",
        ),
    ]


BAD_CASES = _bad_cases(_gt())


@pytest.mark.parametrize(("pred", "truth", "match"), BAD_CASES, ids=[c[2][:30] for c in BAD_CASES])
def test_bad_input_raises_before_any_work(pred, truth, match, monkeypatch) -> None:

    def no_work(*args, **kwargs):
        raise AssertionError("a frame was scored before the inputs were checked")

    monkeypatch.setattr("fite_core.eval.evaluate.frame_metrics", no_work)
    with pytest.raises(InvalidInputError, match=match):
        evaluate_predictions(pred, truth, POINTS)
