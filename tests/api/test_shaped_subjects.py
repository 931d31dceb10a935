"""A subject of the built-in body in another shape: `fite synth --betas` scans upload to a subject
created with those betas, and are refused (422) by a subject of another shape."""

from __future__ import annotations

from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from api.core.services import Services
from fite_core.synthetic import generate
from tests.api.routes_support import assert_nothing_kept, assert_problem, snapshot

BETAS = [2.0, 0.0, 0.0, 1.5]


@pytest.fixture(scope="module")
def shaped_frame(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("shaped-synth")
    generate(out, "tight", frames=2, seed=0, config="test", betas=BETAS)
    return out / "tight" / "train" / "frame_0000.npz"


def _outfit(client: TestClient, betas: list[float] | None) -> str:
    subject = client.post("/v1/subjects", json={"name": "s", "betas": betas})
    assert subject.status_code == 201, subject.text
    outfit = client.post(f"/v1/subjects/{subject.json()['id']}/outfits", json={"name": "tight"})
    assert outfit.status_code == 201, outfit.text
    return outfit.json()["id"]


def test_shaped_scans_upload_to_a_subject_of_their_shape(client: TestClient, shaped_frame: Path) -> None:
    outfit = _outfit(client, BETAS)
    r = client.post(f"/v1/outfits/{outfit}/scans", files={"file": ("frame_0000.npz", shaped_frame.read_bytes())})
    assert r.status_code == 201, r.text


def test_shaped_scans_are_refused_by_a_subject_of_another_shape(
    client: TestClient, services: Services, shaped_frame: Path
) -> None:
    outfit = _outfit(client, None)
    before = snapshot(services)
    r = client.post(f"/v1/outfits/{outfit}/scans", files={"file": ("frame_0000.npz", shaped_frame.read_bytes())})
    assert_problem(r, 422, "betas differ from the subject's", "beta 0: 2 vs 0")
    assert_nothing_kept(services, before)
