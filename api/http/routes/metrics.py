"""``GET /metrics``: the service's Prometheus metrics (no API key: scrapers call it; see api/http/metrics.py)."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response

from api.http import metrics
from api.http.deps import ServicesDep

router = APIRouter(tags=["health"])


@router.get(
    "/metrics",
    operation_id="metrics",
    response_class=Response,
    responses={
        200: {
            "content": {"text/plain": {"schema": {"type": "string"}}},
            "description": "Prometheus text exposition format 0.0.4: request latency by route template, queue depth "
            "per queue, jobs by kind and state, job durations and queue waits",
        }
    },
)
def get_metrics(services: ServicesDep, request: Request) -> Response:
    """The service's metrics in the Prometheus text format (request latency of every API process,
    queue depths from Redis, job figures from the database, read at most once per FITE_METRICS_CACHE_S)."""
    figures = getattr(request.app.state, "metrics_figures", None)
    if figures is None:  # one cache per app (per process)
        figures = request.app.state.metrics_figures = metrics.FiguresCache(services.settings.metrics_cache_s)
    body, content_type = metrics.render(services, figures)
    return Response(body, media_type=content_type)
