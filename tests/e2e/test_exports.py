# ruff: noqa: F811 (pytest fixtures imported from the fixture modules)
"""Exports and previews through the real service (uvicorn + a Celery animate worker; the run's shared
stack, tests/e2e/conftest.py, as a tenant of its own): the built-in dance of a real tiny trained avatar
(STAND-IN templates; its row and file written into the stack's database and store, as an avatar job
leaves them), animated (its preview rendered by the worker), exported as .glb by an export job and
downloaded with the Python client."""

from __future__ import annotations

import io

import numpy as np
import pygltflib
import pytest
from PIL import Image

from api.core.db.models import Artefact
from api.core.services import Services
from api.core.settings import Settings
from fite_core.export.preview import background_mask
from tests.api.routes_support import add_avatar
from tests.e2e.conftest import SHARED_GROUP, SharedStack
from tests.fite_core.avatar.avatar_stage2_fixtures import stage2_data, trained  # noqa: F401 (fixtures)

pytestmark = [pytest.mark.slow, SHARED_GROUP]


def seed_trained_avatar(stack, subject_id: str, outfit_id: str, avatar_file) -> str:
    settings = Settings(data_dir=stack.data_dir, database_url=stack.db_url, redis_url=stack.redis_url)
    services = Services.from_settings(settings)
    try:
        avatar_id, art_id = add_avatar(services, subject_id, [outfit_id], ["tight", "skirt"])
        with services.db.transaction() as s:
            art = s.get(Artefact, art_id)
            obj = services.store.put_file(art.key, avatar_file)
            art.size, art.sha256 = obj.size, obj.sha256
    finally:
        services.close()
    return avatar_id


def test_dance_glb_and_previews_through_the_service(shared_stack: SharedStack, dump_logs, trained, tmp_path):
    avatar_file = trained.avatar.save(tmp_path / "avatar.pt")
    stack = shared_stack.stack
    dump_logs.append(stack)
    with shared_stack.client(shared_stack.tenant("exports")) as c:
        subject = c.create_subject("exports")
        outfit = c.create_outfit(subject["id"], "skirt")
        avatar_id = seed_trained_avatar(stack, subject["id"], outfit["id"], avatar_file)
        job = c.wait(c.start_animation(avatar_id, "skirt")["id"], timeout_s=300)
        assert "preview_id" in job["result"], job["result"]
        ani = c.animation(job["target_id"])
        assert ani["frames"] == 127
        picture = np.asarray(Image.open(io.BytesIO(c.preview("animation", ani["id"]))).convert("RGB"))
        assert (~background_mask(picture)).mean() > 0.02
        job = c.wait(c.start_export(ani["id"], "glb")["id"], timeout_s=300)
        assert job["kind"] == "export" and job["result"]["frames"] == 127
        path = c.download_export(ani["id"], "glb", tmp_path / "dance.glb")
        doc = pygltflib.GLTF2().load(str(path))
        prim = doc.meshes[0].primitives[0]
        assert len(prim.targets) == 127
        counts = {doc.accessors[t["POSITION"]].count for t in prim.targets}
        assert counts == {doc.accessors[prim.attributes.POSITION].count} == {job["result"]["vertices"]}
        (listed,) = c.exports(ani["id"])
        assert listed["size"] == path.stat().st_size and listed["format"] == "glb"
