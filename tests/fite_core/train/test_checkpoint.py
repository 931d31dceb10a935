"""Checkpoints hold tensors and plain data only and load with torch.load(weights_only=True)."""

from __future__ import annotations

import random
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from fite_core.errors import CancelledError, InvalidInputError
from fite_core.progress import Progress
from fite_core.train import (
    CHECKPOINT_FORMAT,
    LossOutput,
    TrainLoopConfig,
    checkpoint_step,
    load_checkpoint,
    run_training,
)
from fite_core.train.loop import check_plain, save_checkpoint


class ThreeRngs:
    """A step whose target is noised by torch, numpy and Python's RNGs (all three must resume)."""

    name = "three-rngs"

    def __init__(self) -> None:
        torch.manual_seed(0)
        np.random.seed(0)
        random.seed(0)
        self.model = torch.nn.Linear(3, 1, bias=False)
        self.modules = {"model": self.model}
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=0.05)
        self.calls = 0
        self.extra: dict[str, Any] = {}

    def compute_loss(self, step: int) -> LossOutput:
        self.calls += 1
        noise = torch.randn(1, 3) + torch.as_tensor(np.random.normal(size=(1, 3)), dtype=torch.float32)
        noise = noise + random.gauss(0.0, 1.0)
        target = torch.tensor([[1.0, -2.0, 0.5]]) + 0.1 * noise
        loss = ((self.model.weight - target) ** 2).sum()
        return LossOutput(loss, {"l2": float(loss.detach())})

    def extra_state(self) -> dict[str, Any]:
        return {"calls": self.calls, **self.extra}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        self.calls = state["calls"]


def _draws() -> tuple[float, float, float]:
    return float(torch.rand(1)), float(np.random.random()), random.random()


class Killed(BaseException):
    """Stands for the process dying mid-run (nothing is saved on the way out)."""


def test_resume_after_a_kill_restores_every_rng_and_equals_an_uninterrupted_run(tmp_path):
    full = ThreeRngs()
    run_training(full, TrainLoopConfig(max_steps=30))
    after_full = _draws()

    def kill_at_12(info) -> None:
        if info.step == 12:
            raise Killed

    with pytest.raises(Killed):
        run_training(
            ThreeRngs(),
            TrainLoopConfig(30, checkpoint_every=5),
            callbacks=[kill_at_12],
            checkpoint_path=tmp_path / "c.pt",
        )
    assert checkpoint_step(tmp_path / "c.pt") == 10  # the last periodic checkpoint before the kill
    torch.manual_seed(123), np.random.seed(123), random.seed(123)  # the new process starts elsewhere
    second = ThreeRngs()
    result = run_training(second, TrainLoopConfig(max_steps=30), resume_from=tmp_path / "c.pt")
    assert result.steps_done == 30 and second.calls == 30 and len(result.history) == 30
    assert torch.equal(second.model.weight, full.model.weight)
    assert _draws() == after_full


def test_checkpoint_is_plain_data_in_format_2(tmp_path):
    task = ThreeRngs()
    run_training(task, TrainLoopConfig(max_steps=3), checkpoint_path=tmp_path / "c.pt")
    raw = torch.load(tmp_path / "c.pt", weights_only=True)
    assert raw["format"] == CHECKPOINT_FORMAT == "fite-train-checkpoint/2"
    assert isinstance(raw["rng"]["numpy"]["keys"], torch.Tensor) and raw["rng"]["numpy"]["keys"].shape == (624,)
    assert isinstance(raw["rng"]["python"]["internal"], list) and len(raw["rng"]["python"]["internal"]) == 625
    assert load_checkpoint(tmp_path / "c.pt")["step"] == checkpoint_step(tmp_path / "c.pt") == 3


def test_checkpoint_step_of_a_periodic_checkpoint(tmp_path):
    task = ThreeRngs()
    progress = Progress(cancel_requested=lambda: task.calls >= 13)
    steps = []

    def remember(info) -> None:
        if (tmp_path / "c.pt").exists():
            steps.append(checkpoint_step(tmp_path / "c.pt"))

    with pytest.raises(CancelledError):
        run_training(task, TrainLoopConfig(max_steps=50, checkpoint_every=5), progress, [remember], tmp_path / "c.pt")
    assert sorted(set(steps)) == [5, 10]
    assert checkpoint_step(tmp_path / "c.pt") == 13  # the cancellation's own checkpoint


