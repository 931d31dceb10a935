from typing import Any

import pytest
import torch

from fite_core.errors import CancelledError, IncompatibleArtefactError
from fite_core.progress import Progress
from fite_core.train import LossOutput, PeriodicStop, TrainLoopConfig, load_checkpoint, run_training


class Quadratic:
    """Fit w to a target by gradient descent, with a noisy step to exercise the RNG state."""

    name = "quadratic"

    def __init__(self, noise: float = 0.0) -> None:
        torch.manual_seed(0)
        self.model = torch.nn.Linear(3, 1, bias=False)
        self.modules = {"model": self.model}
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=0.05)
        self.noise = noise
        self.calls = 0

    def compute_loss(self, step: int) -> LossOutput:
        self.calls += 1
        target = torch.tensor([[1.0, -2.0, 0.5]]) + self.noise * torch.randn(1, 3)
        loss = ((self.model.weight - target) ** 2).sum()
        return LossOutput(loss, {"l2": float(loss.detach())})

    def extra_state(self) -> dict[str, Any]:
        return {"calls": self.calls}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        self.calls = state["calls"]


def test_loss_decreases_and_progress_is_reported():
    events = []
    task = Quadratic()
    result = run_training(task, TrainLoopConfig(max_steps=200, grad_clip_norm=1.0), Progress(events.append))
    assert result.steps_done == 200 and not result.stopped_early
    assert result.history[-1]["loss"] < 0.05 * result.history[0]["loss"]
    assert events[-1].step == 200 and events[-1].total == 200 and events[-1].loss is not None
    assert events[-1].fraction == 1.0


def test_resume_equals_uninterrupted_run(tmp_path):
    full = Quadratic(noise=0.1)
    run_training(full, TrainLoopConfig(max_steps=40))
    first = Quadratic(noise=0.1)
    run_training(first, TrainLoopConfig(max_steps=25), checkpoint_path=tmp_path / "c.pt")
    second = Quadratic(noise=0.1)
    result = run_training(second, TrainLoopConfig(max_steps=40), resume_from=tmp_path / "c.pt")
    assert result.steps_done == 40 and second.calls == 40
    assert torch.allclose(second.model.weight, full.model.weight)


def test_cancellation_checkpoints_and_raises(tmp_path):
    task = Quadratic()
    progress = Progress(cancel_requested=lambda: task.calls >= 7)
    with pytest.raises(CancelledError):
        run_training(task, TrainLoopConfig(max_steps=100), progress, checkpoint_path=tmp_path / "c.pt")
    assert load_checkpoint(tmp_path / "c.pt")["step"] == 7
    assert not list(tmp_path.glob(".*tmp*")), "no temporary files left behind"


def test_periodic_stop_and_wrong_checkpoint(tmp_path):
    task = Quadratic()
    stop = PeriodicStop(every=10, check=lambda step: step >= 30)
    result = run_training(task, TrainLoopConfig(max_steps=100), callbacks=[stop], checkpoint_path=tmp_path / "c.pt")
    assert result.stopped_early and result.steps_done == 30
    other = Quadratic()
    other.name = "other"
    with pytest.raises(IncompatibleArtefactError, match="checkpoint is of task 'quadratic'"):
        run_training(other, TrainLoopConfig(max_steps=100), resume_from=tmp_path / "c.pt")


def test_non_finite_loss_is_an_error():
    task = Quadratic()
    task.compute_loss = lambda step: LossOutput(torch.tensor(float("nan"), requires_grad=True))
    with pytest.raises(FloatingPointError, match="loss is nan at step 0"):
        run_training(task, TrainLoopConfig(max_steps=3))
