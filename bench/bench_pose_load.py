"""How many concurrent posing requests it takes to hurt the other requests of the API.

On loopback, one API process (uvicorn, keys mode: every request's key is looked up) and one worker
that answers posing on demand (``--pool solo``), sharing a SQLite file in a temporary folder and the
machine's Redis (db ``service_stack.REDIS_DB``, flushed before and after). The avatar is a real one
(a one-step stage-two run on a stand-in template of :data:`AVATAR_POINTS` points, so that posing
:data:`POSES` poses takes the worker a while: the worker is the bottleneck, as a busy one is).

For each count N of :data:`LEVELS`, N client threads send ``POST /v1/avatars/{id}/pose`` back to
back (after a 503, once its ``Retry-After`` has passed) for :data:`LEVEL_S` seconds while one probe
sends ``GET /v1/subjects/{id}`` every :data:`PROBE_INTERVAL_S` (a key check and a one-row read:
"another request"); figures: the probe's p50 / p99 / max, how the posing requests were answered
(by status), and their p50 time. Then the level's requests still waiting are awaited and the queue
is left to drain before the next level.

``python -m bench pose_load`` measures this tree. ``python -m bench.bench_pose_load --code-root DIR``
measures another checkout (e.g. the main branch before the pose queue: its animation worker answers
posing there) with the same avatar; the worker's queue is ``pose`` when DIR's api/core/queue.py has one,
else ``animate``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import redis

from bench.service_stack import REDIS_URL, flush_redis
from testkit.ports import free_port

ROOT = Path(__file__).resolve().parents[1]
CACHE = ROOT / ".bench" / "pose_load"
AVATAR_POINTS = 20_000
POSES = 16
LEVELS = (0, 4, 16, 32, 48, 64)
LEVEL_S = 8.0
PROBE_INTERVAL_S = 0.1
PROBE_TIMEOUT_S = 60.0
DRAIN_TIMEOUT_S = 90.0
READY_TIMEOUT_S = 180.0
HURT_P99_MS = 250.0  # a probe p99 above this counts as "hurt"

_SETUP = """
import sys
from api.core.auth import create_key
from api.core.db.migrate import upgrade
from api.core.db.session import Database
url = sys.argv[1]
upgrade(url)
db = Database(url)
with db.session() as s:
    print(create_key(s, "local", "bench").key)
"""

_AVATAR = """
import sys
from api.core.db.models import Artefact, Avatar, Subject
from api.core.db.session import Database
from api.core.settings import Settings
from api.core.storage import open_store
url, data_dir, subject_id, path = sys.argv[1:5]
store = open_store(Settings(data_dir=data_dir, database_url=url, redis_url="redis://unused"))
db = Database(url)
with db.session() as s:
    avatar = Avatar(subject_id=subject_id, name="bench", outfit_ids=[])
    s.add(avatar)
    s.flush()
    obj = store.put_file(f"avatars/{avatar.id}/avatar.pt", __import__("pathlib").Path(path))
    art = Artefact(tenant_id=s.get(Subject, subject_id).tenant_id, kind="avatar", owner_kind="avatar",
                   owner_id=avatar.id, key=obj.key, filename="avatar.pt", size=obj.size, sha256=obj.sha256,
                   meta={"outfits": ["skirt"]})
    s.add(art)
    s.flush()
    avatar.artefact_id, avatar.outfit_names = art.id, ["skirt"]
    s.commit()
    print(avatar.id)
"""


def _log(msg: str) -> None:
    sys.stderr.write(f"[bench pose_load] {msg}\n")
    sys.stderr.flush()


def avatar_file() -> Path:
    """The bench's avatar (made once under .bench/)."""
    path = CACHE / f"avatar_{AVATAR_POINTS}.pt"
    if path.is_file():
        return path
    import torch

    from fite_core.avatar.train import train_avatar
    from fite_core.body.loaders import load_body
    from fite_core.synthetic import generate
    from fite_core.template.inputs import load_outfit_scans
    from testkit.stage2 import TINY_TRAIN, standin_template, with_steps

    synth = CACHE / "synth"
    if not (synth / "skirt" / "manifest.json").is_file():
        generate(synth, ["skirt"], frames=3, seed=0, config="test")
    torch.set_num_threads(1)
    d = synth / "skirt"
    body = load_body(d / "body.npz")
    result = train_avatar(
        [load_outfit_scans(d, body)], [standin_template(d, body, AVATAR_POINTS)], with_steps(TINY_TRAIN, 1), body
    )
    CACHE.mkdir(parents=True, exist_ok=True)
    return result.avatar.save(path)


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


