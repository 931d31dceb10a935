"""Bodies, subjects and outfits: creation, reading, pages, deletion (with the files they own)."""

from __future__ import annotations

import dataclasses
from datetime import datetime

import pytest
from fastapi.testclient import TestClient

from api.core.blobs import hold_blobs
from api.core.db.models import Animation, Artefact, Avatar, Outfit, Scan, Subject
from api.core.services import Services
from api.http.app import create_app
from tests.api.routes_support import (  # noqa: F401
    add_animation,
    add_avatar,
    add_scan_rows,
    add_template,
    assert_nothing_kept,
    assert_problem,
    count,
    outfit_fixture,
    snapshot,
    stored_files,
    subject_fixture,
)
from tests.service_fixtures import auth_headers, make_services  # noqa: F401

BOTH_DATABASES = pytest.mark.parametrize("db_url", ["sqlite", "postgresql"], indirect=True)
# a deletion that deletes rows twice (or misses some) is a bug here, not a warning
pytestmark = pytest.mark.filterwarnings("error::sqlalchemy.exc.SAWarning")


def utc(stamp: str) -> datetime:
    parsed = datetime.fromisoformat(stamp)
    assert parsed.utcoffset() is not None and parsed.utcoffset().total_seconds() == 0, stamp
    return parsed


def test_list_bodies(client: TestClient) -> None:
    r = client.get("/v1/bodies")
    assert r.status_code == 200
    (body,) = r.json()
    assert body["name"] == "default"
    assert body["joints"] == 24 and body["vertices"] > 1000
    assert body["shape_blendshapes"] == 10 and body["beta_limit"] == 2.0  # the built-in shape space
    assert len(body["fingerprint"]) >= 8


def test_create_and_read_subject(client: TestClient) -> None:
    r = client.post("/v1/subjects", json={"name": "alice"})
    assert r.status_code == 201, r.text
    created = r.json()
    assert created["id"].startswith("sub_") and r.headers["Location"] == f"/v1/subjects/{created['id']}"
    assert created["body"] == "default" and created["betas"] is None
    assert created["body_fingerprint"] == client.get("/v1/bodies").json()[0]["fingerprint"]
    got = client.get(f"/v1/subjects/{created['id']}")
    assert got.status_code == 200
    # the same row reads back the same, its time with its zone (UTC), whatever the database
    assert got.json() == created
    utc(got.json()["created_at"])
    listed = client.get("/v1/subjects").json()["items"]
    assert listed == [created]


def test_subject_betas_of_the_default_body(client: TestClient, services: Services) -> None:
    r = client.post("/v1/subjects", json={"name": "tall", "body": "default", "betas": [1.5, 0.0, -0.5]})
    assert r.status_code == 201, r.text
    created = r.json()
    assert created["betas"] == [1.5, 0.0, -0.5]
    from fite_core.body import load_body

    assert created["body_fingerprint"] == load_body("default").shaped([1.5, 0.0, -0.5]).fingerprint()
    assert created["body_fingerprint"] != client.get("/v1/bodies").json()[0]["fingerprint"]
    # no betas, or an empty list, is the unshaped body
    r = client.post("/v1/subjects", json={"name": "bob", "betas": []})
    assert r.status_code == 201 and r.json()["betas"] is None


@pytest.mark.parametrize(
    ("betas", "says"),
    [
        ([2.5], ("beta 0 is 2.5, outside the shape space", "each in [-2, 2]")),
        ([0.0, -2.01], ("beta 1 is -2.01", "each in [-2, 2]")),
        ([0.0] * 11, ("11 betas", "at most 10 betas")),
    ],
)
def test_subject_betas_outside_the_shape_space(client: TestClient, services: Services, betas, says) -> None:
    before = snapshot(services)
    r = client.post("/v1/subjects", json={"name": "bob", "body": "default", "betas": betas})
    detail, accepted = says
    body = assert_problem(r, 422, detail)
    assert accepted in body["accepted"] and body["field"] == "betas"
    assert_nothing_kept(services, before)


