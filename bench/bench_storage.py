"""The artefact stores and /metrics: put and read throughput of a 200 MiB file on the local store and
on an S3 store (moto's server on loopback, a subprocess: boto3 over HTTP as against any S3
server; moto keeps objects in its own memory), the cold and warm ``local_path`` of the S3 store,
and the time of one ``/metrics`` scrape's service part (Redis LLEN + job rows) with 0, 1000 and
10000 job rows in SQLite.

Run: ``python -m bench storage`` (REDIS_URL, default redis://127.0.0.1:6379/0: only LLEN is read).
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from datetime import timedelta
from pathlib import Path

import numpy as np

from bench.timing import median_seconds
from testkit.ports import free_port

MIB = 1 << 20
SIZE_MB = 200


def _moto(log: Path) -> tuple[subprocess.Popen, str]:
    port = free_port()
    exe = shutil.which("moto_server", path=str(Path(sys.executable).parent)) or "moto_server"
    with open(log, "ab") as out:
        proc = subprocess.Popen([exe, "-H", "127.0.0.1", "-p", str(port)], stdout=out, stderr=subprocess.STDOUT)
    for _ in range(300):
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return proc, f"http://127.0.0.1:{port}"
        except OSError:
            time.sleep(0.1)
    proc.kill()
    raise RuntimeError("moto_server did not start")


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def _store_figures(tmp: Path) -> list[dict]:
    import boto3

    from api.core.storage import LocalStore, S3Store, file_sha256

    os.environ.setdefault("AWS_ACCESS_KEY_ID", "bench")
    os.environ.setdefault("AWS_SECRET_ACCESS_KEY", "bench")
    src = tmp / "big.bin"
    src.write_bytes(np.random.default_rng(0).bytes(SIZE_MB * MIB))
    sha = file_sha256(src)
    figures = []
    local = LocalStore(tmp / "local")
    t_put = _timed(lambda: local.put_file("avatars/x/big.pt", src))
    t_read = _timed(lambda: file_sha256(local.local_path("avatars/x/big.pt")))
    figures.append({"name": "storage.local.put_200mb", "seconds": round(t_put, 3), "mb_s": round(SIZE_MB / t_put, 1)})
    figures.append({"name": "storage.local.local_path_and_sha_200mb", "seconds": round(t_read, 3)})
    proc, url = _moto(tmp / "moto.log")
    try:
        boto3.session.Session().client("s3", endpoint_url=url, region_name="us-east-1").create_bucket(Bucket="bench")
        s3 = S3Store("bench", endpoint_url=url, region="us-east-1", cache_dir=tmp / "cache")
        t_put = _timed(lambda: s3.put_file("avatars/x/big.pt", src))
        t_cold = _timed(lambda: s3.local_path("avatars/x/big.pt"))
        assert file_sha256(s3.local_path("avatars/x/big.pt")) == sha
        t_warm = median_seconds(lambda: s3.local_path("avatars/x/big.pt"), repeats=20)
        s3.put_bytes("frames/f.ply", b"x" * 100_000)
        t_small_warm = median_seconds(lambda: s3.local_path("frames/f.ply"), repeats=50)
        figures += [
            {
                "name": "storage.s3_moto.put_200mb_multipart",
                "seconds": round(t_put, 3),
                "mb_s": round(SIZE_MB / t_put, 1),
            },
            {
                "name": "storage.s3_moto.local_path_cold_200mb",
                "seconds": round(t_cold, 3),
                "mb_s": round(SIZE_MB / t_cold, 1),
                "note": "download (parallel ranged GETs) + size and sha256 check + rename",
            },
            {"name": "storage.s3_moto.local_path_warm", "ms": round(t_warm * 1000, 2), "note": "one HEAD"},
            {"name": "storage.s3_moto.local_path_warm_small", "ms": round(t_small_warm * 1000, 2)},
        ]
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    return figures


def _metrics_figures(tmp: Path) -> list[dict]:
    from api.core.db.migrate import upgrade
    from api.core.db.models import Job, utcnow
    from api.core.services import Services
    from api.core.settings import Settings
    from api.http.metrics import render

    url = f"sqlite:///{tmp / 'fite.db'}"
    upgrade(url)
    redis_url = os.environ.get("REDIS_URL", "redis://127.0.0.1:6379/0")
    services = Services.from_settings(Settings(data_dir=tmp / "data", database_url=url, redis_url=redis_url))
    figures = []
    done = 0
    try:
        for total in (0, 1000, 10000):
            with services.db.transaction() as s:
                now = utcnow()
                for i in range(done, total):
                    start = now - timedelta(seconds=100 + i % 500)
                    s.add(Job(tenant_id="local", kind=("template", "avatar", "animation")[i % 3], state="succeeded",
                              target_id="x", created_at=start, started_at=start, finished_at=now))  # fmt: skip
            done = total
            t = median_seconds(lambda: render(services), repeats=5)
            figures.append({"name": f"metrics.scrape_service_part.{total}_jobs", "ms": round(t * 1000, 1)})
    finally:
        services.close()
    return figures


def run() -> list[dict]:
    with tempfile.TemporaryDirectory(prefix="fite-bench-storage-") as tmp:
        figures = _store_figures(Path(tmp))
        figures += _metrics_figures(Path(tmp))
    return figures
