"""The diffused skinning field: a grid of per-joint weights over a cube, queried trilinearly.

:meth:`SkinningField.query` is w(p) for canonical points p: the function stage one (the Broyden
correspondence search and the occupancy training) and stage two (the template points' weights
and local transforms) use. It is batched torch, differentiable in the points, and runs on the
points' device and dtype.

File format (npz, written atomically): ``weights`` (J x R x R x R, float16 or float32; axes
joint, x, y, z), ``centre`` (3), ``side`` (), ``resolution`` (), ``canonical_pose`` (72),
``body_fingerprint``, ``joint_names``, ``config`` (JSON), ``solve_info`` (JSON), ``kind`` and
``format_version``.

Dimension legend: J joints, R resolution, N points, "..." any batch shape.
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from jaxtyping import Float
from torch import Tensor

from fite_core.atomic import save_npz_atomic
from fite_core.body.model import BodyModel
from fite_core.errors import IncompatibleArtefactError, InvalidInputError, ShapeError
from fite_core.skinning.config import SkinningConfig
from fite_core.skinning.grid import GridCube

ARTEFACT_KIND = "fite.skinning_field"
FORMAT_VERSION = 1
_REQUIRED = ("kind", "format_version", "weights", "centre", "side", "resolution", "canonical_pose", "body_fingerprint")
_ACCEPTED = "an npz written by SkinningField.save (fite skinning)"
_STORAGE_DTYPES = (np.float16, np.float32)
_LOAD_WEIGHT_SLACK = 1e-3
_CORNER_BITS = [[(c >> 2) & 1, (c >> 1) & 1, c & 1] for c in range(8)]


@dataclass(eq=False)
class SkinningField:
    """Per-joint skinning weights on a cube's cell-centred grid (see :mod:`fite_core.skinning.grid`).

    Attributes:
        weights: J x R x R x R weights (axes joint, x, y, z), float32 or float16, in [0, 1],
            summing to one over joints at every node.
        cube: the grid cube (centre, side, resolution).
        body_fingerprint: :meth:`BodyModel.fingerprint` of the body it was solved for.
        canonical_pose: the 72-value pose the body was posed in.
        config: the configuration of the solve.
        joint_names: joint names, one per weight channel.
        solve_info: figures of the solve (seconds, iterations, residual, ...).
    """

    weights: np.ndarray
    cube: GridCube
    body_fingerprint: str
    canonical_pose: np.ndarray
    config: SkinningConfig
    joint_names: tuple[str, ...] = ()
    solve_info: dict[str, Any] = field(default_factory=dict)
    _cache: dict[Any, Any] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        w = self.weights
        r = self.cube.resolution
        if w.ndim != 4 or w.shape[1:] != (r, r, r):
            raise ShapeError(f"skinning weights have shape {w.shape}", f"J x {r} x {r} x {r}")
        if w.dtype not in _STORAGE_DTYPES:
            raise InvalidInputError(f"skinning weights have dtype {w.dtype}", "float16 or float32")
        pose = np.asarray(self.canonical_pose)
        if pose.shape != (3 * w.shape[0],):
            raise ShapeError(f"canonical pose has shape {pose.shape}", f"({3 * w.shape[0]},)")
        if self.joint_names and len(self.joint_names) != w.shape[0]:
            raise InvalidInputError(f"{len(self.joint_names)} joint names for {w.shape[0]} joints", "one per joint")

    # ------------------------------------------------------------------ properties
    @property
    def num_joints(self) -> int:
        return int(self.weights.shape[0])

    @property
    def resolution(self) -> int:
        return self.cube.resolution

    def fingerprint(self) -> str:
        """A stable hash of the grid values, the cube, the body and the pose (16 hex digits)."""
        if "fingerprint" not in self._cache:
            h = hashlib.blake2b(digest_size=8)
            h.update(np.ascontiguousarray(self.weights).tobytes())
            h.update(np.asarray([*self.cube.centre, self.cube.side, self.cube.resolution], dtype=np.float64).tobytes())
            h.update(self.body_fingerprint.encode())
            h.update(np.asarray(self.canonical_pose, dtype=np.float32).tobytes())
            self._cache["fingerprint"] = h.hexdigest()
        return self._cache["fingerprint"]

    def check_body(self, body: BodyModel) -> None:
        """Raise :class:`IncompatibleArtefactError` unless this field was solved for ``body``."""
        if body.fingerprint() != self.body_fingerprint:
            raise IncompatibleArtefactError(
                f"the skinning field was computed for body {self.body_fingerprint}, not for body "
                f"{body.name!r} ({body.fingerprint()})",
                "the skinning field of this body (recompute it with `fite skinning`)",
            )

    # ------------------------------------------------------------------ query
    def _table(self, device: torch.device, dtype: torch.dtype) -> Tensor:
        """The grid as a channel-last (R³ x J) table on ``device`` (cached): a corner's joints are one row."""
        key = ("table", str(device), dtype)
        if key not in self._cache:
            rows = np.moveaxis(self.weights, 0, -1).reshape(-1, self.num_joints)
            self._cache[key] = torch.from_numpy(np.ascontiguousarray(rows)).to(device=device, dtype=dtype)
        return self._cache[key]

    def query(self, points: Float[Tensor, "... 3"]) -> Float[Tensor, "... J"]:
        """Trilinear weights at canonical ``points`` (border value outside the cube).

        Differentiable in the points (piecewise linear; zero gradient across a cube face outside
        the cube), any batch shape, computed on the points' device and in their floating dtype.
        """
        if points.shape[-1:] != (3,):
            raise ShapeError(f"points have shape {tuple(points.shape)}", "... x 3")
        if not points.is_floating_point():
            raise InvalidInputError(f"points have dtype {points.dtype}", "a floating-point tensor")
        r = self.resolution
        batch = points.shape[:-1]
        p = points.reshape(-1, 3)
        corner = torch.as_tensor(self.cube.corner, dtype=p.dtype, device=p.device)
        u = ((p - corner) / self.cube.spacing - 0.5).clamp(0.0, r - 1)
        base = u.detach().floor().clamp(max=r - 2).long()
        t = u - base.to(u.dtype)
        bits = torch.as_tensor(_CORNER_BITS, device=p.device)
        offsets = (bits[:, 0] * r + bits[:, 1]) * r + bits[:, 2]
        ids = ((base[:, 0] * r + base[:, 1]) * r + base[:, 2])[:, None] + offsets[None, :]  # N x 8
        on = bits.to(p.dtype)[None]
        corner_w = (on * t[:, None, :] + (1.0 - on) * (1.0 - t[:, None, :])).prod(-1)  # N x 8
        rows = self._table(p.device, p.dtype).index_select(0, ids.reshape(-1)).reshape(-1, 8, self.num_joints)
        out = torch.bmm(corner_w[:, None, :], rows)[:, 0]
        return out.reshape(*batch, self.num_joints)

    def query_numpy(self, points: Float[np.ndarray, "N 3"]) -> Float[np.ndarray, "N J"]:
        """:meth:`query` for numpy points (float64 in, float64 out)."""
        with torch.no_grad():
            return self.query(torch.as_tensor(np.asarray(points, dtype=np.float64))).numpy()

    # ------------------------------------------------------------------ files
    def save(self, path: str | Path, float16: bool = False) -> Path:
        """Write the field as a compressed npz (atomically); ``float16`` halves the grid's size."""
        weights = self.weights.astype(np.float16 if float16 else np.float32, copy=False)
        return save_npz_atomic(
            path,
            compressed=True,
            kind=np.array(ARTEFACT_KIND),
            format_version=np.array(FORMAT_VERSION),
            weights=weights,
            centre=self.cube.centre.astype(np.float64),
            side=np.array(self.cube.side, dtype=np.float64),
            resolution=np.array(self.cube.resolution, dtype=np.int64),
            canonical_pose=np.asarray(self.canonical_pose, dtype=np.float32),
            body_fingerprint=np.array(self.body_fingerprint),
            joint_names=np.array(list(self.joint_names) or [""] * self.num_joints),
            config=np.array(json.dumps(self.config.to_dict())),
            solve_info=np.array(json.dumps(self.solve_info)),
        )


