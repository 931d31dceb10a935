"""The avatar artefact of stage two: one ``.pt`` file with everything needed to animate.

Contents (plain tensors, strings, numbers, lists and dicts only, so it loads with
``torch.load(weights_only=True)``): the network config and state dict (U-Nets, C, D), the render
config, the skeleton (rest joints, parents, canonical pose: no body model needed to animate),
and per outfit: the canonical template mesh (position maps), its vertex weights, the template
points / normals / weights and the outfit's geometric features, plus body / skinning
fingerprints and a training summary. Written atomically.

Dimension legend: V template mesh vertices, F faces, N template points, J joints, G C_geom.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from jaxtyping import Float, Int

from fite_core.atomic import save_torch_atomic
from fite_core.avatar.config import AvatarNetConfig
from fite_core.avatar.model import PointAvatar
from fite_core.avatar.posing import Skeleton
from fite_core.avatar.render import RenderConfig, RenderMesh
from fite_core.config_io import plain_values
from fite_core.errors import IncompatibleArtefactError, InvalidInputError
from fite_core.template.artefact import Template

log = logging.getLogger(__name__)

AVATAR_FORMAT = "fite-avatar/1"
_ACCEPTED = "an avatar file written by `fite avatar train`"


def _t(a: np.ndarray, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    return torch.as_tensor(np.ascontiguousarray(a)).to(dtype)


@dataclass(frozen=True, eq=False)
class OutfitEntry:
    """One outfit of an avatar: its template and geometric features.

    Attributes:
        name: outfit name.
        vertices, faces, vertex_weights: the canonical template mesh (for the position maps).
        points, normals, point_weights: the template points p_k and their weights.
        geom: the geometric features g_k (one row per point).
        meta: template metadata (outfit, fingerprints, ...) and, for fitted scans, the fit summary.
    """

    name: str
    vertices: Float[np.ndarray, "V 3"]
    faces: Int[np.ndarray, "F 3"]
    vertex_weights: Float[np.ndarray, "V J"]
    points: Float[np.ndarray, "N 3"]
    normals: Float[np.ndarray, "N 3"]
    point_weights: Float[np.ndarray, "N J"]
    geom: Float[np.ndarray, "N G"]
    meta: dict[str, Any] = field(default_factory=dict)
    _mesh: list[RenderMesh] = field(default_factory=list, repr=False)

    @classmethod
    def from_template(cls, name: str, template: Template, geom: np.ndarray, meta: dict | None = None) -> OutfitEntry:
        return cls(
            name=name,
            vertices=np.asarray(template.vertices, np.float32),
            faces=np.asarray(template.faces, np.int64),
            vertex_weights=np.asarray(template.vertex_weights, np.float32),
            points=np.asarray(template.points, np.float32),
            normals=np.asarray(template.normals, np.float32),
            point_weights=np.asarray(template.point_weights, np.float32),
            geom=np.asarray(geom, np.float32),
            meta=plain_values(dict(template.meta) | (meta or {})),
        )

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])

    @property
    def mesh(self) -> RenderMesh:
        """The template mesh as a :class:`RenderMesh` (built once)."""
        if not self._mesh:
            self._mesh.append(RenderMesh(self.vertices, self.faces))
        return self._mesh[0]

    def with_geom(self, name: str, geom: np.ndarray, meta: dict[str, Any]) -> OutfitEntry:
        """The same template with other geometric features (a fitted scan)."""
        return replace(
            self, name=name, geom=np.asarray(geom, np.float32), meta=plain_values(self.meta | meta), _mesh=[]
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "vertices": _t(self.vertices),
            "faces": _t(self.faces, torch.int64),
            "vertex_weights": _t(self.vertex_weights),
            "points": _t(self.points),
            "normals": _t(self.normals),
            "point_weights": _t(self.point_weights),
            "geom": _t(self.geom),
            "meta": self.meta,
        }

    @classmethod
    def from_dict(cls, name: str, d: dict[str, Any]) -> OutfitEntry:
        return cls(
            name=name,
            **{k: d[k].numpy() for k in ("vertices", "faces", "vertex_weights", "points", "normals", "point_weights")},
            geom=d["geom"].numpy(),
            meta=dict(d.get("meta", {})),
        )


@dataclass(frozen=True, eq=False)
class Avatar:
    """A trained avatar (see the module docstring).

    Attributes:
        net_config: the networks' config.
        render_config: the position maps' config.
        state: the state dict of :class:`PointAvatar` (CPU tensors).
        skeleton: rest joints, parents, canonical pose.
        outfits: outfit name -> entry.
        body_fingerprint: the body the templates were made for.
        skinning_fingerprint: the skinning field(s) of the templates (one per outfit, by name).
        summary: training summary (steps, final loss, seconds, config, ...).
    """

    net_config: AvatarNetConfig
    render_config: RenderConfig
    state: dict[str, torch.Tensor]
    skeleton: Skeleton
    outfits: dict[str, OutfitEntry]
    body_fingerprint: str | None
    skinning_fingerprint: dict[str, str | None] = field(default_factory=dict)
    summary: dict[str, Any] = field(default_factory=dict)

    @property
    def outfit_names(self) -> list[str]:
        return list(self.outfits)

    def outfit(self, name: str) -> OutfitEntry:
        """The entry of outfit ``name``; :class:`InvalidInputError` listing the outfits it has."""
        if name not in self.outfits:
            raise InvalidInputError(
                f"the avatar has no outfit {name!r}", f"one of its outfits: {', '.join(self.outfit_names)}"
            )
        return self.outfits[name]

    def build_model(self, device: str = "cpu") -> PointAvatar:
        """The networks with the trained weights, in eval mode, gradients off."""
        model = PointAvatar(replace(self.net_config, device=device))
        model.load_state_dict(self.state)
        model.eval()
        for p in model.parameters():
            p.requires_grad_(False)
        return model

    def with_outfit(self, entry: OutfitEntry, skinning_fingerprint: str | None = None) -> Avatar:
        """A copy with ``entry`` added (its name must be new)."""
        if entry.name in self.outfits:
            raise InvalidInputError(
                f"the avatar already has an outfit {entry.name!r}",
                f"a new name (it has: {', '.join(self.outfit_names)})",
            )
        fps = dict(self.skinning_fingerprint) | {entry.name: skinning_fingerprint}
        return replace(self, outfits={**self.outfits, entry.name: entry}, skinning_fingerprint=fps)

    def check_body(self, fingerprint: str, source: str | None = None) -> None:
        if self.body_fingerprint is not None and fingerprint != self.body_fingerprint:
            raise IncompatibleArtefactError(
                f"avatar was made for body {self.body_fingerprint}, not {fingerprint}",
                "data of the same body model",
                source=source,
            )

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": AVATAR_FORMAT,
            "net_config": self.net_config.to_dict(),
            "render_config": self.render_config.to_dict(),
            "state": {k: v.detach().cpu() for k, v in self.state.items()},
            "skeleton": self.skeleton.to_dict(),
            "outfits": {name: e.to_dict() for name, e in self.outfits.items()},
            "body_fingerprint": self.body_fingerprint,
            "skinning_fingerprint": dict(self.skinning_fingerprint),
            "summary": plain_values(self.summary),
        }

    def save(self, path: str | Path) -> Path:
        """Write the avatar atomically."""
        payload = self.to_dict()
        save_torch_atomic(path, payload)
        log.info("avatar with outfits %s written to %s", self.outfit_names, path)
        return Path(path)


def load_avatar(path: str | Path) -> Avatar:
    """Read an avatar file (``weights_only=True``); :class:`InvalidInputError` naming what is wrong."""
    src = str(path)
    if not Path(path).is_file():
        raise InvalidInputError("avatar file not found", _ACCEPTED, src)
    try:
        d = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many kinds on a corrupt or foreign file
        raise InvalidInputError(f"cannot read as an avatar ({type(err).__name__}: {err})", _ACCEPTED, src) from None
    if not isinstance(d, dict) or d.get("format") != AVATAR_FORMAT:
        found = d.get("format") if isinstance(d, dict) else type(d).__name__
        raise InvalidInputError(f"avatar format is {found!r}", AVATAR_FORMAT, src)
    return Avatar(
        net_config=AvatarNetConfig.from_dict(d["net_config"]),
        render_config=RenderConfig.from_dict(d["render_config"]),
        state=dict(d["state"]),
        skeleton=Skeleton.from_dict(d["skeleton"]),
        outfits={name: OutfitEntry.from_dict(name, e) for name, e in d["outfits"].items()},
        body_fingerprint=d["body_fingerprint"],
        skinning_fingerprint=dict(d["skinning_fingerprint"]),
        summary=dict(d["summary"]),
    )
