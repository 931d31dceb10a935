"""Every route of the app: the table below is the app's whole OpenAPI surface (a new route fails
test_every_route_is_listed until it is listed here and tested); unknown ids answer 404 on every route
that takes one, schema violations 422 naming the field, unknown paths and methods 404 / 405, all as
problem+json."""

from __future__ import annotations

import pytest
from fastapi.routing import iter_route_contexts
from fastapi.testclient import TestClient

from tests.api.routes_support import (  # noqa: F401
    add_avatar,
    assert_field_named,
    assert_problem,
    outfit_fixture,
    subject_fixture,
)

# operationId -> (method, path); the test modules that exercise each one are named in the comments.
OPERATIONS = {
    "healthz": ("GET", "/healthz"),  # health
    "readyz": ("GET", "/readyz"),  # health
    "metrics": ("GET", "/metrics"),  # metrics (tests/api/test_metrics.py)
    "listBodies": ("GET", "/v1/bodies"),  # subjects
    "createSubject": ("POST", "/v1/subjects"),  # subjects
    "listSubjects": ("GET", "/v1/subjects"),  # subjects
    "getSubject": ("GET", "/v1/subjects/{subject_id}"),  # subjects
    "deleteSubject": ("DELETE", "/v1/subjects/{subject_id}"),  # subjects
    "createOutfit": ("POST", "/v1/subjects/{subject_id}/outfits"),  # subjects
    "listOutfits": ("GET", "/v1/subjects/{subject_id}/outfits"),  # subjects
    "createRegistrationJob": ("POST", "/v1/subjects/{subject_id}/registration-jobs"),  # scans_without_fits
    "getOutfit": ("GET", "/v1/outfits/{outfit_id}"),  # subjects
    "deleteOutfit": ("DELETE", "/v1/outfits/{outfit_id}"),  # subjects
    "createTemplateJob": ("POST", "/v1/outfits/{outfit_id}/template-jobs"),  # jobs
    "uploadScans": ("POST", "/v1/outfits/{outfit_id}/scans"),  # scans
    "listScans": ("GET", "/v1/outfits/{outfit_id}/scans"),  # scans
    "getScan": ("GET", "/v1/scans/{scan_id}"),  # scans
    "deleteScan": ("DELETE", "/v1/scans/{scan_id}"),  # scans
    "listJobs": ("GET", "/v1/jobs"),  # jobs
    "getJob": ("GET", "/v1/jobs/{job_id}"),  # jobs
    "cancelJob": ("POST", "/v1/jobs/{job_id}/cancel"),  # jobs
    "jobEvents": ("GET", "/v1/jobs/{job_id}/events"),  # jobs
    "createAvatar": ("POST", "/v1/avatars"),  # jobs
    "listAvatars": ("GET", "/v1/avatars"),  # avatars
    "getAvatar": ("GET", "/v1/avatars/{avatar_id}"),  # avatars
    "deleteAvatar": ("DELETE", "/v1/avatars/{avatar_id}"),  # avatars
    "createFitScanJob": ("POST", "/v1/avatars/{avatar_id}/fit-scan-jobs"),  # jobs
    "poseAvatar": ("POST", "/v1/avatars/{avatar_id}/pose"),  # avatars
    "getAvatarArtefact": ("GET", "/v1/avatars/{avatar_id}/artefact"),  # avatars
    "createAnimation": ("POST", "/v1/avatars/{avatar_id}/animations"),  # avatars
    "listAnimations": ("GET", "/v1/avatars/{avatar_id}/animations"),  # avatars
    "createAnimationFromUpload": ("POST", "/v1/avatars/{avatar_id}/animations/upload"),  # avatars
    "getAnimation": ("GET", "/v1/animations/{animation_id}"),  # avatars
    "getAnimationFrame": ("GET", "/v1/animations/{animation_id}/frames/{k}"),  # avatars
    "getAnimationPoints": ("GET", "/v1/animations/{animation_id}/points"),  # avatars
    "getAnimationArchive": ("GET", "/v1/animations/{animation_id}/archive"),  # avatars
    "createExport": ("POST", "/v1/animations/{animation_id}/exports"),  # exports
    "listExports": ("GET", "/v1/animations/{animation_id}/exports"),  # exports
    "downloadExport": ("GET", "/v1/animations/{animation_id}/exports/{format}"),  # exports
    "getAvatarPreview": ("GET", "/v1/avatars/{avatar_id}/preview.png"),  # exports
    "getAnimationPreview": ("GET", "/v1/animations/{animation_id}/preview.png"),  # exports
    "listArtefacts": ("GET", "/v1/artefacts"),  # avatars
    "getArtefact": ("GET", "/v1/artefacts/{artefact_id}"),  # avatars
    "downloadArtefact": ("GET", "/v1/artefacts/{artefact_id}/content"),  # avatars
}
DOC_ROUTES = ("/openapi.json", "/docs", "/docs/oauth2-redirect", "/redoc")

