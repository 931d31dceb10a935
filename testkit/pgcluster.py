"""A throwaway PostgreSQL cluster of a test's own, on a free loopback port (never the machine's shared
server): ``initdb`` into a new folder, ``pg_ctl`` to start, stop and restart it, removed at the end.

PostgreSQL refuses to run as root: as root the commands run as the ``postgres`` user (``runuser``),
and the folder is handed to that user. :func:`unavailable` says why a cluster cannot be made here
(no PostgreSQL binaries, no ``postgres`` user as root), for a test's skip reason.
"""

from __future__ import annotations

import os
import pwd
import shutil
import subprocess
import tempfile
from pathlib import Path

from testkit.ports import free_port

BIN_GLOB = "/usr/lib/postgresql/*/bin"
_NEEDED = ("initdb", "pg_ctl")


def bin_dir() -> Path | None:
    """The newest folder holding ``initdb`` and ``pg_ctl`` (Debian's layout, else the PATH's)."""
    candidates = sorted(Path("/").glob(BIN_GLOB.lstrip("/")), key=lambda p: _version(p.parent.name), reverse=True)
    for folder in candidates:
        if all((folder / name).is_file() for name in _NEEDED):
            return folder
    found = shutil.which("pg_ctl")
    if found and (Path(found).parent / "initdb").is_file():
        return Path(found).parent
    return None


def _version(name: str) -> tuple[int, ...]:
    return tuple(int(x) for x in name.split(".") if x.isdigit()) or (0,)


def unavailable() -> str | None:
    """Why a throwaway cluster cannot be made on this machine, or ``None`` when it can."""
    if bin_dir() is None:
        return f"no PostgreSQL server binaries (initdb, pg_ctl) under {BIN_GLOB} or on the PATH"
    if os.geteuid() == 0:
        try:
            pwd.getpwnam("postgres")
        except KeyError:
            return "running as root, and there is no 'postgres' user to run the PostgreSQL server as"
        if shutil.which("runuser") is None:
            return "running as root without runuser (needed to run the server as 'postgres')"
    return None


class PgCluster:
    """A cluster in a new folder under ``base`` (the system's temporary folder by default: as root the
    ``postgres`` user must reach it, which pytest's 0700 folders forbid), listening on 127.0.0.1 only
    (no unix socket in a shared folder), trust authentication, fsync off (a test's data)."""

    def __init__(self, base: Path | None = None) -> None:
        reason = unavailable()
        if reason is not None:
            raise RuntimeError(reason)
        self.bin = bin_dir()
        self.port = free_port()
        self.folder = Path(tempfile.mkdtemp(prefix="fite-pg-", dir=base))
        self.data = self.folder / "data"
        self.log = self.folder / "server.log"
        self._user = pwd.getpwnam("postgres") if os.geteuid() == 0 else None
        if self._user is not None:
            os.chown(self.folder, self._user.pw_uid, self._user.pw_gid)
        self._initialised = False

    @property
    def url(self) -> str:
        return f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/postgres"

    def _run(self, *args: str, timeout_s: float = 120) -> None:
        assert self.bin is not None
        cmd = [str(self.bin / args[0]), *args[1:]]
        if self._user is not None:
            cmd = ["runuser", "-u", "postgres", "--", *cmd]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, cwd=self.folder)
        if done.returncode != 0:
            what = " ".join(args[:2])
            raise RuntimeError(f"{what} failed ({done.returncode}): {done.stdout}{done.stderr}{self.tail()}")

    def tail(self, lines: int = 20) -> str:
        try:
            return "\n".join(self.log.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""

    def start(self) -> None:
        """Start the server (made by ``initdb`` the first time) and wait until it accepts connections."""
        if not self._initialised:
            self._run("initdb", "-D", str(self.data), "-U", "postgres", "--auth=trust", "-E", "UTF8", "--no-sync")
            self._initialised = True
        options = f"-p {self.port} -c listen_addresses=127.0.0.1 -c unix_socket_directories='' -c fsync=off"
        self._run("pg_ctl", "-D", str(self.data), "-l", str(self.log), "-o", options, "-w", "-t", "60", "start")

    def stop(self, mode: str = "fast") -> None:
        """Stop the server (``fast``: open connections are cut, as in a restart by an operator)."""
        if self._initialised and (self.data / "postmaster.pid").exists():
            self._run("pg_ctl", "-D", str(self.data), "-m", mode, "-w", "-t", "60", "stop")

    def remove(self) -> None:
        """Stop the server (``immediate``) and delete the folder."""
        try:
            self.stop("immediate")
        finally:
            shutil.rmtree(self.folder, ignore_errors=True)
