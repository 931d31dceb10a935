"""The web viewer (/viewer): its routes, its JavaScript readers (run by node) against the server's own
encoders, and the page itself in headless Chromium (Debian's, driven by playwright, software WebGL)
against a real service (the run's shared stack, tests/e2e/conftest.py) with a trained avatar (the ``pop``
baseline, tiny preset, a few steps: one training job, no template job, which tests/e2e/test_pipeline.py
runs through the service): it selects the avatar, follows the job of
an animation being computed, plays the dance (frames advance), shows the avatar (screenshot saved as a
test artefact), and animates the dance again from its button; the console stays free of errors.

A missing bundle (``make viewer``, part of ``make install``), node or chromium fails these tests
with a message that says so: they are never skipped."""

from __future__ import annotations

import gzip
import io
import json
import os
import shutil
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from api.client import FiteClient
from api.core import pointbin
from api.http.app import create_app
from api.http.routes import viewer as viewer_routes
from tests.e2e.conftest import SHARED_GROUP, SharedStack, upload_outfit
from tests.service_fixtures import make_services  # noqa: F401

ROOT = Path(__file__).resolve().parents[2]
VIEWER = ROOT / "api" / "http" / "viewer"
CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"]
BACKGROUND = (0x1D, 0x21, 0x27)  # scene.js BACKGROUND
VIEWPORT = {"width": 1100, "height": 720}
DANCE_FRAMES = 127


def artefact_dir() -> Path:
    out = Path(os.environ.get("FITE_TEST_ARTEFACTS", ROOT / "out" / "test-artefacts"))
    out.mkdir(parents=True, exist_ok=True)
    return out


def require_bundle() -> Path:
    bundle = viewer_routes.DIST_DIR / "viewer.js"
    if not bundle.is_file():
        pytest.fail(f"the viewer's bundle {bundle} is missing: build it with `make viewer` (part of `make install`)")
    return bundle


def require_node() -> str:
    node = shutil.which("node")
    if node is None:
        pytest.fail("node is not installed (the viewer's build needs Node.js and npm: `make system-deps`)")
    return node


# ---------------------------------------------------------------------------------------------- routes
@pytest.fixture
def client(make_services) -> Iterator[TestClient]:  # noqa: F811
    with TestClient(create_app(services=make_services()), raise_server_exceptions=False) as c:
        yield c


def test_viewer_not_built_answers_503(client: TestClient, monkeypatch, tmp_path: Path) -> None:
    monkeypatch.setattr(viewer_routes, "DIST_DIR", tmp_path / "dist")
    for path in ("/viewer", "/viewer/assets/viewer.js"):
        r = client.get(path)
        assert r.status_code == 503, path
        assert r.headers["content-type"] == "application/problem+json"
        assert r.json()["detail"] == "viewer not built: run make install"


def test_viewer_page_and_assets(client: TestClient) -> None:
    bundle = require_bundle()
    r = client.get("/viewer")
    assert r.status_code == 200
    assert r.headers["content-type"] == "text/html; charset=utf-8"
    assert r.headers["cache-control"] == "no-cache"
    assert "script-src 'self'" in r.headers["content-security-policy"]
    version = viewer_routes.current_build().version
    assert f'src="/viewer/assets/viewer.js?v={version}"' in r.text and "__VERSION__" not in r.text
    assert 'data-auth="open"' in r.text  # the server's auth mode (these services run open)
    assert client.get("/viewer", headers={"If-None-Match": r.headers["etag"]}).status_code == 304

    js = client.get(f"/viewer/assets/viewer.js?v={version}", headers={"Accept-Encoding": "gzip"})
    assert js.status_code == 200
    assert js.headers["content-type"] == "text/javascript; charset=utf-8"
    assert js.headers["cache-control"] == "public, max-age=31536000, immutable"
    assert js.headers["content-encoding"] == "gzip" and js.headers["vary"] == "Accept-Encoding"
    assert js.content == bundle.read_bytes()  # httpx decoded the gzip
    plain = client.get("/viewer/assets/viewer.js", headers={"Accept-Encoding": "identity"})
    assert "content-encoding" not in plain.headers and plain.content == bundle.read_bytes()
    assert plain.headers["cache-control"] == "no-cache"  # no (or an old) version: revalidate
    assert gzip.decompress((bundle.parent / "viewer.js.gz").read_bytes()) == bundle.read_bytes()
    css = client.get(f"/viewer/assets/viewer.css?v={version}")
    assert css.status_code == 200 and css.headers["content-type"] == "text/css; charset=utf-8"

    for bad in ("other.js", "..%2Fviewer.js", "index.html"):
        r = client.get(f"/viewer/assets/{bad}")
        assert r.status_code == 404 and r.headers["content-type"] == "application/problem+json", bad
    assert not [p for p in client.get("/openapi.json").json()["paths"] if p.startswith("/viewer")]


