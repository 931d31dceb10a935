"""The one training loop of the project (used by stage one and stage two)."""

from fite_core.train.loop import (
    Callback,
    LossOutput,
    PeriodicStop,
    StepInfo,
    TrainLoopConfig,
    TrainResult,
    TrainTask,
    load_checkpoint,
    run_training,
)

__all__ = [
    "Callback",
    "LossOutput",
    "PeriodicStop",
    "StepInfo",
    "TrainLoopConfig",
    "TrainResult",
    "TrainTask",
    "load_checkpoint",
    "run_training",
]