def test_subject_betas_on_a_body_without_shape_blendshapes(make_services, tmp_path) -> None:  # noqa: F811
    from fite_core.body import load_body

    plain = load_body("default")
    path = tmp_path / "plain.npz"
    dataclasses.replace(plain, shape_dirs=None, joint_regressor=None, shape_space=None, _cache={}).save(path)
    services = make_services(auth_mode="keys", body_models={"plain": path})
    with TestClient(create_app(services=services), raise_server_exceptions=False, headers=auth_headers(services)) as c:
        before = snapshot(services)
        r = c.post("/v1/subjects", json={"name": "bob", "body": "plain", "betas": [0.5, -0.2]})
        assert_problem(r, 422, "no shape blendshapes", "2 betas")
        assert_nothing_kept(services, before)
        listed = {b["name"]: b for b in c.get("/v1/bodies").json()}
        assert listed["plain"]["shape_blendshapes"] == 0 and listed["plain"]["beta_limit"] is None


def test_subject_on_an_unknown_body(client: TestClient, services: Services) -> None:
    r = client.post("/v1/subjects", json={"name": "carol", "body": "smpl_male"})
    body = assert_problem(r, 422, "unknown body 'smpl_male'")
    assert "default" in body["accepted"] and "/v1/bodies" in body["accepted"]
    assert count(services, Subject) == 0


@BOTH_DATABASES
def test_subject_pages(client: TestClient) -> None:
    ids = [client.post("/v1/subjects", json={"name": f"s{i}"}).json()["id"] for i in range(5)]
    newest_first = ids[::-1]
    page = client.get("/v1/subjects", params={"limit": 2}).json()
    assert (page["total"], page["limit"], page["offset"], page["next_offset"]) == (5, 2, 0, 2)
    assert [s["id"] for s in page["items"]] == newest_first[:2]
    seen = []
    offset = 0
    while offset is not None:
        page = client.get("/v1/subjects", params={"limit": 2, "offset": offset}).json()
        seen += [s["id"] for s in page["items"]]
        offset = page["next_offset"]
    assert seen == newest_first
    last = client.get("/v1/subjects", params={"limit": 2, "offset": 4}).json()
    assert len(last["items"]) == 1 and last["next_offset"] is None
    beyond = client.get("/v1/subjects", params={"offset": 50}).json()
    assert beyond["items"] == [] and beyond["total"] == 5 and beyond["next_offset"] is None
    assert client.get("/v1/subjects", params={"limit": 200}).json()["total"] == 5
    for bad in (0, 1000):
        assert_problem(client.get("/v1/subjects", params={"limit": bad}), 422, "limit")


def test_create_outfit(client: TestClient, subject: dict) -> None:
    r = client.post(f"/v1/subjects/{subject['id']}/outfits", json={"name": "skirt"})
    assert r.status_code == 201, r.text
    out = r.json()
    assert r.headers["Location"] == f"/v1/outfits/{out['id']}"
    assert (out["subject_id"], out["name"], out["train_scans"], out["test_scans"], out["template_id"]) == (
        subject["id"],
        "skirt",
        0,
        0,
        None,
    )
    got = client.get(f"/v1/outfits/{out['id']}").json()
    assert got == out
    utc(got["created_at"])
    again = client.post(f"/v1/subjects/{subject['id']}/outfits", json={"name": "skirt"})
    assert_problem(again, 409, "already has an outfit 'skirt'")
    # the name is unique within a subject only
    other = client.post("/v1/subjects", json={"name": "bob"}).json()
    assert client.post(f"/v1/subjects/{other['id']}/outfits", json={"name": "skirt"}).status_code == 201


