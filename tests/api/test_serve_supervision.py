"""``fite serve``'s supervision of its children (restart with a backoff) and its quiet console (the
children's output to rotated files, only warnings and errors on the console), without the service."""

from __future__ import annotations

import io
import logging
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from api import serve
from api.core.settings import Settings
from api.serve import ChildLog, ServeConfig, Stack, _spawn, line_level, stop, supervise

INFO, WARNING, ERROR = logging.INFO, logging.WARNING, logging.ERROR


@pytest.mark.parametrize(
    ("line", "previous", "level"),
    [
        ("[2026-12-19 21:00:00,123: INFO/MainProcess] [job -] celery.worker: Task fite.template received", ERROR, INFO),
        (
            "[2026-12-19 21:00:00,123: WARNING/MainProcess] [job -] api.core.reaper: reaper: job x re-queued",
            INFO,
            WARNING,
        ),
        ("[2026-12-19 21:00:00,123: ERROR/MainProcess] fite.template[job_1]: crashed", INFO, ERROR),
        ("2026-12-19 21:00:00,123 INFO [req ab12] api.http.jobs: job x queued on train", WARNING, INFO),
        ("2026-12-19 21:00:00,123 ERROR [req ab12] api.http.errors: unhandled", INFO, ERROR),
        ("WARNING:  Invalid HTTP request received.", INFO, WARNING),
        ("INFO:     Started server process [12]", WARNING, INFO),
        ("Traceback (most recent call last):", INFO, ERROR),
        ('  File "x.py", line 1, in <module>', ERROR, ERROR),  # a traceback's continuation
        ("ZeroDivisionError: division by zero", ERROR, ERROR),
        (" -------------- train0@host v5.5.0", INFO, INFO),  # Celery's banner
        ("", ERROR, INFO),  # a blank line ends the continuation
        ("worker: Cold shutdown (MainProcess)", INFO, INFO),
    ],
)
def test_each_line_gets_its_records_level(line: str, previous: int, level: int) -> None:
    assert line_level(line, previous) == level


def test_a_childs_output_goes_to_its_file_and_only_warnings_and_errors_to_the_console(tmp_path: Path) -> None:
    lines = [
        " -------------- train0@host v5.5.0 (banner)",
        "[2026-12-19 21:00:00,123: INFO/MainProcess] [job j1] worker.runner: job j1 started",
        "[2026-12-19 21:00:01,000: WARNING/MainProcess] [job -] api.core.reaper: reaper: job j2 re-queued",
        "[2026-12-19 21:00:02,000: ERROR/MainProcess] [job j1] worker.runner: job j1 crashed:",
        "Traceback (most recent call last):",
        '  File "x.py", line 1, in <module>',
        "ZeroDivisionError: division by zero",
        "",
        "worker: Cold shutdown (MainProcess)",
    ]
    console = io.StringIO()
    log = ChildLog("worker-train-0", tmp_path / "logs" / "worker-train-0.log", console)
    log.pump(io.BytesIO(("\n".join(lines) + "\n").encode()))
    log.close()
    assert (tmp_path / "logs" / "worker-train-0.log").read_text().splitlines() == lines
    shown = console.getvalue().splitlines()
    assert shown == [f"[worker-train-0] {line}" for line in lines[2:7]]