POSE = [0.0] * 72
# operationId -> (kind named in the 404, a request that is valid but for the unknown id)
UNKNOWN = {
    "getSubject": ("subject", {}),
    "deleteSubject": ("subject", {}),
    "createOutfit": ("subject", {"json": {"name": "skirt"}}),
    "listOutfits": ("subject", {}),
    "createRegistrationJob": ("subject", {"json": {}}),
    "getOutfit": ("outfit", {}),
    "deleteOutfit": ("outfit", {}),
    "createTemplateJob": ("outfit", {"json": {}}),
    "uploadScans": ("outfit", {"files": {"file": ("a.npz", b"x")}}),
    "listScans": ("outfit", {}),
    "getScan": ("scan", {}),
    "deleteScan": ("scan", {}),
    "getJob": ("job", {}),
    "cancelJob": ("job", {}),
    "jobEvents": ("job", {}),
    "getAvatar": ("avatar", {}),
    "deleteAvatar": ("avatar", {}),
    "createFitScanJob": ("avatar", {"json": {"scan_id": "scn_0", "outfit": "skirt"}}),
    "poseAvatar": ("avatar", {"json": {"outfit": "skirt", "poses": [POSE]}}),
    "getAvatarArtefact": ("avatar", {}),
    "createAnimation": ("avatar", {"json": {"outfit": "skirt"}}),
    "listAnimations": ("avatar", {}),
    "createAnimationFromUpload": ("avatar", {"files": {"poses": ("p.json", b"{}")}, "data": {"outfit": "skirt"}}),
    "getAnimation": ("animation", {}),
    "getAnimationFrame": ("animation", {}),
    "getAnimationPoints": ("animation", {}),
    "getAnimationArchive": ("animation", {}),
    "createExport": ("animation", {"json": {"format": "glb"}}),
    "listExports": ("animation", {}),
    "downloadExport": ("animation", {}),
    "getAvatarPreview": ("avatar", {}),
    "getAnimationPreview": ("animation", {}),
    "getArtefact": ("artefact", {}),
    "downloadArtefact": ("artefact", {}),
}


IDS = {
    "subject_id": "sub_nope",
    "outfit_id": "out_nope",
    "scan_id": "scn_nope",
    "job_id": "job_nope",
    "avatar_id": "ava_nope",
    "animation_id": "ani_nope",
    "artefact_id": "art_nope",
    "k": "0",
    "format": "glb",
}


def test_every_download_answers_head_and_nothing_else_does(client: TestClient) -> None:
    """Downloads (the operations that answer 304 to If-None-Match) also answer HEAD, through the same
    endpoint; HEAD on any other route is 405."""
    spec = client.get("/openapi.json").json()
    downloads = {p for p, item in spec["paths"].items() for op in item.values() if "304" in op.get("responses", {})}
    assert downloads >= {"/v1/artefacts/{artefact_id}/content", "/v1/animations/{animation_id}/archive"}
    routes = list(iter_route_contexts(client.app.routes))
    heads = {r.path: r.endpoint for r in routes if r.methods == {"HEAD"}}
    gets = {r.path: r.endpoint for r in routes if "GET" in (r.methods or ())}
    assert set(heads) == downloads | {"/viewer", "/viewer/assets/{name}"}
    assert all(heads[p] is gets[p] for p in heads)
    assert client.head("/v1/subjects").status_code == 405


