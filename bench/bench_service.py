"""Service figures on the real stack, started here on loopback: the API (uvicorn) and one Celery
worker per queue (``train``, ``animate``, ``pose``, ``--pool solo``) as child processes, a SQLite database in a
temporary FITE_DATA_DIR, and the machine's Redis (db ``service_stack.REDIS_DB``, flushed before and after).

1. Status polling: :data:`POLL_CLIENTS` asyncio clients (httpx.AsyncClient, one connection each)
   each GET ``/v1/jobs/{id}`` :data:`POLL_REQUESTS` times, back to back ("closed loop", the stress
   case: latency is then clients / throughput) and at one request per :data:`POLL_INTERVAL_S` each
   ("paced"); p50 / p99; the same against ``/healthz`` (the HTTP floor) and with ``--workers 2``;
   the server's and the clients' CPU time per request; and a breakdown of one request's server time
   measured in this process on the same SQLite file (database session, ``job_out``, pydantic, the
   whole ASGI call, its threadpool hand-offs and what one costs). Each client opens its connection
   with one uncounted request; the clock and the CPU readings start once all 50 are open (the API
   runs with a 60 s keep-alive so that none is closed meanwhile on a loaded machine). ``--runs N``
   repeats every polling figure N times in a row and adds the medians (``"run": "median"``, the
   values of each run, ``meets_target_every_run``); ``--only poll`` measures the polls alone, of a
   template job cancelled while queued, on an API without workers (no upload, training or posing).
   This process freezes its heap before each run (a full collection of what it imported stopped the
   clients' loop, a pause no user's client has) and reports its own longest collector pause in the
   run (``client_gc_pause_max_ms``): a latency figure is the server's only when that pause is small.
2. Upload of a ~200 MiB FITE scan npz (a synth scan resampled to :data:`BIG_SCAN_POINTS` points,
   cached under ``.bench/service/``), streamed by httpx from the file: MB/s over the whole request
   (validation included) and the API process's RSS before and at its peak (VmRSS sampled every
   20 ms, and VmHWM after resetting it), with (peak - before) / file size.
3. Enqueue to running with an idle train worker: template jobs (preset ``tiny``) created, watched
   at 10 ms until ``running``, then cancelled and waited for; ``started_at - created_at`` and the wall
   time from the POST's answer.
4. Posing one pose on demand with a warm pose worker (a ``tiny`` avatar trained through the
   API first; its template with :data:`TEMPLATE_STEPS` steps): p50 / p95 of :data:`POSE_SAMPLES` calls
   after :data:`POSE_WARMUP`, with the task's own run time from the pose worker's log.

Every child is stopped (and the Redis db flushed) whatever happens. The child processes' logs go to
files in the temporary folder, never to this process's stdout (which carries the JSON figures).
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import json
import os
import re
import statistics
import sys
import tempfile
import threading
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

import anyio.to_thread
import httpx
import numpy as np

from bench.service_stack import AUTH, REDIS_URL, Child, Stack, cpu_seconds, flush_redis, proc_status_kib

CACHE = Path(__file__).resolve().parents[1] / ".bench" / "service"
# Template steps: posing cost depends on the avatar's sizes (the tiny preset's), not on how well it is
# trained; 20 steps keep the template job at ~20-40 s instead of the preset's 150 (~2 min on a busy box).
TEMPLATE_STEPS = 20
JOB_TIMEOUT_S = 300.0

POLL_CLIENTS = 50
POLL_REQUESTS = 40
POLL_INTERVAL_S = 0.5  # paced: 50 clients at 2 Hz, 100 requests/s offered
POLL_P99_TARGET_MS = 25.0
BREAKDOWN_REPEATS = 400

BIG_SCAN_POINTS = 8_700_000  # 24 bytes a point: ~200 MiB
BIG_SCAN_CHUNK = 1_000_000
RSS_SAMPLE_S = 0.02
RSS_RATIO_TARGET = 2.0

ENQUEUE_SAMPLES = 6
ENQUEUE_POLL_S = 0.01
ENQUEUE_TARGET_S = 1.0

POSE_WARMUP = 3
POSE_SAMPLES = 30
POSE_P50_TARGET_MS = 500.0
POSE_ANGLE_SD = 0.15

MIB = 1024 * 1024


# ---------------------------------------------------------------------------------------------- data


def _synth_root() -> Path:
    """`fite synth` skirt data (6 frames: 3 train + 3 test scans), made once under .bench/."""
    from fite_core.synthetic import generate

    root = CACHE / "synth"
    if not (root / "skirt" / "manifest.json").is_file():
        generate(root, ["skirt"], frames=6, seed=0)
    return root


def _big_scan(synth: Path) -> Path:
    """A valid FITE scan npz of ~200 MiB: a synth scan's mesh and fit with BIG_SCAN_POINTS surface samples."""
    from fite_core.data import load_scan
    from fite_core.data.sampling import sample_surface

    path = CACHE / f"scan_{BIG_SCAN_POINTS}.npz"
    marker = path.with_suffix(".ok")
    if path.is_file() and marker.is_file() and marker.read_text() == str(path.stat().st_size):
        return path
    src = np.load(synth / "skirt" / "train" / "frame_0002.npz")
    v, f = src["scan_v"].astype(np.float64), src["scan_f"]
    points = np.empty((BIG_SCAN_POINTS, 3), np.float32)
    normals = np.empty((BIG_SCAN_POINTS, 3), np.float32)
    for i, start in enumerate(range(0, BIG_SCAN_POINTS, BIG_SCAN_CHUNK)):
        n = min(BIG_SCAN_CHUNK, BIG_SCAN_POINTS - start)
        s = sample_surface(v, f, n, seed=i)
        points[start : start + n], normals[start : start + n] = s.points, s.normals
    tmp = path.with_name(path.stem + ".tmp.npz")
    arrays = {k: src[k] for k in src.files if k not in ("scan_pc", "scan_n")}
    np.savez(tmp, **arrays, scan_pc=points, scan_n=normals)
    del points, normals
    load_scan(tmp)  # the service's own reader must accept it
    os.replace(tmp, path)
    marker.write_text(str(path.stat().st_size))
    return path