def test_the_child_logs_rotate(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(serve, "LOG_MAX_BYTES", 2000)
    log = ChildLog("api", tmp_path / "api.log", io.StringIO())
    log.pump(io.BytesIO(b"".join(b"INFO:     line %d\n" % i for i in range(1000))))
    log.close()
    files = sorted(p.name for p in tmp_path.iterdir())
    assert files == ["api.log", "api.log.1", "api.log.2", "api.log.3"]
    assert all(p.stat().st_size <= 2100 for p in tmp_path.iterdir())
    assert (tmp_path / "api.log").read_text().splitlines()[-1] == "INFO:     line 999"


def _stack(tmp_path: Path) -> Stack:
    return Stack(Settings(data_dir=tmp_path, redis_url=None), ServeConfig(), dict(os.environ))


def test_a_child_that_exits_is_restarted_with_a_growing_backoff(tmp_path: Path, caplog, monkeypatch) -> None:
    monkeypatch.setattr(serve, "STABLE_AFTER_S", 30.0)
    stack = _stack(tmp_path)
    _spawn(stack, "worker-train-0", ["-c", "import sys; print('WARNING:  going'); sys.exit(3)"])
    child = stack.children["worker-train-0"]
    first = child.proc
    first.wait(timeout=30)
    t0 = time.monotonic()
    with caplog.at_level(logging.WARNING, logger="api.serve"):
        supervise(stack, now=t0)
    assert child.restart_at == pytest.approx(t0 + serve.RESTART_BACKOFF_S[0])
    assert "worker-train-0 exited with code 3" in caplog.text and "restarting it in 1 s" in caplog.text
    supervise(stack, now=t0 + 0.5)  # still waiting
    assert child.proc is first
    supervise(stack, now=t0 + 1.0)
    assert child.proc is not first and child.restart_at is None and "restarted worker-train-0" in caplog.text
    child.proc.wait(timeout=30)
    supervise(stack, now=t0 + 2.0)  # exited again soon after its start: the next wait is longer
    assert child.restart_at == pytest.approx(t0 + 2.0 + serve.RESTART_BACKOFF_S[1])
    supervise(stack, now=t0 + 10.0)
    child.proc.wait(timeout=30)
    supervise(stack, now=t0 + 10.0 + serve.STABLE_AFTER_S)  # ran long enough: back to the first wait
    assert child.restart_at == pytest.approx(t0 + 10.0 + serve.STABLE_AFTER_S + serve.RESTART_BACKOFF_S[0])
    stop(stack)
    assert child.restart_at is None
    assert (tmp_path / "logs" / "worker-train-0.log").read_text().count("WARNING:  going") == 3


def test_stop_ends_every_child_and_restarts_none(tmp_path: Path) -> None:
    stack = _stack(tmp_path)
    _spawn(stack, "worker-train-0", ["-c", "import time; time.sleep(60)"])
    _spawn(stack, "worker-animate-0", ["-c", "import sys; sys.exit(0)"])
    stack.children["worker-animate-0"].proc.wait(timeout=30)
    supervise(stack)
    stop(stack)
    assert all(p.poll() is not None for _, p in stack.procs)
    assert all(c.restart_at is None for c in stack.children.values())


def test_fite_serve_runs_the_supervisor_until_a_signal(tmp_path: Path) -> None:
    """serve_forever in a process of its own (it installs signal handlers): a child killed is restarted,
    and SIGTERM stops everything with exit code 0."""
    code = f"""
import logging, os, signal, sys, threading, time
sys.path.insert(0, {str(Path(__file__).resolve().parents[2])!r})
from api.serve import ServeConfig, Stack, _spawn, serve_forever
from api.core.settings import Settings
logging.basicConfig(level=logging.WARNING)
stack = Stack(Settings(data_dir={str(tmp_path)!r}, redis_url=None), ServeConfig(), dict(os.environ))
_spawn(stack, "worker-train-0", ["-c", "import time; time.sleep(120)"])
first = stack.children["worker-train-0"].proc
def chaos():
    os.killpg(first.pid, signal.SIGKILL)
    deadline = time.monotonic() + 20
    while stack.children["worker-train-0"].proc is first and time.monotonic() < deadline:
        time.sleep(0.1)
    print("restarted" if stack.children["worker-train-0"].proc is not first else "not restarted", flush=True)
    os.kill(os.getpid(), signal.SIGTERM)
threading.Thread(target=chaos, daemon=True).start()
print("code", serve_forever(stack, poll_s=0.05), flush=True)
print("alive", [p.poll() is None for _, p in stack.procs], flush=True)
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines() == ["restarted", "code 0", "alive [False]"], r.stdout + r.stderr
    assert "worker-train-0 exited with code -9" in r.stderr
