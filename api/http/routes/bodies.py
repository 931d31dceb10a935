"""Body models the server offers to subjects."""

from __future__ import annotations

from starlette.concurrency import run_in_threadpool

from api.core.bodies import _load, body_names, body_spec, num_betas
from api.http.deps import ServicesDep, tenant_router
from api.http.schemas.subjects import BodyOut

router = tenant_router(prefix="/v1/bodies", tags=["bodies"])


@router.get("", operation_id="listBodies", response_model=list[BodyOut])
async def list_bodies(services: ServicesDep) -> list[BodyOut]:
    def load() -> list[BodyOut]:
        out = []
        for name in body_names(services.settings):
            body = _load(body_spec(services.settings, name))
            out.append(
                BodyOut(
                    name=name,
                    vertices=body.num_vertices,
                    joints=body.num_joints,
                    shape_blendshapes=num_betas(body),
                    beta_limit=body.beta_limit,
                    fingerprint=body.fingerprint(),
                )
            )
        return out

    return await run_in_threadpool(load)
