"""The service's processes for the service benchmark (bench_service.py): the API (uvicorn) and Celery
workers as child processes on loopback sharing a temporary data dir, a SQLite file and a Redis db
(:data:`REDIS_DB`), started and stopped (process groups) with their logs in files; and the /proc
readings the benchmark takes of them (RSS, CPU time of a process tree)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import redis

from api.serve import api_args, worker_args
from testkit.ports import free_port

# 15: above the test suite's databases (9 and 10, plus 2 per xdist worker: 11 and 12 under `make test`),
# so that a benchmark run beside the tests never flushes theirs; FITE_BENCH_REDIS_DB changes it
REDIS_DB = int(os.environ.get("FITE_BENCH_REDIS_DB", "15"))
REDIS_URL = f"redis://127.0.0.1:6379/{REDIS_DB}"
SKINNING_RESOLUTION = 32
READY_TIMEOUT_S = 120.0
STOP_TIMEOUT_S = 15.0
KEEP_ALIVE_S = 60

AUTH: dict[str, str] = {}  # the Authorization header of the bench's API key (made by Stack.prepare)


def proc_status_kib(pid: int, key: str) -> int:
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith(key + ":"):
                return int(line.split()[1])
    raise KeyError(key)


def descendants(pid: int) -> list[int]:
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as fh:
                    ppid = int(fh.read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(entry))
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        todo.extend(children.get(p, []))
    return out


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of ``pid`` and its descendants (the live ones)."""
    total = 0
    for p in descendants(pid):
        try:
            with open(f"/proc/{p}/stat") as fh:
                fields = fh.read().rsplit(")", 1)[1].split()
            total += int(fields[11]) + int(fields[12])
        except (OSError, IndexError, ValueError):
            continue
    return total / os.sysconf("SC_CLK_TCK")


@dataclass
class Child:
    name: str
    popen: subprocess.Popen
    log: Path

    def tail(self, lines: int = 30) -> str:
        try:
            return "\n".join(self.log.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""


@dataclass
class Stack:
    """The service's processes on loopback, sharing a data dir, a SQLite file and a Redis db."""

    root: Path
    children: list[Child] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.data_dir = self.root / "data"
        self.db_url = f"sqlite:///{self.data_dir / 'fite.db'}"
        self.env = dict(os.environ)
        self.env.update(
            FITE_DATA_DIR=str(self.data_dir),
            REDIS_URL=REDIS_URL,
            DATABASE_URL=self.db_url,
            FITE_SKINNING_RESOLUTION=str(SKINNING_RESOLUTION),
            PYOPENGL_PLATFORM="osmesa",
            PYTHONUNBUFFERED="1",
            FITE_RATE_LIMIT_PER_MIN="0",  # 50 clients on one address: the per-client rate limit would answer 429
            FITE_AUTH_MODE="keys",  # as deployed: every request carries a tenant's API key (checked per request)
        )

    def prepare(self) -> None:
        from api.core.db.migrate import upgrade

        self.data_dir.mkdir(parents=True, exist_ok=True)
        upgrade(self.db_url)
        from api.core.auth import create_key
        from api.core.db.session import Database

        db = Database(self.db_url)
        try:
            with db.session() as s:
                AUTH["Authorization"] = f"Bearer {create_key(s, 'local', 'bench').key}"
        finally:
            db.dispose()

    def spawn(self, name: str, args: list[str]) -> Child:
        log = self.root / f"{name}.log"
        with log.open("wb") as out:
            popen = subprocess.Popen(
                [sys.executable, *args],
                env=self.env,
                cwd=Path(__file__).resolve().parents[1],
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        child = Child(name, popen, log)
        self.children.append(child)
        return child

    def start_api(self, workers: int = 1) -> tuple[Child, str]:
        port = free_port()
        # keep-alive 60 s, not uvicorn's 5: on a loaded machine the first of 50 clients can wait longer than 5 s
        # for the others to connect, and its idle connection would be closed under it
        args = [*api_args("127.0.0.1", port, workers), "--timeout-keep-alive", str(KEEP_ALIVE_S)]
        child = self.spawn(f"api-w{workers}-{port}", args)
        url = f"http://127.0.0.1:{port}"
        self._wait(child, lambda: api_ready(url), "GET /readyz answering 200")
        return child, url

    def start_worker(self, queue: str) -> Child:
        return self.spawn(f"worker-{queue}", worker_args(queue, f"bench-{queue}-{os.getpid()}@%h"))

    def wait_worker(self, child: Child) -> None:
        self._wait(child, lambda: " ready." in child.log.read_text(errors="replace"), "the worker's 'ready.' line")

    def _wait(self, child: Child, ok: Callable[[], bool], what: str) -> None:
        deadline = time.monotonic() + READY_TIMEOUT_S
        while time.monotonic() < deadline:
            if child.popen.poll() is not None:
                raise RuntimeError(f"{child.name} exited with code {child.popen.returncode}:\n{child.tail()}")
            if ok():
                return
            time.sleep(0.2)
        raise RuntimeError(f"{child.name}: no {what} within {READY_TIMEOUT_S:.0f} s:\n{child.tail()}")

    def stop(self, child: Child) -> None:
        """SIGTERM to the API's process group, SIGQUIT (cold shutdown) to a worker's; SIGKILL after a while."""
        if child.popen.poll() is None:
            sig = signal.SIGTERM if child.name.startswith("api") else signal.SIGQUIT
            try:
                os.killpg(child.popen.pid, sig)
            except ProcessLookupError:
                pass
            try:
                child.popen.wait(timeout=STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                os.killpg(child.popen.pid, signal.SIGKILL)
                child.popen.wait()
        if child in self.children:
            self.children.remove(child)

    def stop_all(self) -> None:
        for child in list(self.children):
            try:
                self.stop(child)
            except Exception as err:  # keep stopping the others
                sys.stderr.write(f"[bench service] stopping {child.name}: {err}\n")


def api_ready(url: str) -> bool:
    try:
        return httpx.get(url + "/readyz", timeout=2).status_code == 200
    except httpx.HTTPError:
        return False


def flush_redis() -> None:
    client = redis.Redis.from_url(REDIS_URL)
    try:
        client.flushdb()
    finally:
        client.close()