def _scalar(data: dict[str, np.ndarray], key: str, source: str) -> Any:
    arr = data[key]
    if arr.shape != ():
        raise InvalidInputError(f"key {key!r} has shape {arr.shape}", "a scalar", source=source)
    return arr.item()


def load_skinning_field(path: str | Path) -> SkinningField:
    """Read a field written by :meth:`SkinningField.save`, validating every key.

    A float16 grid is widened to float32 and renormalised so the weights sum to one again.
    """
    path = Path(path)
    src = str(path)
    if not path.is_file():
        raise InvalidInputError(f"skinning field file {src!r} does not exist", _ACCEPTED)
    try:
        with np.load(path, allow_pickle=False) as npz:
            data = {k: npz[k] for k in npz.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as err:
        raise InvalidInputError(f"cannot read as npz ({err})", _ACCEPTED, source=src) from None
    missing = [k for k in _REQUIRED if k not in data]
    if missing:
        raise InvalidInputError(f"missing keys {missing}", f"{_ACCEPTED} (keys {list(_REQUIRED)})", source=src)
    if str(_scalar(data, "kind", src)) != ARTEFACT_KIND:
        raise InvalidInputError(f"kind is {str(data['kind'])!r}", f"kind {ARTEFACT_KIND!r}", source=src)
    version = int(_scalar(data, "format_version", src))
    if version != FORMAT_VERSION:
        raise InvalidInputError(f"format version {version}", f"version {FORMAT_VERSION}", source=src)
    weights = data["weights"]
    resolution = int(_scalar(data, "resolution", src))
    if weights.dtype not in _STORAGE_DTYPES:
        raise InvalidInputError(f"weights have dtype {weights.dtype}", "float16 or float32", source=src)
    if weights.ndim != 4 or weights.shape[1:] != (resolution,) * 3:
        raise ShapeError(f"weights have shape {weights.shape}", f"J x {resolution} x {resolution} x {resolution}")
    w = weights.astype(np.float32)
    if not np.isfinite(w).all():
        raise InvalidInputError("weights contain NaN or Inf", "finite weights in [0, 1]", source=src)
    lo, hi = float(w.min()), float(w.max())
    if lo < -_LOAD_WEIGHT_SLACK or hi > 1.0 + _LOAD_WEIGHT_SLACK:
        raise InvalidInputError(f"weights span [{lo:.4g}, {hi:.4g}]", "weights in [0, 1]", source=src)
    sums = w.sum(0, dtype=np.float32)
    if float(np.abs(sums - 1.0).max()) > w.shape[0] * _LOAD_WEIGHT_SLACK:
        raise InvalidInputError("weights do not sum to one over joints", "per-node sums of 1", source=src)
    if weights.dtype == np.float16:
        w /= sums[None]
    try:
        cube = GridCube(np.asarray(data["centre"], dtype=np.float64), float(_scalar(data, "side", src)), resolution)
        config = SkinningConfig.from_dict(json.loads(str(data["config"]))) if "config" in data else SkinningConfig()
        info = json.loads(str(data["solve_info"])) if "solve_info" in data else {}
        names = tuple(str(n) for n in data["joint_names"].tolist()) if "joint_names" in data else ()
        return SkinningField(
            weights=w,
            cube=cube,
            body_fingerprint=str(_scalar(data, "body_fingerprint", src)),
            canonical_pose=np.asarray(data["canonical_pose"], dtype=np.float32),
            config=config,
            joint_names=names if any(names) else (),
            solve_info=info,
        )
    except json.JSONDecodeError as err:
        raise InvalidInputError(f"metadata is not valid JSON ({err})", _ACCEPTED, source=src) from None
    except InvalidInputError as err:
        raise err.with_source(src) from None