# ---------------------------------------------------------------------------------------------- helpers


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q))


def _fig(name: str, value: float, unit: str, samples: int, target: float | None = None, **extra: Any) -> dict:
    fig: dict[str, Any] = {"name": f"service.{name}", "value": round(value, 3), "unit": unit, "samples": samples}
    fig["loadavg_1m"] = round(os.getloadavg()[0], 2)  # the machine is shared: how busy it was just then
    if target is not None:
        fig["target"] = target
        fig["meets_target"] = bool(value <= target)
    return {**fig, **extra}


def _ok(r: httpx.Response) -> Any:
    if r.status_code >= 400:
        raise RuntimeError(f"{r.request.method} {r.request.url.path}: HTTP {r.status_code}: {r.text[:500]}")
    return r.json() if r.headers.get("content-type", "").startswith(("application/json", "application/problem")) else r


def _wait_job(c: httpx.Client, job_id: str, poll_s: float = 0.5, timeout_s: float = JOB_TIMEOUT_S) -> dict:
    deadline = time.monotonic() + timeout_s
    while True:
        job = _ok(c.get(f"/v1/jobs/{job_id}"))
        if job["state"] in ("succeeded", "failed", "cancelled"):
            return job
        if time.monotonic() > deadline:
            raise TimeoutError(f"job {job_id} still {job['state']} after {timeout_s:.0f} s")
        time.sleep(poll_s)


def _upload_small(c: httpx.Client, outfit_id: str, path: Path) -> None:
    with path.open("rb") as f:
        _ok(c.post(f"/v1/outfits/{outfit_id}/scans", files={"file": (path.name, f)}, data={"split": "train"}))


def _ts(text: str) -> datetime:
    return datetime.fromisoformat(text)


# ---------------------------------------------------------------------------------------------- 1. polling


@dataclass(frozen=True)
class PollRun:
    latencies_s: list[float]
    wall_s: float  # from the start signal to the last answer
    server_cpu_s: float  # of the API's processes over the same span
    client_cpu_s: float


