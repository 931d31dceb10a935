"""glTF 2.0 binary (.glb) of a :class:`~fite_core.export.mesh.MeshAnimation`, written with pygltflib.

Layout (one scene, one node, one mesh with one triangle primitive):

- the base mesh is frame 0: ``POSITION`` (and ``NORMAL``), ``indices`` (uint32);
- one morph target per frame k: ``POSITION`` = frame k - frame 0 (target 0 is zero), and with
  normals ``NORMAL`` = normals of frame k - normals of frame 0 (glTF adds the weighted deltas and
  the renderer renormalises); the target names (``frame_0000`` ...) are in the mesh's
  ``extras.targetNames``, where three.js and Blender read them;
- one animation ``"frames"`` whose ``weights`` channel has a ``STEP`` sampler with a key per
  frame at t = k / fps, weight 1 on target k and 0 elsewhere, plus a last key at t = T / fps that
  holds frame T - 1: playing it shows frame k during [k / fps, (k + 1) / fps), and the clip lasts
  T / fps, so a looping player shows the last frame as long as the others;
- ``asset.extras``: frames, vertices, faces, fps (and whatever the caller adds).

Without the animation (a reader that ignores it, such as trimesh), the file is frame 0.
Normals are the geometric vertex normals of each frame (:func:`~fite_core.export.mesh.vertex_normals`),
which match the faces. Units: metres, +Y up (the body's frame), as glTF wants.

Size: 12 bytes per vertex and frame for the positions, as many again for the normals (pass
``normals=False`` to halve the file; readers then light every frame with frame 0's normals).

Dimension legend: T frames, V vertices, F faces.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pygltflib as gl
from jaxtyping import Float

from fite_core.atomic import atomic_open
from fite_core.export.mesh import MeshAnimation
from fite_core.progress import NULL_PROGRESS, Progress

ANIMATION_NAME = "frames"
TARGET_NAME = "frame_{:04d}"
GENERATOR = "fite (fite_core.export.gltf)"
STAGE = "export.glb"


@dataclass
class _Builder:
    """Accessors and buffer views over one growing binary blob."""

    gltf: gl.GLTF2
    chunks: list[bytes]
    offset: int = 0

    def add(
        self,
        array: np.ndarray,
        component: int,
        kind: str,
        target: int | None = None,
        with_bounds: bool = False,
    ) -> int:
        data = np.ascontiguousarray(array).tobytes()
        pad = (-len(data)) % 4
        view = gl.BufferView(buffer=0, byteOffset=self.offset, byteLength=len(data), target=target)
        self.gltf.bufferViews.append(view)
        self.chunks.append(data + b"\0" * pad)
        self.offset += len(data) + pad
        count = int(array.shape[0])
        acc = gl.Accessor(bufferView=len(self.gltf.bufferViews) - 1, componentType=component, count=count, type=kind)
        if with_bounds:
            flat = array.reshape(count, -1)
            acc.min = [float(x) for x in flat.min(axis=0)]
            acc.max = [float(x) for x in flat.max(axis=0)]
        self.gltf.accessors.append(acc)
        return len(self.gltf.accessors) - 1


def _f32(a: np.ndarray) -> Float[np.ndarray, "..."]:
    return np.ascontiguousarray(a, dtype="<f4")


def glb_document(
    anim: MeshAnimation,
    normals: bool = True,
    extras: dict[str, Any] | None = None,
    progress: Progress = NULL_PROGRESS,
) -> gl.GLTF2:
    """The glTF document (binary blob attached) of ``anim`` (see the module docstring)."""
    t = anim.num_frames
    doc = gl.GLTF2(
        asset=gl.Asset(
            version="2.0",
            generator=GENERATOR,
            extras={
                "frames": t,
                "vertices": anim.num_vertices,
                "faces": anim.num_faces,
                "fps": anim.fps,
                **(extras or {}),
            },
        )
    )
    b = _Builder(doc, [])
    base = _f32(anim.vertices[0])
    indices = b.add(
        np.ascontiguousarray(anim.faces, dtype="<u4").reshape(-1), gl.UNSIGNED_INT, gl.SCALAR, gl.ELEMENT_ARRAY_BUFFER
    )
    attrs = gl.Attributes(POSITION=b.add(base, gl.FLOAT, gl.VEC3, gl.ARRAY_BUFFER, with_bounds=True))
    base_n = anim.vertex_normals(0) if normals else None
    if base_n is not None:
        attrs.NORMAL = b.add(_f32(base_n), gl.FLOAT, gl.VEC3, gl.ARRAY_BUFFER)
    targets = []
    for k in range(t):
        progress.check_cancelled()
        target = {"POSITION": b.add(_f32(anim.vertices[k] - base), gl.FLOAT, gl.VEC3, gl.ARRAY_BUFFER, True)}
        if base_n is not None:
            target["NORMAL"] = b.add(_f32(anim.vertex_normals(k) - base_n), gl.FLOAT, gl.VEC3, gl.ARRAY_BUFFER)
        targets.append(target)
        progress.update(STAGE, k + 1, t)
    prim = gl.Primitive(attributes=attrs, indices=indices, mode=gl.TRIANGLES, targets=targets)
    names = [TARGET_NAME.format(k) for k in range(t)]
    doc.meshes.append(gl.Mesh(name="avatar", primitives=[prim], weights=[0.0] * t, extras={"targetNames": names}))
    doc.nodes.append(gl.Node(name="avatar", mesh=0))
    doc.scenes.append(gl.Scene(nodes=[0]))
    doc.scene = 0
    times = b.add(_f32(np.arange(t + 1) / anim.fps), gl.FLOAT, gl.SCALAR, with_bounds=True)
    keys = np.concatenate([np.eye(t), np.eye(t)[-1:]])  # T + 1 keys: the last one holds frame T - 1
    weights = b.add(_f32(keys.reshape(-1)), gl.FLOAT, gl.SCALAR)
    doc.animations.append(
        gl.Animation(
            name=ANIMATION_NAME,
            samplers=[gl.AnimationSampler(input=times, output=weights, interpolation=gl.ANIM_STEP)],
            channels=[gl.AnimationChannel(sampler=0, target=gl.AnimationChannelTarget(node=0, path=gl.WEIGHTS))],
        )
    )
    blob = b"".join(b.chunks)
    doc.buffers.append(gl.Buffer(byteLength=len(blob)))
    doc.set_binary_blob(blob)
    return doc


def glb_bytes(
    anim: MeshAnimation, normals: bool = True, extras: dict[str, Any] | None = None, progress: Progress = NULL_PROGRESS
) -> bytes:
    """The .glb file of ``anim`` as bytes."""
    return b"".join(glb_document(anim, normals, extras, progress).save_to_bytes())


def write_glb(
    path: str | Path,
    anim: MeshAnimation,
    normals: bool = True,
    extras: dict[str, Any] | None = None,
    progress: Progress = NULL_PROGRESS,
) -> Path:
    """Write ``anim`` as a .glb file, atomically."""
    data = glb_bytes(anim, normals, extras, progress)
    with atomic_open(path, "wb") as fh:
        fh.write(data)
    return Path(path)