def test_viewer_stale_gzip_is_not_sent(client: TestClient, monkeypatch, tmp_path: Path) -> None:
    bundle = require_bundle()
    dist = tmp_path / "dist"
    shutil.copytree(bundle.parent, dist)
    (dist / "viewer.js.gz").write_bytes(gzip.compress(b"an older build"))
    monkeypatch.setattr(viewer_routes, "DIST_DIR", dist)
    r = client.get("/viewer/assets/viewer.js", headers={"Accept-Encoding": "gzip"})
    assert r.status_code == 200 and "content-encoding" not in r.headers
    assert r.content == bundle.read_bytes()


# ------------------------------------------------------------------------------- the JavaScript readers
NODE_DECODE = """
import { readFileSync } from "node:fs";
import { parsePointbin, decodeFrame } from "./src/pointbin.js";
const buf = readFileSync(process.argv[1]);
const parsed = parsePointbin(buf.buffer.slice(buf.byteOffset, buf.byteOffset + buf.byteLength));
const out = [];
for (let t = 0; t < parsed.frames; t++) {
  const p = new Float32Array(parsed.points * 3), n = new Float32Array(parsed.points * 3);
  decodeFrame(parsed, t, p, n);
  out.push({ p: Array.from(p), n: Array.from(n) });
}
console.log(JSON.stringify({ header: parsed.header, frames: out }));
"""

NODE_SSE = """
import { SseParser } from "./src/sse.js";
const text = process.argv[1];
const results = [];
for (let size = 1; size <= text.length; size++) {
  const events = [];
  const parser = new SseParser((e) => events.push(e));
  for (let i = 0; i < text.length; i += size) parser.push(text.slice(i, i + size));
  parser.end();
  results.push({ events, retry: parser.retryMs });
}
console.log(JSON.stringify(results));
"""