def test_outfit_pages_and_counts(client: TestClient, services: Services, subject: dict) -> None:
    ids = [
        client.post(f"/v1/subjects/{subject['id']}/outfits", json={"name": n}).json()["id"]
        for n in ("tight", "skirt", "dress")
    ]
    add_scan_rows(services, ids[1], 3)
    add_scan_rows(services, ids[1], 2, split="test")
    art = add_template(services, ids[1])
    page = client.get(f"/v1/subjects/{subject['id']}/outfits", params={"limit": 2}).json()
    assert page["total"] == 3 and page["next_offset"] == 2
    assert [o["id"] for o in page["items"]] == [ids[2], ids[1]]
    skirt = page["items"][1]
    assert (skirt["train_scans"], skirt["test_scans"], skirt["template_id"]) == (3, 2, art)
    assert_problem(client.get(f"/v1/subjects/{subject['id']}/outfits", params={"limit": 0}), 422, "limit")


def test_delete_outfit_removes_its_scans_and_template_but_not_shared_blobs(
    client: TestClient, services: Services, subject: dict, outfit: dict
) -> None:
    other = client.post(f"/v1/subjects/{subject['id']}/outfits", json={"name": "dress"}).json()
    own = add_scan_rows(services, outfit["id"], 2)
    add_template(services, outfit["id"])
    # a scan of the other outfit with the same content (the same blob) as one of ours
    with services.db.transaction() as s:
        twin = s.get(Scan, own[0])
        hold_blobs(s, [twin.key])
        s.add(
            Scan(
                outfit_id=other["id"],
                key=twin.key,
                sha256=twin.sha256,
                size=twin.size,
                filename="twin.npz",
                split="test",
            )
        )
        shared_key = twin.key
    files = stored_files(services)
    r = client.delete(f"/v1/outfits/{outfit['id']}")
    assert r.status_code == 204 and r.content == b""
    assert_problem(client.get(f"/v1/outfits/{outfit['id']}"), 404, "no outfit")
    assert_problem(client.delete(f"/v1/outfits/{outfit['id']}"), 404)
    for scan_id in own:
        assert_problem(client.get(f"/v1/scans/{scan_id}"), 404, "no scan")
    left = stored_files(services)
    assert shared_key in left
    assert not any(k.startswith(f"templates/{outfit['id']}/") for k in left)
    assert len(files - left) == 2  # the unshared scan blob and the template
    assert count(services, Artefact) == 0
    assert client.get(f"/v1/outfits/{other['id']}").json()["test_scans"] == 1


def test_delete_subject_removes_everything_it_owns(
    client: TestClient, services: Services, subject: dict, outfit: dict, tmp_path
) -> None:
    add_scan_rows(services, outfit["id"], 2)
    add_template(services, outfit["id"])
    avatar_id, _ = add_avatar(services, subject["id"], [outfit["id"]], ["skirt"])
    ani_id, _, _ = add_animation(services, avatar_id, tmp_path)
    owned = stored_files(services)
    bystander = client.post("/v1/subjects", json={"name": "bob"}).json()
    bob_outfit = client.post(f"/v1/subjects/{bystander['id']}/outfits", json={"name": "a"}).json()
    add_scan_rows(services, bob_outfit["id"], 1)
    bobs = stored_files(services) - owned
    assert len(owned) == 2 + 1 + 1 + 4 and len(bobs) == 1  # scans, template, avatar, 3 frames + zip
    assert client.delete(f"/v1/subjects/{subject['id']}").status_code == 204
    for url in (
        f"/v1/subjects/{subject['id']}",
        f"/v1/outfits/{outfit['id']}",
        f"/v1/avatars/{avatar_id}",
        f"/v1/animations/{ani_id}",
    ):
        assert_problem(client.get(url), 404)
    assert (count(services, Subject), count(services, Outfit), count(services, Avatar)) == (1, 1, 0)
    assert (count(services, Animation), count(services, Artefact), count(services, Scan)) == (0, 0, 1)
    assert stored_files(services) == bobs
    assert client.get("/v1/subjects").json()["items"] == [bystander]
    assert_problem(client.delete(f"/v1/subjects/{subject['id']}"), 404, "no subject")
