"""The template artefact of stage one: an npz with the reference keys plus metadata.

Keys (compatible with the reference code): ``verts_mesh`` (M x 3), ``faces_mesh`` (K x 3),
``weights_mesh`` (M x J), ``verts_downsampled`` (Nc x 3), ``normals_downsampled`` (Nc x 3),
``weights_downsampled`` (Nc x J), ``verts_tpose`` (the minimal body's vertices in the canonical
pose, V x 3). Metadata: ``meta_json`` (outfit, config, body and skinning fingerprints) and
``template_pose`` (72, the training pose whose canonical shape was extracted).

Dimension legend: M mesh vertices, K mesh faces, Nc template points, V body vertices, J joints.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from jaxtyping import Float, Int

from fite_core.atomic import save_npz_atomic
from fite_core.errors import IncompatibleArtefactError, InvalidInputError

TEMPLATE_FORMAT = "fite-template/1"
TEMPLATE_KEYS = (
    "verts_mesh",
    "faces_mesh",
    "weights_mesh",
    "verts_downsampled",
    "normals_downsampled",
    "weights_downsampled",
    "verts_tpose",
)
_ACCEPTED = "a template npz written by `fite template`"


@dataclass(frozen=True, eq=False)
class Template:
    """A learned implicit template, extracted as a mesh and a set of points.

    Attributes:
        vertices, faces: the canonical template mesh (one watertight component).
        vertex_weights: skinning weights at the mesh vertices (from the skinning field).
        points, normals, point_weights: N_c points spread evenly on the surface.
        body_vertices: the minimal body in the canonical pose.
        template_pose: the training pose whose canonical shape was extracted (paper Eq. 7).
        meta: outfit name, config, body / skinning fingerprints, ...
    """

    vertices: Float[np.ndarray, "M 3"]
    faces: Int[np.ndarray, "K 3"]
    vertex_weights: Float[np.ndarray, "M J"]
    points: Float[np.ndarray, "Nc 3"]
    normals: Float[np.ndarray, "Nc 3"]
    point_weights: Float[np.ndarray, "Nc J"]
    body_vertices: Float[np.ndarray, "V 3"]
    template_pose: Float[np.ndarray, " 72"]
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def body_fingerprint(self) -> str | None:
        return self.meta.get("body_fingerprint")

    @property
    def outfit(self) -> str | None:
        return self.meta.get("outfit")

    def check_body(self, fingerprint: str, source: str | None = None) -> None:
        """Raise :class:`IncompatibleArtefactError` unless the template was made for this body."""
        if self.body_fingerprint != fingerprint:
            raise IncompatibleArtefactError(
                f"template was made for body {self.body_fingerprint}, not {fingerprint}",
                "a template trained on the same body model",
                source=source,
            )

    def save(self, path: str | Path) -> Path:
        """Write the artefact atomically."""
        meta = {"format": TEMPLATE_FORMAT, **self.meta}
        return save_npz_atomic(
            path,
            compressed=True,
            verts_mesh=self.vertices.astype(np.float32),
            faces_mesh=self.faces.astype(np.int32),
            weights_mesh=self.vertex_weights.astype(np.float32),
            verts_downsampled=self.points.astype(np.float32),
            normals_downsampled=self.normals.astype(np.float32),
            weights_downsampled=self.point_weights.astype(np.float32),
            verts_tpose=self.body_vertices.astype(np.float32),
            template_pose=self.template_pose.astype(np.float32),
            meta_json=np.array(json.dumps(meta, sort_keys=True)),
        )


def load_template(path: str | Path) -> Template:
    """Read a template artefact; raises :class:`InvalidInputError` naming what is wrong."""
    src = str(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError, zipfile.BadZipFile) as err:
        raise InvalidInputError(f"cannot read as npz ({err})", _ACCEPTED, src) from None
    missing = [k for k in (*TEMPLATE_KEYS, "meta_json", "template_pose") if k not in arrays]
    if missing:
        raise InvalidInputError(f"template lacks keys {missing}", _ACCEPTED, src)
    meta = json.loads(str(arrays["meta_json"]))
    if meta.get("format") != TEMPLATE_FORMAT:
        raise InvalidInputError(f"template format is {meta.get('format')!r}", TEMPLATE_FORMAT, src)
    return Template(
        vertices=arrays["verts_mesh"].astype(np.float64),
        faces=arrays["faces_mesh"].astype(np.int64),
        vertex_weights=arrays["weights_mesh"].astype(np.float64),
        points=arrays["verts_downsampled"].astype(np.float64),
        normals=arrays["normals_downsampled"].astype(np.float64),
        point_weights=arrays["weights_downsampled"].astype(np.float64),
        body_vertices=arrays["verts_tpose"].astype(np.float64),
        template_pose=arrays["template_pose"].astype(np.float64),
        meta=meta,
    )