def run_node(script: str, *args: str) -> object:
    node = require_node()
    proc = subprocess.run(
        [node, "--input-type=module", "-e", script, "--", *args],
        cwd=VIEWER,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


@pytest.mark.parametrize("encoding", pointbin.ENCODINGS)
def test_js_pointbin_reader_matches_the_server(tmp_path: Path, encoding: str) -> None:
    rng = np.random.default_rng(0)
    points = rng.normal(size=(3, 50, 3)).astype(np.float32)
    points[:, :, 2] = 0.25  # a flat axis: int16 stores 0 and reads bbox_min
    normals = rng.normal(size=(3, 50, 3))
    normals = (normals / np.linalg.norm(normals, axis=2, keepdims=True)).astype(np.float32)
    path = tmp_path / "f.bin"
    path.write_bytes(pointbin.encode_frames(points, normals, encoding=encoding, fps=30.0, first_frame=7))
    want = pointbin.decode(path.read_bytes())
    got = run_node(NODE_DECODE, str(path))
    assert got["header"]["first_frame"] == 7 and len(got["frames"]) == 3
    js_points = np.array([f["p"] for f in got["frames"]], dtype=np.float32).reshape(3, 50, 3)
    js_normals = np.array([f["n"] for f in got["frames"]], dtype=np.float32).reshape(3, 50, 3)
    # the server's reader in float64 then float32, the page's in float64 then float32: the same up to rounding
    np.testing.assert_allclose(js_points, want.points, rtol=0, atol=1e-6)
    np.testing.assert_allclose(js_normals, want.normals, rtol=0, atol=1e-6)
    if encoding == "float32":
        assert np.array_equal(js_points, points)


def test_js_event_stream_parser_any_split() -> None:
    """The job-events stream as the server writes it (api/http/routes/jobs.py), CRLF and CR line ends,
    comments and a multi-line data field, fed in pieces of every size: the same events."""
    text = (
        "retry: 2000\n\n"
        'event: progress\nid: 1\ndata: {"state": "queued"}\n\n'
        ": keep-alive\n\n"
        'event: progress\r\ndata: {"state":\r\ndata:  "running"}\r\n\r\n'
        'event: end\rdata: {"state": "succeeded"}\r\r'
    )
    # the stream ending right after the last event's CR, or with an unfinished event (never dispatched)
    results = run_node(NODE_SSE, text) + run_node(NODE_SSE, text + "data: no blank line")
    want = [
        {"event": "progress", "data": '{"state": "queued"}', "id": "1"},
        {"event": "progress", "data": '{"state":\n "running"}', "id": "1"},
        {"event": "end", "data": '{"state": "succeeded"}', "id": "1"},
    ]
    for r in results:
        assert r == {"events": want, "retry": 2000}


# ----------------------------------------------------------------------------------- the page, for real
def background_mask(png: bytes) -> np.ndarray:
    from PIL import Image

    rgb = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(np.int16)
    return np.abs(rgb - np.array(BACKGROUND, dtype=np.int16)).max(axis=2) > 24


class Page:
    """The viewer page in Chromium, with every console error and page error collected."""

    def __init__(self, page) -> None:
        self.page = page
        self.errors: list[str] = []
        page.on("console", lambda m: self.errors.append(f"console: {m.text}") if m.type == "error" else None)
        page.on("pageerror", lambda e: self.errors.append(f"page error: {e}"))

    def data(self, name: str) -> str:
        return self.page.get_attribute("#viewer", f"data-{name}")

    def wait(self, js: str, arg: object = None, timeout_s: float = 120) -> None:
        self.page.wait_for_function(js, arg=arg, timeout=timeout_s * 1000)

    def stats(self) -> dict:
        return self.page.evaluate("() => ({...window.fiteViewer.stats, jobEvents: window.fiteViewer.stats.jobEvents})")

    def select(self, selector: str, value: str) -> None:
        self.page.wait_for_selector(f"{selector} option[value='{value}']", state="attached", timeout=60_000)
        self.page.select_option(selector, value)

    def frame_advances(self, times: int = 3) -> list[int]:
        """The frame slider's value, read from the DOM each time it has changed."""
        seen = [int(self.page.input_value("#frame"))]
        for _ in range(times):
            self.wait("v => Number(document.getElementById('frame').value) !== v", seen[-1], timeout_s=60)
            seen.append(int(self.page.input_value("#frame")))
        return seen

    def show_frame(self, k: int) -> None:
        """Paused on frame k, drawn."""
        if self.data("playing") == "true":
            self.page.click("#play")
        self.set_range("#frame", k)
        self.wait("k => document.getElementById('viewer').dataset.frame === String(k)", k)
        self.settle()

    def set_range(self, selector: str, value: int) -> None:
        """Moves a range input (as dragging it would: its value, then an input event)."""
        self.page.eval_on_selector(
            selector, "(e, v) => { e.value = String(v); e.dispatchEvent(new Event('input')); }", value
        )
        self.settle()

    def settle(self) -> None:
        """Two animation frames later: the canvas shows the last change."""
        self.page.evaluate("() => new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))")

    def canvas_png(self) -> bytes:
        return self.page.locator("#canvas").screenshot()


def assert_avatar_shown(png: bytes) -> dict:
    """Enough non-background pixels, all in the canvas's central region (where the camera frames the
    avatar), spread over a body's height."""
    mask = background_mask(png)
    h, w = mask.shape
    count = int(mask.sum())
    assert count > 0.02 * h * w, f"only {count} of {h * w} pixels differ from the background"
    ys, xs = np.nonzero(mask)
    inside = (xs > 0.1 * w) & (xs < 0.9 * w) & (ys > 0.02 * h) & (ys < 0.98 * h)
    assert inside.mean() > 0.99, f"{(1 - inside.mean()):.1%} of the avatar's pixels outside the central region"
    centre = (float(xs.mean() / w), float(ys.mean() / h))
    assert abs(centre[0] - 0.5) < 0.2 and abs(centre[1] - 0.5) < 0.2, f"the avatar's centre is at {centre}"
    assert (ys.max() - ys.min()) > 0.4 * h, "the avatar spans less than 40% of the canvas's height"
    return {"pixels": count, "centre": centre}


@pytest.fixture
def browser() -> Iterator:
    require_bundle()
    if not CHROMIUM.exists():
        pytest.fail(f"{CHROMIUM} is missing: the viewer's browser test needs Debian's chromium (`make system-deps`)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()


AVATAR_STEPS = 5  # the pop baseline's training: a few steps (the page shows whatever it learnt)


@pytest.mark.slow
@SHARED_GROUP
def test_viewer_plays_the_dance_of_a_trained_avatar(shared_stack: SharedStack, synth_root, dump_logs, browser) -> None:
    with shared_stack.without_worker("animate"):
        viewer_plays_the_dance(shared_stack, synth_root, dump_logs, browser)


def viewer_plays_the_dance(shared_stack: SharedStack, synth_root: Path, dump_logs: list, browser) -> None:
    """In keys mode (the shared stack's), as a tenant of its own; the stack's animation worker stopped until
    the page follows a queued animation job, then one started."""
    stack = shared_stack.stack
    dump_logs.append(stack)
    key = shared_stack.tenant("viewer").key
    with FiteClient(stack.url, timeout=30, api_key=key) as c:
        subject, outfit = upload_outfit(c, synth_root)
        job = c.start_avatar(subject["id"], [outfit["id"]], preset="tiny", baseline="pop", steps=AVATAR_STEPS)
        job = c.wait(job["id"], timeout_s=300)
        avatar = c.avatar(job["target_id"])
        # no animation worker yet: the animation stays queued while the page follows its job
        first_job = c.start_animation(avatar["id"], "skirt")

    page = Page(browser.new_page(viewport=VIEWPORT))
    page.page.goto(stack.url + "/viewer")
    # keys mode: the page asks for a key before it calls /v1, then sends it on every request
    assert page.data("auth") == "keys" and page.data("state") == "needs-key"
    page.page.fill("#api-key", key)
    page.page.press("#api-key", "Enter")
    page.select("#subject", subject["id"])
    page.select("#avatar", avatar["id"])
    page.select("#outfit", "skirt")
    page.select("#animation", first_job["target_id"])
    page.page.wait_for_selector("#job[data-state='queued']", timeout=60_000)
    assert "queued" in page.page.text_content("#job-title")
    out = artefact_dir()
    page.page.screenshot(path=str(out / "viewer_page_queued.png"))
    assert page.data("state") == "computing" and page.data("playing") == "false"

    shared_stack.start_worker("animate")
    page.wait("() => document.getElementById('viewer').dataset.playing === 'true'", timeout_s=300)
    events = page.stats()["jobEvents"]
    assert events[0] == {"event": "progress", "state": "queued", "fraction": None}
    assert events[-1]["event"] == "end" and events[-1]["state"] == "succeeded"
    assert page.page.get_attribute("#job", "data-state") == "succeeded"
    seen = page.frame_advances()
    assert len(set(seen)) == len(seen)
    assert page.page.text_content("#frame-label").endswith(f"/ {DANCE_FRAMES}")
    page.wait(f"() => document.getElementById('viewer').dataset.loaded === '{DANCE_FRAMES}'")

    # timings (software GL, the shared 2-core box): reported, never asserted
    s0, t0 = page.stats(), time.monotonic()
    page.page.wait_for_timeout(3000)
    s1, t1 = page.stats(), time.monotonic()
    timing = {
        "first_frame_ms": s0["firstFrameMs"],
        "bytes": s0["bytes"],
        "frames_shown_per_s": (s1["framesShown"] - s0["framesShown"]) / (t1 - t0),
        "draws_per_s": (s1["renders"] - s0["renders"]) / (t1 - t0),
    }
    assert s1["framesShown"] > s0["framesShown"]

    page.page.screenshot(path=str(out / "viewer_page_playing.png"))
    page.show_frame(64)
    png = page.canvas_png()
    (out / "viewer_dance.png").write_bytes(png)
    shown = assert_avatar_shown(png)
    # the controls change the picture: colour by normal, point size, the orbit camera
    page.page.check("#by-normal")
    page.settle()
    by_normal = page.canvas_png()
    (out / "viewer_dance_normals.png").write_bytes(by_normal)
    assert by_normal != png and background_mask(by_normal).sum() > 0.5 * shown["pixels"], "colours, not coverage"
    page.set_range("#size", 3)
    small = int(background_mask(page.canvas_png()).sum())
    page.set_range("#size", 30)
    assert background_mask(page.canvas_png()).sum() > 1.5 * small, "a larger point size covers more pixels"
    box = page.page.locator("#canvas").bounding_box()
    before = page.canvas_png()
    page.page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    page.page.mouse.down()
    page.page.mouse.move(box["x"] + box["width"] / 2 + 200, box["y"] + box["height"] / 2, steps=5)
    page.page.mouse.up()
    page.settle()
    assert page.canvas_png() != before, "dragging did not orbit the camera"

    # a new animation of the dance from the page: its job's events, then its playback
    page.page.click("#animate-dance")
    page.wait(
        "old => { const v = document.getElementById('viewer').dataset; return v.animation && v.animation !== old; }",
        first_job["target_id"],
    )
    new_id = page.data("animation")
    page.wait("() => document.getElementById('viewer').dataset.playing === 'true'", timeout_s=300)
    assert page.data("animation") == new_id
    events = page.stats()["jobEvents"]
    created = max(i for i, e in enumerate(events) if e["event"] == "created")
    streamed = events[created + 1 :]
    assert streamed and streamed[-1] == {"event": "end", "state": "succeeded", "fraction": streamed[-1]["fraction"]}
    assert page.page.get_attribute("#job", "data-state") == "succeeded"
    assert page.page.eval_on_selector("#job-progress", "e => e.value") == 1
    page.frame_advances()
    with FiteClient(stack.url, timeout=30, api_key=key) as c:
        assert c.animation(new_id)["frames"] == DANCE_FRAMES
    assert page.page.eval_on_selector("#animation", "e => e.value") == new_id

    # a fresh page opens the newest (finished) animation: time from navigation to its first frame drawn
    page.page.reload()
    page.wait("() => document.getElementById('viewer').dataset.firstFrame === 'drawn'", timeout_s=120)
    assert page.data("animation") == new_id
    timing["page_to_first_frame_ms"] = page.stats()["firstFrameSincePageMs"]

    (out / "viewer_timing.json").write_text(json.dumps({**timing, **shown}, indent=2))
    print("viewer timing", timing)
    assert not page.errors, page.errors
