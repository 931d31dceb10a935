"""The one training loop of the project (used by stage one and stage two)."""

from fite_core.train.loop import (
    CHECKPOINT_FORMAT,
    Callback,
    LossOutput,
    PeriodicStop,
    StepInfo,
    TrainLoopConfig,
    TrainResult,
    TrainTask,
    checkpoint_step,
    count_parameters,
    load_checkpoint,
    run_training,
)

__all__ = [
    "CHECKPOINT_FORMAT",
    "Callback",
    "LossOutput",
    "PeriodicStop",
    "StepInfo",
    "TrainLoopConfig",
    "TrainResult",
    "TrainTask",
    "checkpoint_step",
    "count_parameters",
    "load_checkpoint",
    "run_training",
]
