"""The artefact store: one small interface over where files live.

Keys are relative POSIX paths (``scans/ab/abcd....npz``, ``avatars/ava_x/v2.pt``). Writes are atomic:
a reader sees a whole file or none. :class:`LocalStore` keeps files under a directory; an
S3-compatible store implements the same methods.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Protocol

CHUNK = 1 << 20


@dataclass(frozen=True)
class StoredObject:
    key: str
    size: int
    sha256: str


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(CHUNK):
            h.update(chunk)
    return h.hexdigest()


def check_key(key: str) -> str:
    """A key is a relative path without ``..`` or empty parts."""
    p = PurePosixPath(key)
    if not key or p.is_absolute() or any(part in ("", ".", "..") for part in key.split("/")):
        raise ValueError(f"invalid storage key {key!r}")
    return key


class ArtefactStore(Protocol):
    def put_file(self, key: str, source: Path, *, move: bool = False) -> StoredObject:
        """Store ``source`` under ``key`` (atomically; ``move`` may consume ``source``)."""
        ...

    def put_bytes(self, key: str, data: bytes) -> StoredObject: ...

    def exists(self, key: str) -> bool: ...

    def size(self, key: str) -> int: ...

    def local_path(self, key: str) -> Path:
        """A local file holding the object (for a remote store: a cached download)."""
        ...

    def delete(self, key: str) -> None:
        """Remove ``key`` (no error when absent)."""
        ...

    def delete_prefix(self, prefix: str) -> None: ...

    def list(self, prefix: str) -> Iterator[str]: ...

    def ping(self) -> None:
        """Raise when the store cannot be used."""
        ...


class LocalStore:
    """Files under ``root``; the temporary files of atomic writes live in ``root/.tmp``."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root).resolve()
        self._tmp = self.root / ".tmp"

    def _path(self, key: str) -> Path:
        return self.root / check_key(key)

    def _temp(self) -> Path:
        self._tmp.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(dir=self._tmp)
        os.close(fd)
        return Path(name)

    def _commit(self, tmp: Path, key: str) -> StoredObject:
        dest = self._path(key)
        dest.parent.mkdir(parents=True, exist_ok=True)
        os.chmod(tmp, 0o644)
        os.replace(tmp, dest)
        return StoredObject(key, dest.stat().st_size, file_sha256(dest))

    def put_file(self, key: str, source: Path, *, move: bool = False) -> StoredObject:
        tmp = self._temp()
        try:
            if move:
                try:
                    os.replace(source, tmp)
                except OSError:  # another file system
                    shutil.copyfile(source, tmp)
            else:
                shutil.copyfile(source, tmp)
            return self._commit(tmp, key)
        finally:
            tmp.unlink(missing_ok=True)

    def put_bytes(self, key: str, data: bytes) -> StoredObject:
        tmp = self._temp()
        try:
            tmp.write_bytes(data)
            return self._commit(tmp, key)
        finally:
            tmp.unlink(missing_ok=True)

    def exists(self, key: str) -> bool:
        return self._path(key).is_file()

    def size(self, key: str) -> int:
        return self._path(key).stat().st_size

    def local_path(self, key: str) -> Path:
        path = self._path(key)
        if not path.is_file():
            raise FileNotFoundError(key)
        return path

    def delete(self, key: str) -> None:
        self._path(key).unlink(missing_ok=True)

    def delete_prefix(self, prefix: str) -> None:
        path = self._path(prefix.rstrip("/"))
        if path.is_dir():
            shutil.rmtree(path, ignore_errors=True)
        else:
            path.unlink(missing_ok=True)

    def list(self, prefix: str) -> Iterator[str]:
        base = self._path(prefix.rstrip("/"))
        if base.is_dir():
            for p in sorted(base.rglob("*")):
                if p.is_file():
                    yield p.relative_to(self.root).as_posix()

    def ping(self) -> None:
        self.root.mkdir(parents=True, exist_ok=True)
        probe = self._temp()
        probe.unlink()


def open_store(root: Path) -> ArtefactStore:
    return LocalStore(root)
