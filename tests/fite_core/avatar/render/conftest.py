"""Shared fixtures of the renderer tests: a human-sized blob and posed-like attributes."""

from __future__ import annotations

import numpy as np
import pytest

from fite_core.avatar.render import RenderMesh, osmesa_available
from testkit.human_blob import HumanBlob, make_human_blob, posed_positions

BLOB_VOXEL = 0.02  # ~14k faces


@pytest.fixture(scope="session")
def blob() -> HumanBlob:
    return make_human_blob(BLOB_VOXEL)


@pytest.fixture(scope="session")
def blob_mesh(blob: HumanBlob) -> RenderMesh:
    return RenderMesh(blob.vertices, blob.faces)


@pytest.fixture(scope="session")
def blob_posed(blob: HumanBlob) -> np.ndarray:
    return posed_positions(blob, 3, seed=1)


@pytest.fixture(scope="session")
def require_osmesa() -> None:
    if not osmesa_available():
        pytest.skip("OSMesa float renderer unavailable (libosmesa6 / PyOpenGL 3.1.10)")