async def _poll_clients(url: str, pid: int, path: str, clients: int, count: int, interval_s: float) -> PollRun:
    """``clients`` connections each polling ``path`` ``count`` times; the clock and the CPU readings start
    once every client holds an open connection (opened by one uncounted request each)."""
    latencies: list[float] = []
    errors: list[str] = []
    connected = 0
    all_connected, start = asyncio.Event(), asyncio.Event()

    async def client(i: int) -> None:
        nonlocal connected
        async with httpx.AsyncClient(base_url=url, timeout=30, headers=AUTH) as c:
            await c.get(path)  # opens the connection (not counted)
            connected += 1
            if connected == clients:
                all_connected.set()
            await start.wait()
            t_first = time.perf_counter() + interval_s * i / clients
            for k in range(count):
                if interval_s:
                    await asyncio.sleep(max(0.0, t_first + k * interval_s - time.perf_counter()))
                t0 = time.perf_counter()
                r = await c.get(path)
                latencies.append(time.perf_counter() - t0)
                if r.status_code != 200:
                    errors.append(f"HTTP {r.status_code}")

    tasks = [asyncio.create_task(client(i)) for i in range(clients)]
    await asyncio.wait_for(all_connected.wait(), timeout=60)  # within uvicorn's keep-alive (5 s) of the first
    cpu0, client0, t0 = cpu_seconds(pid), time.process_time(), time.perf_counter()
    start.set()
    await asyncio.gather(*tasks)
    wall = time.perf_counter() - t0
    if errors:
        raise RuntimeError(f"{len(errors)} polls failed, e.g. {errors[0]}")
    return PollRun(latencies, wall, cpu_seconds(pid) - cpu0, time.process_time() - client0)