class _Marker:
    """Unpickling this would run ``Path.touch`` on the marker file (arbitrary code)."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self) -> tuple[Any, ...]:
        return (Path.touch, (self.path,))


def _valid_payload(tmp_path: Path) -> dict[str, Any]:
    run_training(ThreeRngs(), TrainLoopConfig(max_steps=2), checkpoint_path=tmp_path / "ok.pt")
    return torch.load(tmp_path / "ok.pt", weights_only=True)


def test_a_checkpoint_with_a_pickled_object_is_refused(tmp_path):
    payload = _valid_payload(tmp_path)
    marker = tmp_path / "code-ran"
    payload["extra"]["evil"] = _Marker(marker)
    torch.save(payload, tmp_path / "evil.pt")
    with pytest.raises(
        InvalidInputError, match=r"holds pickled objects other than tensors and plain data \(getattr\)"
    ) as info:
        load_checkpoint(tmp_path / "evil.pt")
    assert not marker.exists(), "the pickled code must never run"
    assert "weights_only=False" not in str(info.value)
    with pytest.raises(InvalidInputError, match="pickled objects"):
        checkpoint_step(tmp_path / "evil.pt")
    with pytest.raises(InvalidInputError, match="pickled objects"):
        run_training(ThreeRngs(), TrainLoopConfig(max_steps=5), resume_from=tmp_path / "evil.pt")
    assert not marker.exists()


def test_a_checkpoint_with_a_numpy_array_is_refused(tmp_path):
    payload = _valid_payload(tmp_path)
    payload["meta"]["array"] = np.zeros(3)
    torch.save(payload, tmp_path / "np.pt")
    with pytest.raises(InvalidInputError, match=r"pickled objects .*numpy"):
        load_checkpoint(tmp_path / "np.pt")


def test_a_version_1_checkpoint_says_retrain(tmp_path):
    payload = _valid_payload(tmp_path)
    payload["format"] = "fite-train-checkpoint/1"
    payload["rng"] = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    torch.save(payload, tmp_path / "v1.pt")  # what version 1 wrote (the numpy state pickled)
    with pytest.raises(InvalidInputError, match="written by an older version; retrain"):
        load_checkpoint(tmp_path / "v1.pt")
    payload["rng"] = {}
    torch.save(payload, tmp_path / "v1-plain.pt")  # even one that would load
    with pytest.raises(InvalidInputError, match="written by an older version; retrain"):
        checkpoint_step(tmp_path / "v1-plain.pt")


def test_files_that_are_not_checkpoints(tmp_path):
    with pytest.raises(InvalidInputError, match="does not exist"):
        load_checkpoint(tmp_path / "none.pt")
    (tmp_path / "garbage.pt").write_bytes(b"not a checkpoint at all")
    with pytest.raises(InvalidInputError, match="not a training checkpoint"):
        load_checkpoint(tmp_path / "garbage.pt")
    torch.save({"weights": torch.zeros(3)}, tmp_path / "other.pt")
    with pytest.raises(InvalidInputError, match="not a training checkpoint"):
        checkpoint_step(tmp_path / "other.pt")
    payload = _valid_payload(tmp_path)
    del payload["rng"]
    torch.save(payload, tmp_path / "partial.pt")
    with pytest.raises(InvalidInputError, match=r"checkpoint lacks \['rng'\]"):
        load_checkpoint(tmp_path / "partial.pt")


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ({"seeds": np.arange(3)}, r"checkpoint\['extra'\]\['seeds'\] is a numpy.ndarray"),
        ({"score": np.float64(0.5)}, r"\['score'\] is a numpy.float64"),
        ({"path": Path("x")}, r"\['path'\] is a pathlib"),
        ({"nested": [1, {"k": object()}]}, r"\['nested'\]\[1\]\['k'\] is a builtins.object"),
    ],
)
def test_extra_state_that_would_not_load_back_is_an_error_when_saving(tmp_path, extra, message):
    task = ThreeRngs()
    task.extra = extra
    with pytest.raises(TypeError, match=message):
        run_training(task, TrainLoopConfig(max_steps=4, checkpoint_every=2), checkpoint_path=tmp_path / "c.pt")
    assert not (tmp_path / "c.pt").exists()
    assert not list(tmp_path.glob(".*tmp*"))


def test_plain_data_passes_the_check(tmp_path):
    value = {
        "a": [1, 2.0, "x", None, True, b"raw", (3, 4)],
        "t": torch.zeros(2),
        "sd": torch.nn.BatchNorm1d(2).state_dict(),
        "opt": torch.optim.Adam(torch.nn.Linear(2, 2).parameters()).state_dict(),
        1: {"size": torch.Size([2]), "dtype": torch.float32},
    }
    check_plain(value)
    task = ThreeRngs()
    task.extra = {"plain": value}
    save_checkpoint(tmp_path / "c.pt", task, 0, [], {})
    assert load_checkpoint(tmp_path / "c.pt")["extra"]["plain"]["a"][6] == (3, 4)