class Service:
    """The API and one posing worker of ``code_root``'s code, as process groups."""

    def __init__(self, code_root: Path, tmp: Path) -> None:
        self.code_root = code_root
        self.tmp = tmp
        self.data_dir = tmp / "data"
        self.db_url = f"sqlite:///{self.data_dir / 'fite.db'}"
        self.queue = "pose" if 'POSE_QUEUE = "pose"' in (code_root / "api" / "queue.py").read_text() else "animate"
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.env = dict(os.environ)
        self.env.update(
            FITE_DATA_DIR=str(self.data_dir),
            REDIS_URL=REDIS_URL,
            DATABASE_URL=self.db_url,
            PYOPENGL_PLATFORM="osmesa",
            PYTHONPATH=str(code_root),
            FITE_RATE_LIMIT_PER_MIN="0",
            FITE_AUTH_MODE="keys",
        )
        self.procs: list[subprocess.Popen] = []

    def python(self, code: str, *args: str) -> str:
        out = subprocess.run(
            [sys.executable, "-c", code, *args], cwd=self.code_root, env=self.env, capture_output=True, text=True
        )
        if out.returncode:
            raise RuntimeError(out.stderr[-2000:])
        return out.stdout.strip().splitlines()[-1]

    def spawn(self, name: str, args: list[str]) -> subprocess.Popen:
        with (self.tmp / f"{name}.log").open("wb") as log:
            proc = subprocess.Popen(
                [sys.executable, *args],
                cwd=self.code_root,
                env=self.env,
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        self.procs.append(proc)
        return proc

    def start(self) -> str:
        self.data_dir.mkdir(parents=True, exist_ok=True)
        key = self.python(_SETUP, self.db_url)
        api = [
            "-m",
            "uvicorn",
            "--factory",
            "api.http.app:app_from_env",
            "--host",
            "127.0.0.1",
            "--port",
            str(self.port),
        ]
        self.spawn("api", [*api, "--log-level", "warning", "--no-access-log", "--workers", "1"])
        worker = [
            "-m",
            "celery",
            "-A",
            "worker.main",
            "worker",
            "-Q",
            self.queue,
            "--pool",
            "solo",
            "-n",
            "bench@%h",
            "--loglevel",
            "INFO",
        ]
        self.spawn("worker", [*worker, "--without-gossip", "--without-mingle", "--without-heartbeat"])
        self._wait(lambda: httpx.get(self.url + "/readyz", timeout=2).status_code == 200, "the API")
        self._wait(lambda: " ready." in (self.tmp / "worker.log").read_text(errors="replace"), "the worker")
        return key

    def _wait(self, ok: Any, what: str) -> None:
        deadline = time.monotonic() + READY_TIMEOUT_S
        while time.monotonic() < deadline:
            if any(p.poll() is not None for p in self.procs):
                raise RuntimeError(f"a child exited while waiting for {what}")
            try:
                if ok():
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.3)
        raise RuntimeError(f"{what} not ready within {READY_TIMEOUT_S:.0f} s")

    def stop(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        for p in self.procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()


def _level(url: str, headers: dict, avatar_id: str, subject_id: str, n: int, queue: str) -> dict:
    rng = np.random.default_rng(n)
    poses = np.zeros((POSES, 72))
    poses[:, 3:] = rng.normal(0.0, 0.15, (POSES, 69))
    body = {"outfit": "skirt", "poses": poses.tolist(), "encoding": "int16"}
    stop = threading.Event()
    answers: list[tuple[int, float]] = []
    lock = threading.Lock()

    def poser() -> None:
        with httpx.Client(base_url=url, headers=headers, timeout=120) as c:
            while not stop.is_set():
                t0 = time.perf_counter()
                retry_after = 0.0
                try:
                    r = c.post(f"/v1/avatars/{avatar_id}/pose", json=body)
                    status = r.status_code
                    retry_after = float(r.headers.get("Retry-After", 0)) if status == 503 else 0.0
                except httpx.HTTPError:
                    status = 0
                with lock:
                    answers.append((status, (time.perf_counter() - t0) * 1000))
                stop.wait(retry_after)  # a client honours Retry-After, as the API asks

    probes: list[float] = []
    probe_failed = 0
    threads = [threading.Thread(target=poser, daemon=True) for _ in range(n)]
    for t in threads:
        t.start()
    end = time.monotonic() + LEVEL_S
    with httpx.Client(base_url=url, headers=headers, timeout=PROBE_TIMEOUT_S) as c:
        while time.monotonic() < end:
            t0 = time.perf_counter()
            try:
                ok = c.get(f"/v1/subjects/{subject_id}").status_code == 200
            except httpx.HTTPError:
                ok = False
            probes.append((time.perf_counter() - t0) * 1000)
            probe_failed += not ok
            time.sleep(PROBE_INTERVAL_S)
    stop.set()
    for t in threads:
        t.join(timeout=150)
    client = redis.Redis.from_url(REDIS_URL)
    try:
        deadline = time.monotonic() + DRAIN_TIMEOUT_S
        while client.llen(queue) and time.monotonic() < deadline:
            time.sleep(0.5)
    finally:
        client.close()
    by_status: dict[str, int] = {}
    for status, _ in answers:
        by_status[str(status)] = by_status.get(str(status), 0) + 1
    ok_ms = [ms for status, ms in answers if status == 200]
    refused_ms = [ms for status, ms in answers if status == 503]
    return {
        "concurrent_pose_clients": n,
        "probe_p50_ms": round(_pct(probes, 50), 1),
        "probe_p99_ms": round(_pct(probes, 99), 1),
        "probe_max_ms": round(max(probes), 1) if probes else None,
        "probes": len(probes),
        "probes_failed": probe_failed,
        "pose_answers": by_status,
        "pose_200_p50_ms": round(_pct(ok_ms, 50), 1) if ok_ms else None,
        "pose_503_p50_ms": round(_pct(refused_ms, 50), 1) if refused_ms else None,
    }


def measure(code_root: Path, label: str) -> list[dict]:
    avatar = avatar_file()
    flush_redis()
    figures = []
    with tempfile.TemporaryDirectory(prefix="fite-bench-pose-") as tmp:
        service = Service(code_root, Path(tmp))
        try:
            key = service.start()
            headers = {"Authorization": f"Bearer {key}"}
            with httpx.Client(base_url=service.url, headers=headers, timeout=30) as c:
                subject = c.post("/v1/subjects", json={"name": "bench"}).json()["id"]
            avatar_id = service.python(_AVATAR, service.db_url, str(service.data_dir), subject, str(avatar))
            with httpx.Client(base_url=service.url, headers=headers, timeout=120) as c:  # the worker's cache warm
                c.post(f"/v1/avatars/{avatar_id}/pose", json={"outfit": "skirt", "poses": [[0.0] * 72]})
            for n in LEVELS:
                fig = _level(service.url, headers, avatar_id, subject, n, service.queue)
                fig = {"name": f"pose_load.{label}.n{n}", "code": label, "queue": service.queue, **fig}
                _log(json.dumps(fig))
                figures.append(fig)
        finally:
            service.stop()
            flush_redis()
    hurt = [f["concurrent_pose_clients"] for f in figures if f["probe_p99_ms"] > HURT_P99_MS]
    figures.append({"name": f"pose_load.{label}.first_hurting_n", "value": hurt[0] if hurt else None,
                    "hurt_p99_ms": HURT_P99_MS, "levels": list(LEVELS)})  # fmt: skip
    return figures


def run() -> list[dict]:
    return measure(ROOT, "this_tree")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--code-root", type=Path, default=ROOT, help="the checkout whose service is measured")
    parser.add_argument("--label", default=None, help="name of the figures (default: the folder's name)")
    ns = parser.parse_args()
    for figure in measure(ns.code_root.resolve(), ns.label or ns.code_root.resolve().name):
        sys.stdout.write(json.dumps(figure) + "\n")