def test_every_route_is_listed(client: TestClient) -> None:
    spec = client.get("/openapi.json").json()
    ops = {op["operationId"]: (m.upper(), p) for p, item in spec["paths"].items() for m, op in item.items()}
    assert ops == OPERATIONS
    assert {r.path for r in client.app.routes if hasattr(r, "path")} >= set(DOC_ROUTES)
    with_ids = {op for op, (_, p) in OPERATIONS.items() if "{" in p}
    assert with_ids == set(UNKNOWN), "every route with an id has a 404 case"


def test_error_answers_are_documented_as_problems(client: TestClient) -> None:
    """Every declared 4xx/5xx answer (422 included, which every route with parameters can give) is
    problem+json with the Problem schema (readyz's 503 is its own Ready body)."""
    spec = client.get("/openapi.json").json()
    for item in spec["paths"].values():
        for op in item.values():
            errors = {c: r for c, r in op["responses"].items() if c[0] in "45"}
            if op.get("parameters") or "requestBody" in op:
                assert "422" in errors, op["operationId"]
            for code, resp in errors.items():
                if (op["operationId"], code) == ("readyz", "503"):
                    continue
                content = resp.get("content", {})
                assert content.get("application/problem+json", {}).get("schema") == {
                    "$ref": "#/components/schemas/Problem"
                }, (op["operationId"], code, content)


@pytest.mark.parametrize("path", DOC_ROUTES)
def test_documentation_routes(client: TestClient, path: str) -> None:
    r = client.get(path)
    assert r.status_code == 200
    if path == "/openapi.json":
        assert r.json()["info"]["title"] == "FITE avatar service"


@pytest.mark.parametrize("operation", sorted(UNKNOWN))
def test_unknown_id_is_404(client: TestClient, operation: str) -> None:
    method, path = OPERATIONS[operation]
    kind, kwargs = UNKNOWN[operation]
    url = path.format(**IDS)
    r = client.request(method, url, **kwargs)
    body = assert_problem(r, 404, f"no {kind} '")
    assert body["instance"] == url


def test_avatar_subject_unknown_is_404(client: TestClient) -> None:
    r = client.post("/v1/avatars", json={"subject_id": "sub_nope", "outfit_ids": ["out_x"]})
    assert_problem(r, 404, "no subject 'sub_nope'")


def test_unknown_path_and_method(client: TestClient) -> None:
    assert_problem(client.get("/v1/nothing-here"), 404)
    assert_problem(client.delete("/v1/jobs"), 405)
    assert_problem(client.put("/v1/subjects"), 405)


