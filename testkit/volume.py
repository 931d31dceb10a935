"""A small data volume for disk-full tests: a size-limited tmpfs mounted in a private mount namespace.

The mount is made by a holder process (``unshare --mount --propagation private``) and is seen only by
the processes started in its namespace (:attr:`SmallVolume.prefix`, ``nsenter``): the machine's own
mount table never changes, and the mount goes away with the last process in the namespace (the holder
exits when its stdin, a pipe from the test, closes: also when the test process dies). The test reads
and writes the volume through ``/proc/HOLDER/root`` (:meth:`SmallVolume.path`).

Mounting needs root (CAP_SYS_ADMIN): :func:`unavailable` says why a volume cannot be made here.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

FILLER = ".filler"
_READY = b"mounted\n"


def unavailable() -> str | None:
    """Why a small volume cannot be made on this machine, or ``None`` when it can."""
    if os.geteuid() != 0:
        return "mounting a size-limited tmpfs in a private mount namespace needs root"
    missing = [tool for tool in ("unshare", "nsenter", "mount") if shutil.which(tool) is None]
    if missing:
        return f"missing tools for a private mount namespace: {', '.join(missing)}"
    return None


class SmallVolume:
    """A tmpfs of ``size_bytes`` over the (existing, empty) folder ``mount_point``, in a namespace of its own."""

    def __init__(self, mount_point: Path, size_bytes: int) -> None:
        self.mount_point = Path(mount_point).resolve()
        self.size_bytes = size_bytes
        self.holder: subprocess.Popen | None = None

    def start(self) -> None:
        reason = unavailable()
        if reason is not None:
            raise RuntimeError(reason)
        self.mount_point.mkdir(parents=True, exist_ok=True)
        script = 'mount -t tmpfs -o "size=$1,mode=0755" fite-test-volume "$2" && echo mounted && exec cat >/dev/null'
        self.holder = subprocess.Popen(
            [
                "unshare",
                "--mount",
                "--propagation",
                "private",
                "sh",
                "-c",
                script,
                "sh",
                str(self.size_bytes),
                str(self.mount_point),
            ],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        assert self.holder.stdout is not None
        line = self.holder.stdout.readline()  # "mounted", or nothing when the mount failed
        if line != _READY:
            err = self.holder.stderr.read().decode(errors="replace") if self.holder.stderr else ""
            self.stop()
            raise RuntimeError(f"could not mount a tmpfs at {self.mount_point}: {err.strip()}")

    @property
    def prefix(self) -> list[str]:
        """The command prefix that runs a program inside the volume's mount namespace."""
        assert self.holder is not None, "start() first"
        return ["nsenter", f"--target={self.holder.pid}", "--mount", "--"]

    def path(self, relative: str = "") -> Path:
        """``relative`` inside the volume, as the test process reaches it."""
        assert self.holder is not None, "start() first"
        inside = Path(f"/proc/{self.holder.pid}/root") / self.mount_point.relative_to("/")
        return inside / relative if relative else inside

    def free_bytes(self) -> int:
        st = os.statvfs(self.path())
        return st.f_bavail * st.f_frsize

    def fill(self, leave_bytes: int = 0) -> int:
        """Write a filler file until at most ``leave_bytes`` are free; the filler's size."""
        filler = self.path(FILLER)
        chunk = b"\0" * (1 << 16)
        with open(filler, "ab", buffering=0) as out:
            try:
                while (free := self.free_bytes()) > leave_bytes:
                    out.write(chunk[: max(1, min(len(chunk), free - leave_bytes))])
            except OSError:
                pass  # full
        return filler.stat().st_size

    def free(self) -> None:
        """Remove the filler."""
        self.path(FILLER).unlink(missing_ok=True)

    def files(self, under: str = "") -> list[str]:
        """Every file under ``under`` (relative to the volume), the filler left out, sorted."""
        root = self.path()
        base = self.path(under)
        if not base.exists():
            return []
        return sorted(p.relative_to(root).as_posix() for p in base.rglob("*") if p.is_file() and p.name != FILLER)

    def stop(self) -> None:
        """Let the holder go (the mount goes with the namespace's last process)."""
        if self.holder is None:
            return
        if self.holder.stdin is not None:
            self.holder.stdin.close()
        try:
            self.holder.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.holder.kill()
            self.holder.wait()
        for stream in (self.holder.stdout, self.holder.stderr):
            if stream is not None:
                stream.close()
        self.holder = None
