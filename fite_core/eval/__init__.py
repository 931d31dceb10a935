"""Evaluation (paper 4.1): the paper's protocol, a fast point-based variant and Table-1-style tables.

- :mod:`fite_core.eval.config`: :class:`EvalConfig` (presets ``paper``, ``fast``, ``points``); the
  screened Poisson meshing it uses lives in :mod:`fite_core.data.poisson` (scan intake meshes point
  scans with it too).
- :mod:`fite_core.eval.distance`: exact point-to-surface distances and nearest neighbours.
- :mod:`fite_core.eval.metrics`: Chamfer-L2 and cosine similarity of one frame.
- :mod:`fite_core.eval.table`: :class:`EvalTable`, markdown and JSON.
- :mod:`fite_core.eval.evaluate`: :func:`evaluate_predictions`, the whole protocol.
"""

from fite_core.eval.config import EVAL_PRESETS, EvalConfig
from fite_core.eval.evaluate import evaluate_predictions
from fite_core.eval.metrics import (
    CHAMFER_TABLE_SCALE,
    FrameMetrics,
    chamfer_l2,
    cosine_similarity,
    frame_metrics,
    mesh_metrics,
    point_metrics,
    protocol_metrics,
)
from fite_core.eval.table import CellResult, EvalTable

__all__ = [
    "CHAMFER_TABLE_SCALE",
    "EVAL_PRESETS",
    "CellResult",
    "EvalConfig",
    "EvalTable",
    "FrameMetrics",
    "chamfer_l2",
    "cosine_similarity",
    "evaluate_predictions",
    "frame_metrics",
    "mesh_metrics",
    "point_metrics",
    "protocol_metrics",
]