class _GcPauses:
    """This process's cyclic-collector pauses (ms) while installed: the clients' clock runs through them."""

    def __init__(self) -> None:
        self.ms: list[float] = []
        self._t0 = 0.0

    def __call__(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._t0 = time.perf_counter()
        else:
            self.ms.append((time.perf_counter() - self._t0) * 1000)

    def __enter__(self) -> _GcPauses:
        gc.callbacks.append(self)
        return self

    def __exit__(self, *exc: object) -> None:
        gc.callbacks.remove(self)


def _poll_figures(label: str, url: str, pid: int, path: str, interval_s: float, target: float | None) -> list[dict]:
    # The clients run in this process, which holds what the data and the breakdown imported (the app, torch:
    # ~500,000 objects). Its own full collection (every ~3 runs of 2,000 polls) paused the clients' event loop
    # for 0.1-0.3 s, and every poll in flight counted the pause as latency: a stall no user's client has (a
    # poller holds a small heap). Frozen here, this process's collections scan only what the runs allocate.
    gc.collect()
    gc.freeze()
    with _GcPauses() as pauses:
        run = asyncio.run(_poll_clients(url, pid, path, POLL_CLIENTS, POLL_REQUESTS, interval_s))
    n = len(run.latencies_s)
    extra = {
        "clients": POLL_CLIENTS,
        "requests_per_client": POLL_REQUESTS,
        "interval_s": interval_s or None,
        "throughput_rps": round(n / run.wall_s, 1),
        "server_cpu_ms_per_request": round(run.server_cpu_s * 1000 / n, 3),
        "client_cpu_ms_per_request": round(run.client_cpu_s * 1000 / n, 3),
        "client_gc_pause_max_ms": round(max(pauses.ms, default=0.0), 2),  # the measuring process's own pauses
    }
    ms = [x * 1000 for x in run.latencies_s]
    figures = [
        _fig(f"{label}.p50_ms", _pct(ms, 50), "ms", n, target, **extra),
        _fig(f"{label}.p99_ms", _pct(ms, 99), "ms", n, target, **extra),
    ]
    for fig in figures:  # as they come: a later failure keeps them in the log
        _log(json.dumps(fig))
    return figures


def _poll_runs(
    label: str, url: str, pid: int, path: str, interval_s: float, target: float | None, runs: int, **tags: Any
) -> list[dict]:
    """:func:`_poll_figures` ``runs`` times in a row: with one run its figures; with more, each run's
    figures (``run``: 1, 2, ...) and then their medians (``run``: ``"median"``, the values of every run
    beside, and ``meets_target_every_run``)."""
    per_run = [[{**f, **tags} for f in _poll_figures(label, url, pid, path, interval_s, target)] for _ in range(runs)]
    if runs == 1:
        return per_run[0]
    out = [{**f, "run": k} for k, figs in enumerate(per_run, 1) for f in figs]
    for i, first in enumerate(per_run[0]):
        values = [figs[i]["value"] for figs in per_run]
        cpu = [figs[i]["server_cpu_ms_per_request"] for figs in per_run]
        median = {
            **first,
            "value": round(statistics.median(values), 3),
            "run": "median",
            "runs": runs,
            "values": values,
            "server_cpu_ms_per_request": round(statistics.median(cpu), 3),
            "server_cpu_ms_per_request_values": cpu,
            "throughput_rps": round(statistics.median(figs[i]["throughput_rps"] for figs in per_run), 1),
            "client_gc_pause_max_ms": max(figs[i]["client_gc_pause_max_ms"] for figs in per_run),
            "loadavg_1m": round(os.getloadavg()[0], 2),
        }
        if target is not None:
            median["meets_target"] = bool(median["value"] <= target)
            median["meets_target_every_run"] = all(v <= target for v in values)
        out.append(median)
    return out


def _poll_section(stack: Stack, url: str, pid: int, job_id: str, runs: int, **tags: Any) -> list[dict]:
    """Status polls of ``job_id`` (and /healthz) with the running 1-process API at ``url``, the breakdown
    of one request in this process, and the same polls with a 2-process API started here."""
    job_path = f"/v1/jobs/{job_id}"
    figures: list[dict] = []
    figures += _poll_runs("status_poll.w1.closed_loop", url, pid, job_path, 0.0, POLL_P99_TARGET_MS, runs, **tags)
    figures += _poll_runs("status_poll.w1.paced", url, pid, job_path, POLL_INTERVAL_S, POLL_P99_TARGET_MS, runs, **tags)
    figures += _poll_runs("healthz_poll.w1.closed_loop", url, pid, "/healthz", 0.0, None, runs)
    figures.append(_fig("status_poll.server_breakdown.asgi_get_job_us", 0, "us", BREAKDOWN_REPEATS, **tags))
    figures[-1].update(_breakdown(stack, job_id))
    figures[-1]["value"] = figures[-1]["asgi_get_job_us"]

    api2, url2 = stack.start_api(workers=2)
    try:
        pid2 = api2.popen.pid
        figures += _poll_runs("status_poll.w2.closed_loop", url2, pid2, job_path, 0.0, POLL_P99_TARGET_MS, runs, **tags)
        figures += _poll_runs(
            "status_poll.w2.paced", url2, pid2, job_path, POLL_INTERVAL_S, POLL_P99_TARGET_MS, runs, **tags
        )
    finally:
        stack.stop(api2)
    return figures


def _median_us(fn: Callable[[], object], repeats: int = BREAKDOWN_REPEATS) -> float:
    for _ in range(20):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e6


async def _amedian_us(fn: Callable[[], Awaitable[object]], repeats: int = BREAKDOWN_REPEATS) -> float:
    """The median wall time of ``await fn()``, every call in one run of the event loop (anyio's worker
    threads live as long as the loop's run: one ``run_until_complete`` per call would start a thread each time)."""
    for _ in range(20):
        await fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        await fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e6


async def _acpu_us(fn: Callable[[], Awaitable[object]], repeats: int = BREAKDOWN_REPEATS) -> float:
    """CPU time of this process (every thread) per ``await fn()``."""
    for _ in range(20):
        await fn()
    c0 = time.process_time()
    for _ in range(repeats):
        await fn()
    return (time.process_time() - c0) / repeats * 1e6


def _breakdown(stack: Stack, job_id: str) -> dict:
    """One status request's server time, piece by piece, in this process (same SQLite file)."""
    from pydantic import TypeAdapter

    from api.core.db.models import Job
    from api.core.services import Services
    from api.core.settings import Settings
    from api.http.app import create_app
    from api.http.jobs import job_out
    from api.http.schemas.jobs import JobOut

    services = Services.from_settings(
        Settings(
            data_dir=stack.data_dir,
            database_url=stack.db_url,
            redis_url=REDIS_URL,
            auth_mode="keys",
            rate_limit_per_min=0,  # as the served API runs here (Stack's environment): no Redis call per request
        )
    )
    try:
        app = create_app(services=services)

        def session_get() -> Job:
            with services.db.session() as s:
                return s.get(Job, job_id)

        job = session_get()
        out = job_out(job)
        adapter = TypeAdapter(JobOut)

        def pydantic_round() -> bytes:
            return adapter.dump_json(adapter.validate_python(out, from_attributes=True))

        def asgi(path: str) -> Callable[[], Awaitable[None]]:
            scope = {
                "type": "http",
                "asgi": {"version": "3.0"},
                "http_version": "1.1",
                "method": "GET",
                "scheme": "http",
                "path": path,
                "raw_path": path.encode(),
                "query_string": b"",
                "root_path": "",
                "headers": [(b"host", b"127.0.0.1"), (b"authorization", AUTH["Authorization"].encode())],
                "client": ("127.0.0.1", 50000),
                "server": ("127.0.0.1", 80),
            }

            async def receive() -> dict:
                return {"type": "http.request", "body": b"", "more_body": False}

            async def send(message: dict) -> None:
                if message["type"] == "http.response.start" and message["status"] != 200:
                    raise RuntimeError(f"{path}: HTTP {message['status']}")

            return lambda: app(dict(scope), receive, send)

        async def hop() -> None:
            await anyio.to_thread.run_sync(int)

        async def measure() -> dict[str, float]:
            job_path = f"/v1/jobs/{job_id}"
            return {
                "asgi_get_job_us": await _amedian_us(asgi(job_path)),
                "asgi_get_job_cpu_us": await _acpu_us(asgi(job_path)),
                "asgi_healthz_us": await _amedian_us(asgi("/healthz")),
                "threadpool_hop_us": await _amedian_us(hop),
                "threadpool_hop_cpu_us": await _acpu_us(hop),
                "threadpool_hops_get_job": await _count_hops(asgi(job_path)),
                "threadpool_hops_healthz": await _count_hops(asgi("/healthz")),
            }

        parts = {
            "db_session_get_us": _median_us(session_get),
            "job_out_us": _median_us(lambda: job_out(job)),
            "pydantic_validate_dump_us": _median_us(pydantic_round),
        }
        loop = asyncio.new_event_loop()
        try:
            parts.update(loop.run_until_complete(measure()))
        finally:
            loop.close()
    finally:
        services.close()
    return {k: (v if k.startswith("threadpool_hops") else round(v, 1)) for k, v in parts.items()}


async def _count_hops(call: Callable[[], Awaitable[None]]) -> int:
    """How many times one request hands work to the threadpool (sync dependencies, sync endpoints,
    the response validation of a sync endpoint: Starlette/FastAPI call ``anyio.to_thread.run_sync``)."""
    original = anyio.to_thread.run_sync
    count = 0

    async def counting(*args: Any, **kwargs: Any) -> Any:
        nonlocal count
        count += 1
        return await original(*args, **kwargs)

    anyio.to_thread.run_sync = counting  # type: ignore[assignment]
    try:
        await call()
    finally:
        anyio.to_thread.run_sync = original  # type: ignore[assignment]
    return count


# ---------------------------------------------------------------------------------------------- 2. upload


class _TimedFile:
    """A read-only file that remembers when its last byte was read (the body is then sent)."""

    def __init__(self, path: Path) -> None:
        self._f = path.open("rb")
        self.size = path.stat().st_size
        self.done_at: float | None = None

    def read(self, n: int = -1) -> bytes:
        data = self._f.read(n)
        if self._f.tell() >= self.size and self.done_at is None:
            self.done_at = time.perf_counter()
        return data

    def seek(self, *args: int) -> int:
        return self._f.seek(*args)

    def tell(self) -> int:
        return self._f.tell()

    def fileno(self) -> int:
        return self._f.fileno()

    def close(self) -> None:
        self._f.close()


class _RssSampler(threading.Thread):
    def __init__(self, pid: int) -> None:
        super().__init__(daemon=True)
        self.pid = pid
        self.peak_kib = 0
        self.series: list[tuple[float, int]] = []
        self._halt = threading.Event()

    def run(self) -> None:
        while not self._halt.is_set():
            kib = proc_status_kib(self.pid, "VmRSS")
            self.peak_kib = max(self.peak_kib, kib)
            self.series.append((time.perf_counter(), kib))
            self._halt.wait(RSS_SAMPLE_S)

    def stop(self) -> None:
        self._halt.set()
        self.join()

    def peak_until(self, t: float) -> int:
        return max((kib for ts, kib in self.series if ts <= t), default=0)


def _upload_figures(c: httpx.Client, pid: int, outfit_id: str, path: Path) -> list[dict]:
    before_kib = proc_status_kib(pid, "VmRSS")
    try:  # reset VmHWM to the current RSS (Linux: "5" to clear_refs), so VmHWM is this upload's peak
        Path(f"/proc/{pid}/clear_refs").write_text("5")
        hwm_reset = True
    except OSError:
        hwm_reset = False
    sampler = _RssSampler(pid)
    sampler.start()
    body = _TimedFile(path)
    try:
        t0 = time.perf_counter()
        r = c.post(
            f"/v1/outfits/{outfit_id}/scans",
            files={"file": (path.name, body, "application/octet-stream")},
            data={"split": "train"},
            timeout=600,
        )
        total = time.perf_counter() - t0
    finally:
        body.close()
        sampler.stop()
    scans = _ok(r)["scans"]
    hwm_kib = proc_status_kib(pid, "VmHWM")
    peak_kib = max(sampler.peak_kib, hwm_kib) if hwm_reset else sampler.peak_kib
    size_mib = body.size / MIB
    sent = (body.done_at or t0 + total) - t0
    common = {
        "file_mib": round(size_mib, 1),
        "points": scans[0]["summary"]["points"],
        "send_s": round(sent, 2),
        "after_send_s": round(total - sent, 2),
        "total_s": round(total, 2),
    }
    rss = {
        "rss_before_mib": round(before_kib / 1024, 1),
        "rss_peak_mib": round(peak_kib / 1024, 1),
        "rss_peak_sampled_mib": round(sampler.peak_kib / 1024, 1),
        "vmhwm_mib": round(hwm_kib / 1024, 1) if hwm_reset else None,
        "rss_peak_while_receiving_mib": round(sampler.peak_until(t0 + sent) / 1024, 1),
        "rss_samples": len(sampler.series),
        **common,
    }
    delta = (peak_kib - before_kib) / 1024
    return [
        _fig("upload_200mib.throughput_mib_s", size_mib / total, "MiB/s", 1, None, **common),
        _fig("upload_200mib.peak_rss_mib", peak_kib / 1024, "MiB", 1, None, **rss),
        _fig("upload_200mib.rss_growth_over_file_size", delta / size_mib, "x", 1, RSS_RATIO_TARGET, **rss),
    ]


# ---------------------------------------------------------------------------------------------- 3. enqueue


def _enqueue_figures(c: httpx.Client, outfit_id: str) -> list[dict]:
    rows, walls, posts, seen = [], [], [], []
    for _ in range(ENQUEUE_SAMPLES):
        time.sleep(0.5)  # the worker is back waiting on the queue
        t0 = time.perf_counter()
        job = _ok(c.post(f"/v1/outfits/{outfit_id}/template-jobs", json={"preset": "tiny"}))
        t_resp = time.perf_counter()
        deadline = t_resp + 60
        while job["state"] == "queued" and time.perf_counter() < deadline:
            time.sleep(ENQUEUE_POLL_S)
            job = _ok(c.get(f"/v1/jobs/{job['id']}"))
        t_run = time.perf_counter()
        _ok(c.post(f"/v1/jobs/{job['id']}/cancel"))
        end = _wait_job(c, job["id"], poll_s=0.1)
        if end["started_at"] is None:
            raise RuntimeError(f"job {job['id']} never started ({end['state']})")
        seen.append(job["state"])
        posts.append(t_resp - t0)
        walls.append(t_run - t_resp)
        rows.append((_ts(end["started_at"]) - _ts(end["created_at"])).total_seconds())
    extra = {"states_seen": sorted(set(seen)), "post_ms_median": round(statistics.median(posts) * 1000, 1)}
    return [
        _fig("enqueue_to_running.row_s.median", statistics.median(rows), "s", len(rows), ENQUEUE_TARGET_S,
             max_s=round(max(rows), 3), **extra),
        _fig("enqueue_to_running.wall_s.median", statistics.median(walls), "s", len(walls), ENQUEUE_TARGET_S,
             max_s=round(max(walls), 3), poll_s=ENQUEUE_POLL_S, **extra),
    ]  # fmt: skip


# ---------------------------------------------------------------------------------------------- 4. posing


def _task_seconds(worker: Child, task: str) -> list[float]:
    """Run times of ``task`` as the worker logged them ("Task NAME[id] succeeded in 0.02s")."""
    pattern = re.compile(re.escape(task) + r"\[[^\]]+\] succeeded in ([0-9.]+)s")
    return [float(x) for x in pattern.findall(worker.log.read_text(errors="replace"))]


def _pose_figures(c: httpx.Client, avatar_id: str, outfit: str, worker: Child) -> list[dict]:
    rng = np.random.default_rng(0)
    times, sizes = [], set()
    for i in range(POSE_WARMUP + POSE_SAMPLES):
        pose = np.zeros(72)
        pose[3:] = rng.normal(0.0, POSE_ANGLE_SD, 69)
        t0 = time.perf_counter()
        r = c.post(f"/v1/avatars/{avatar_id}/pose", json={"outfit": outfit, "poses": [pose.tolist()]})
        dt = time.perf_counter() - t0
        _ok(r)
        sizes.add(len(r.content))
        if i >= POSE_WARMUP:
            times.append(dt * 1000)
    time.sleep(0.5)  # the worker's log lines
    in_worker = [x * 1000 for x in _task_seconds(worker, "fite.pose")[-POSE_SAMPLES:]]
    extra = {
        "warmup": POSE_WARMUP,
        "response_bytes": sorted(sizes),
        "worker_task_ms_p50": round(_pct(in_worker, 50), 1) if in_worker else None,
        "worker_task_ms_p95": round(_pct(in_worker, 95), 1) if in_worker else None,
    }
    return [
        _fig("pose_one.p50_ms", _pct(times, 50), "ms", len(times), POSE_P50_TARGET_MS, **extra),
        _fig("pose_one.p95_ms", _pct(times, 95), "ms", len(times), None, **extra),
    ]


# ---------------------------------------------------------------------------------------------- run


def _log(msg: str) -> None:
    sys.stderr.write(f"[bench service] {msg}\n")
    sys.stderr.flush()


SECTIONS = ("all", "poll")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``python -m bench service`` (bench/__main__.py passes them to :func:`run`)."""
    parser.add_argument(
        "--runs", type=int, default=1, help="run each polling figure this many times in a row: each run and the median"
    )
    parser.add_argument(
        "--only",
        choices=SECTIONS,
        default="all",
        help="'poll': only the status polls (of a cancelled job, on an API without workers: no upload, training "
        "or posing)",
    )


def run(runs: int = 1, only: str = "all") -> list[dict]:
    if runs < 1:
        raise ValueError(f"--runs {runs}; accepted: a whole number of at least 1")
    if only not in SECTIONS:
        raise ValueError(f"--only {only!r}; accepted: one of {', '.join(SECTIONS)}")
    t_data = time.perf_counter()
    synth = _synth_root()
    big = _big_scan(synth) if only == "all" else None
    figures: list[dict] = []
    _log(f"data ready in {time.perf_counter() - t_data:.1f} s")
    flush_redis()
    with tempfile.TemporaryDirectory(prefix="fite-bench-service-") as tmp:
        stack = Stack(Path(tmp))
        try:
            stack.prepare()
            if big is None:
                api, url = stack.start_api(workers=1)
                with httpx.Client(base_url=url, timeout=120, headers=AUTH) as c:
                    figures += _poll_only(stack, c, url, api.popen.pid, synth, runs)
            else:
                train = stack.start_worker("train")
                animate = stack.start_worker("animate")
                pose = stack.start_worker("pose")
                api, url = stack.start_api(workers=1)
                with httpx.Client(base_url=url, timeout=120, headers=AUTH) as c:
                    figures += _scenario(stack, c, url, api.popen.pid, synth, big, (train, animate, pose), runs)
        finally:
            stack.stop_all()
            flush_redis()
    return figures


def _poll_only(stack: Stack, c: httpx.Client, url: str, pid: int, synth: Path, runs: int) -> list[dict]:
    """The polling figures alone: a template job made and cancelled while queued (no worker runs) is polled."""
    subject = _ok(c.post("/v1/subjects", json={"name": "bench", "body": "default"}))
    outfit = _ok(c.post(f"/v1/subjects/{subject['id']}/outfits", json={"name": "skirt"}))["id"]
    for path in sorted((synth / "skirt" / "train").glob("*.npz")):
        _upload_small(c, outfit, path)
    job = _ok(c.post(f"/v1/outfits/{outfit}/template-jobs", json={"preset": "tiny", "steps": TEMPLATE_STEPS}))
    done = _ok(c.post(f"/v1/jobs/{job['id']}/cancel"))
    if done["state"] != "cancelled":
        raise RuntimeError(f"the queued job is {done['state']} after its cancellation")
    _log("polling a cancelled job")
    return _poll_section(stack, url, pid, job["id"], runs, job_state="cancelled")


def _scenario(
    stack: Stack,
    c: httpx.Client,
    url: str,
    pid: int,
    synth: Path,
    big: Path,
    workers: tuple[Child, Child, Child],
    runs: int = 1,
) -> list[dict]:
    figures: list[dict] = []
    subject = _ok(c.post("/v1/subjects", json={"name": "bench", "body": "default"}))
    outfits = {
        n: _ok(c.post(f"/v1/subjects/{subject['id']}/outfits", json={"name": n}))["id"]
        for n in ("skirt", "probe", "big")
    }
    train_files = sorted((synth / "skirt" / "train").glob("*.npz"))
    for path in train_files:
        _upload_small(c, outfits["skirt"], path)
    for path in train_files[:2]:
        _upload_small(c, outfits["probe"], path)

    _log("uploading the 200 MiB scan")
    figures += _upload_figures(c, pid, outfits["big"], big)

    for w in workers:
        stack.wait_worker(w)
    t0 = time.perf_counter()
    body = {"preset": "tiny", "steps": TEMPLATE_STEPS}
    template_job = _ok(c.post(f"/v1/outfits/{outfits['skirt']}/template-jobs", json=body))
    done = _wait_job(c, template_job["id"])
    if done["state"] != "succeeded":
        raise RuntimeError(f"template job {done['state']}: {done.get('error')}")
    train_s = done["result"].get("train_seconds")
    figures.append(_fig("setup.template_tiny_job_s", time.perf_counter() - t0, "s", 1, steps=TEMPLATE_STEPS,
                        train_seconds=train_s))  # fmt: skip
    _log("template trained; polling")
    figures += _poll_section(stack, url, pid, template_job["id"], runs, job_state="succeeded")

    _log("enqueue-to-running samples")
    figures += _enqueue_figures(c, outfits["probe"])

    t0 = time.perf_counter()
    body = {"subject_id": subject["id"], "outfit_ids": [outfits["skirt"]], "name": "bench", "preset": "tiny"}
    avatar_job = _ok(c.post("/v1/avatars", json=body))
    done = _wait_job(c, avatar_job["id"])
    if done["state"] != "succeeded":
        raise RuntimeError(f"avatar job {done['state']}: {done.get('error')}")
    figures.append(_fig("setup.avatar_tiny_job_s", time.perf_counter() - t0, "s", 1))
    avatar = _ok(c.get(f"/v1/avatars/{done['target_id']}"))
    _log("avatar trained; posing")
    figures += _pose_figures(c, avatar["id"], avatar["outfits"][0], workers[2])
    return figures


if __name__ == "__main__":
    _parser = argparse.ArgumentParser(prog="python -m bench.bench_service")
    add_arguments(_parser)
    for fig in run(**vars(_parser.parse_args())):
        sys.stdout.write(json.dumps(fig) + "\n")
