"""openapi/openapi.json is the app's description as the code makes it (``make openapi`` rewrites it)."""

from __future__ import annotations

import json

from api.http.openapi_doc import OPENAPI_PATH, openapi_text

NO_ERROR_ROUTES = {"healthz", "listBodies"}  # answer from the process alone: no refusal is possible


def test_committed_openapi_matches_the_app():
    assert OPENAPI_PATH.read_text(encoding="utf-8") == openapi_text(), "openapi.json drifted: run `make openapi`"


def test_every_operation_has_a_stable_id_and_declares_its_errors_as_problems():
    doc = json.loads(openapi_text())
    ids = []
    for path, ops in doc["paths"].items():
        for method, op in ops.items():
            ids.append(op["operationId"])
            errors = {c: r for c, r in op["responses"].items() if c[0] in "45"}
            if op["operationId"] in NO_ERROR_ROUTES:
                continue
            assert errors, f"{method.upper()} {path} declares no error response"
            for code, resp in errors.items():
                if op["operationId"] == "readyz":
                    continue
                assert "application/problem+json" in resp["content"], f"{method.upper()} {path} {code}"
    assert len(ids) == len(set(ids))
    assert all(i[0].islower() and "_" not in i for i in ids)


def test_the_compact_binary_layout_is_documented():
    doc = json.loads(openapi_text())
    assert "FITEPTS1" in doc["info"]["description"]
    frame = doc["paths"]["/v1/animations/{animation_id}/frames/{k}"]["get"]["responses"]["200"]
    assert "FITEPTS1" in frame["description"]