# (method, path, body made from the ids {subject_id, outfit_id, avatar_id}, the field the answer names)
BAD_BODIES = [
    ("POST", "/v1/subjects", lambda ids: {}, "name"),
    ("POST", "/v1/subjects", lambda ids: {"name": ""}, "name"),
    ("POST", "/v1/subjects", lambda ids: {"name": "a", "betas": "tall"}, "betas"),
    ("POST", "/v1/subjects", lambda ids: {"name": "a", "betas": [0.0] * 301}, "betas"),
    ("POST", "/v1/subjects/{subject_id}/outfits", lambda ids: {"name": "two words"}, "name"),
    ("POST", "/v1/subjects/{subject_id}/outfits", lambda ids: {}, "name"),
    ("POST", "/v1/outfits/{outfit_id}/template-jobs", lambda ids: {"preset": "huge"}, "preset"),
    ("POST", "/v1/outfits/{outfit_id}/template-jobs", lambda ids: {"steps": 0}, "steps"),
    ("POST", "/v1/outfits/{outfit_id}/template-jobs", lambda ids: {"webhook_url": "ftp://x.org/h"}, "webhook_url"),
    ("POST", "/v1/avatars", lambda ids: {"subject_id": ids["subject_id"], "outfit_ids": []}, "outfit_ids"),
    ("POST", "/v1/avatars", lambda ids: {"outfit_ids": [ids["outfit_id"]]}, "subject_id"),
    (
        "POST",
        "/v1/avatars",
        lambda ids: {"subject_id": ids["subject_id"], "outfit_ids": [ids["outfit_id"]], "baseline": "body"},
        "baseline",
    ),
    ("POST", "/v1/avatars/{avatar_id}/fit-scan-jobs", lambda ids: {"outfit": "skirt"}, "scan_id"),
    (
        "POST",
        "/v1/avatars/{avatar_id}/fit-scan-jobs",
        lambda ids: {"scan_id": "scn_x", "outfit": "skirt", "steps": -1},
        "steps",
    ),
    ("POST", "/v1/avatars/{avatar_id}/pose", lambda ids: {"outfit": "skirt", "poses": []}, "poses"),
    ("POST", "/v1/avatars/{avatar_id}/pose", lambda ids: {"outfit": "skirt", "poses": [["a"]]}, "poses.0.0"),
    (
        "POST",
        "/v1/avatars/{avatar_id}/pose",
        lambda ids: {"outfit": "skirt", "poses": [POSE], "encoding": "f16"},
        "encoding",
    ),
    ("POST", "/v1/avatars/{avatar_id}/animations", lambda ids: {}, "outfit"),
    ("POST", "/v1/avatars/{avatar_id}/animations", lambda ids: {"outfit": "skirt", "motion": "salsa"}, "motion"),
    ("POST", "/v1/avatars/{avatar_id}/animations", lambda ids: {"outfit": "skirt", "method": "magic"}, "method"),
]


@pytest.mark.parametrize(("method", "path", "body", "field"), BAD_BODIES)
def test_bad_body_is_422_naming_the_field(
    client: TestClient, services, subject, outfit, method: str, path: str, body, field: str
) -> None:
    avatar_id, _ = add_avatar(services, subject["id"], [outfit["id"]], ["skirt"])
    ids = {"subject_id": subject["id"], "outfit_id": outfit["id"], "avatar_id": avatar_id}
    before = {p: client.get(p).json()["total"] for p in ("/v1/subjects", "/v1/jobs", "/v1/avatars")}
    r = client.request(method, path.format(**ids), json=body(ids))
    assert_field_named(r, field)
    assert {p: client.get(p).json()["total"] for p in before} == before


def test_body_that_is_not_json_is_422(client: TestClient) -> None:
    r = client.post("/v1/subjects", content=b"{name: alice", headers={"content-type": "application/json"})
    assert_problem(r, 422, "json")


BAD_QUERIES = [
    ("/v1/subjects?limit=0", "limit"),
    ("/v1/subjects?limit=1000", "limit"),
    ("/v1/subjects?offset=-1", "offset"),
    ("/v1/jobs?limit=0", "limit"),
    ("/v1/jobs?limit=1000", "limit"),
    ("/v1/jobs?state=sleeping", "state"),
    ("/v1/jobs?kind=teleport", "kind"),
    ("/v1/avatars?limit=201", "limit"),
    ("/v1/artefacts?limit=0", "limit"),
    ("/v1/animations/ani_x/frames/first", "k"),
    ("/v1/animations/ani_x/frames/0?format=gif", "format"),
    ("/v1/animations/ani_x/frames/0?format=bin&encoding=int8", "encoding"),
    ("/v1/animations/ani_x/points?count=0", "count"),
    ("/v1/animations/ani_x/points?start=-1", "start"),
]


@pytest.mark.parametrize(("url", "field"), BAD_QUERIES)
def test_bad_query_is_422_naming_the_parameter(client: TestClient, url: str, field: str) -> None:
    assert_field_named(client.get(url), field)
