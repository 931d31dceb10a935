"""The artefact store: one small interface over where files live.

Keys are relative POSIX paths (``scans/ab/abcd....npz``, ``avatars/ava_x/v2.pt``). Writes are atomic:
a reader sees a whole file or none. :class:`LocalStore` keeps files under a directory;
:class:`S3Store` keeps them in an S3-compatible bucket (AWS S3, MinIO, moto) so that the API and
workers on several machines share them, and hands out local files from a per-process cache
(:meth:`S3Store.local_path`). ``open_store(settings)`` picks one from the settings (``FITE_STORE``).

Both stores follow one contract (tests/api/test_storage_s3.py runs the same tests on both):
``list(prefix)`` and ``delete_prefix(prefix)`` treat ``prefix`` as a folder (``a/b`` covers
``a/b/...``, never ``a/bc``); a missing key raises :class:`FileNotFoundError` from ``size`` and
``local_path``; ``delete`` of a missing key does nothing.
"""

from __future__ import annotations

import errno
import hashlib
import logging
import os
import shutil
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import TYPE_CHECKING, Any, Protocol

from api.core.errors import StoreUnavailableError

if TYPE_CHECKING:
    from api.core.settings import Settings

log = logging.getLogger(__name__)

CHUNK = 1 << 20
MB = 1 << 20
# the local store's volume counts as full below this much free space (an upload's or a job's next write
# would fail); its readiness probe also writes this many bytes, which a full volume refuses
MIN_FREE_BYTES = MB
PROBE_BYTES = 4096


class StoreFullError(OSError):
    """The store's volume has no room left (``/readyz`` says so in fixed words)."""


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
            yield from sorted(p.relative_to(self.root).as_posix() for p in base.rglob("*") if p.is_file())

    def ping(self) -> None:
        """Raise :class:`StoreFullError` when the volume is full (under :data:`MIN_FREE_BYTES` free, or a
        small write refused with ENOSPC or EDQUOT), :class:`OSError` when the folder is unusable otherwise."""
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            usage = os.statvfs(self.root)
            free = usage.f_bavail * usage.f_frsize
            if free < MIN_FREE_BYTES:
                raise StoreFullError(errno.ENOSPC, f"local store {self.root}: {free} bytes free")
            probe = self._temp()
            try:
                probe.write_bytes(bytes(PROBE_BYTES))
            finally:
                probe.unlink(missing_ok=True)
        except StoreFullError:
            raise
        except OSError as err:
            kind = StoreFullError if err.errno in (errno.ENOSPC, errno.EDQUOT) else OSError
            raise kind(err.errno, f"local store {self.root}: {type(err).__name__}: {err}") from err

    def describe(self) -> str:
        return f"local directory {self.root}"


class S3Store:
    """Objects in an S3-compatible bucket (under ``prefix``), with a local download cache.

    Writes: ``put_file`` uses boto3's managed transfer (multipart above ``multipart_mb``, parts sent
    in parallel); a PUT or a completed multipart upload is atomic, so a reader sees a whole object
    or none. Each object carries its sha256 as user metadata (``x-amz-meta-sha256``).

    Reads: :meth:`local_path` asks the bucket for the object's current version (one HEAD: a deleted
    object raises :class:`FileNotFoundError` at once, a replaced one is fetched again) and answers a
    file in ``cache_dir/objects/KEY/VERSION/NAME`` (the key's own file name: suffixes stay), downloaded
    into a temporary file, checked against the object's size and sha256, then renamed into place
    (processes sharing ``cache_dir`` see a whole file or none). The cache holds at most about
    ``cache_bytes``: beyond that the least recently used files go, except those used in the last
    ``cache_grace_s`` seconds (a file just handed to a caller is never pulled from under it; callers
    that keep a file for long, like a training job's inputs, hard-link it into their scratch folder).

    Credentials come from boto3's usual chain (``AWS_ACCESS_KEY_ID``/``AWS_SECRET_ACCESS_KEY``,
    ``AWS_PROFILE``, instance roles). A bucket that cannot be reached raises
    :class:`StoreUnavailableError`.
    """

    def __init__(
        self,
        bucket: str,
        *,
        cache_dir: Path,
        prefix: str = "",
        endpoint_url: str | None = None,
        region: str | None = None,
        cache_bytes: int = 2048 * MB,
        cache_grace_s: float = 600.0,
        multipart_mb: int = 16,
        timeout_s: float = 10.0,
        ping_timeout_s: float = 2.0,
    ) -> None:
        self.bucket = bucket
        self.prefix = prefix.strip("/") + "/" if prefix.strip("/") else ""
        if self.prefix:
            check_key(self.prefix.rstrip("/"))
        self.endpoint_url = endpoint_url
        self.region = region
        self.cache_dir = Path(cache_dir).resolve()
        self.cache_bytes = cache_bytes
        self.cache_grace_s = cache_grace_s
        self.multipart_bytes = multipart_mb * MB
        self.timeout_s = timeout_s
        self.ping_timeout_s = ping_timeout_s
        self._lock = threading.Lock()
        self._client_obj: Any = None
        self._ping_client_obj: Any = None
        self._cached_total: int | None = None  # bytes in the cache at the last scan plus downloads since

    # ------------------------------------------------------------------ clients
    def _make_client(self, timeout_s: float, attempts: int) -> Any:
        import boto3
        from botocore.config import Config

        config = Config(
            connect_timeout=timeout_s,
            read_timeout=max(timeout_s, 30.0) if attempts > 1 else timeout_s,
            retries={"max_attempts": attempts, "mode": "standard"},
            max_pool_connections=20,
        )
        return boto3.session.Session().client(
            "s3", endpoint_url=self.endpoint_url, region_name=self.region, config=config
        )

    @property
    def _client(self) -> Any:
        with self._lock:
            if self._client_obj is None:
                self._client_obj = self._make_client(self.timeout_s, 3)
            return self._client_obj

    @property
    def _ping_client(self) -> Any:
        with self._lock:
            if self._ping_client_obj is None:
                self._ping_client_obj = self._make_client(self.ping_timeout_s, 1)
            return self._ping_client_obj

    def describe(self) -> str:
        where = f" at {self.endpoint_url}" if self.endpoint_url else ""
        return f"S3 bucket s3://{self.bucket}/{self.prefix}{where}"

    def _full(self, key: str) -> str:
        return self.prefix + check_key(key)

    def _unavailable(self, err: BaseException) -> StoreUnavailableError:
        log.warning("%s: %s: %s", self.describe(), type(err).__name__, err)
        return StoreUnavailableError(self.describe(), err)

    def _call(self, method: str, **kwargs: Any) -> Any:
        """A client call; connection failures become :class:`StoreUnavailableError`, a missing
        object :class:`FileNotFoundError`."""
        from botocore.exceptions import BotoCoreError, ClientError

        try:
            return getattr(self._client, method)(Bucket=self.bucket, **kwargs)
        except ClientError as err:
            code = str(err.response.get("Error", {}).get("Code", ""))
            if code in ("404", "NoSuchKey", "NotFound"):
                raise FileNotFoundError(kwargs.get("Key", "")) from None
            if code in ("NoSuchBucket", "AccessDenied", "403", "InvalidAccessKeyId", "SignatureDoesNotMatch"):
                raise self._unavailable(err) from None
            raise
        except BotoCoreError as err:  # endpoint unreachable, read timeout, no credentials, ...
            raise self._unavailable(err) from None

    # ------------------------------------------------------------------ writes
    def put_file(self, key: str, source: Path, *, move: bool = False) -> StoredObject:
        from boto3.s3.transfer import TransferConfig
        from botocore.exceptions import BotoCoreError, ClientError

        full = self._full(key)
        source = Path(source)
        size, sha = source.stat().st_size, file_sha256(source)
        config = TransferConfig(
            multipart_threshold=self.multipart_bytes, multipart_chunksize=self.multipart_bytes, max_concurrency=4
        )
        try:
            self._client.upload_file(
                str(source), self.bucket, full, ExtraArgs={"Metadata": {"sha256": sha}}, Config=config
            )
        except (BotoCoreError, ClientError) as err:
            raise self._unavailable(err) from None
        except Exception as err:  # boto3's S3UploadFailedError wraps the client's error
            if type(err).__name__ == "S3UploadFailedError":
                raise self._unavailable(err) from None
            raise
        if move:
            source.unlink(missing_ok=True)
        return StoredObject(key, size, sha)

    def put_bytes(self, key: str, data: bytes) -> StoredObject:
        sha = hashlib.sha256(data).hexdigest()
        self._call("put_object", Key=self._full(key), Body=data, Metadata={"sha256": sha})
        return StoredObject(key, len(data), sha)

    # ------------------------------------------------------------------ reads
    def _head(self, key: str) -> dict[str, Any]:
        return self._call("head_object", Key=self._full(key))

    def exists(self, key: str) -> bool:
        try:
            self._head(key)
        except FileNotFoundError:
            return False
        return True

    def size(self, key: str) -> int:
        return int(self._head(key)["ContentLength"])

    def local_path(self, key: str) -> Path:
        head = self._head(key)
        size = int(head["ContentLength"])
        sha = (head.get("Metadata") or {}).get("sha256")
        version = sha or "etag-" + str(head.get("ETag", "")).strip('"').replace("/", "_")
        path = self.cache_dir / "objects" / key / version / PurePosixPath(key).name
        if path.is_file() and path.stat().st_size == size:
            now = time.time()
            os.utime(path, (now, now))  # last use, for the eviction order
            return path
        self._download(key, path, size, sha)
        return path

    def _download(self, key: str, path: Path, size: int, sha: str | None) -> None:
        from botocore.exceptions import BotoCoreError, ClientError

        tmp_dir = self.cache_dir / ".tmp"
        tmp_dir.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(dir=tmp_dir)
        os.close(fd)
        tmp = Path(name)
        try:
            try:
                self._client.download_file(self.bucket, self._full(key), str(tmp))
            except ClientError as err:
                if str(err.response.get("Error", {}).get("Code", "")) in ("404", "NoSuchKey", "NotFound"):
                    raise FileNotFoundError(key) from None
                raise self._unavailable(err) from None
            except BotoCoreError as err:
                raise self._unavailable(err) from None
            got = tmp.stat().st_size
            if got != size:
                raise OSError(f"download of {key} from {self.describe()} has {got} bytes, the object {size}")
            if sha is not None and file_sha256(tmp) != sha:
                raise OSError(
                    f"download of {key} from {self.describe()} does not match its sha256 (changed meanwhile?)"
                )
            path.parent.mkdir(parents=True, exist_ok=True)
            os.chmod(tmp, 0o644)
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)
        self._account(size, keep=path)

    # ------------------------------------------------------------------ the cache
    def _account(self, added: int, keep: Path) -> None:
        with self._lock:
            if self._cached_total is not None:
                self._cached_total += added
                if self._cached_total <= self.cache_bytes:
                    return
        total = self.evict(keep=keep)
        with self._lock:
            self._cached_total = total

    def evict(self, keep: Path | None = None) -> int:
        """Remove least recently used cached files until the cache fits ``cache_bytes`` (files used
        within ``cache_grace_s`` stay); the bytes left."""
        root = self.cache_dir / "objects"
        files = []
        for dirpath, _dirs, names in os.walk(root):
            for n in names:
                p = Path(dirpath) / n
                try:
                    st = p.stat()
                except FileNotFoundError:
                    continue
                files.append((max(st.st_atime, st.st_mtime), st.st_size, p))
        total = sum(f[1] for f in files)
        cutoff = time.time() - self.cache_grace_s
        for used, size, p in sorted(files, key=lambda f: f[0]):
            if total <= self.cache_bytes:
                break
            if used >= cutoff or p == keep:
                continue
            p.unlink(missing_ok=True)
            total -= size
            _prune_empty(p.parent, root)
        return total

    def _forget(self, key: str) -> None:
        """Drop this process's cached copies of ``key`` (and of keys under it)."""
        shutil.rmtree(self.cache_dir / "objects" / key, ignore_errors=True)

    # ------------------------------------------------------------------ deletes and listing
    def delete(self, key: str) -> None:
        self._call("delete_object", Key=self._full(key))
        self._forget(key)

    def _keys(self, prefix: str) -> Iterator[str]:
        """Every full object name starting with ``prefix`` (a raw string prefix)."""
        from botocore.exceptions import BotoCoreError, ClientError

        try:
            for page in self._client.get_paginator("list_objects_v2").paginate(Bucket=self.bucket, Prefix=prefix):
                for obj in page.get("Contents", []):
                    yield obj["Key"]
        except (BotoCoreError, ClientError) as err:
            raise self._unavailable(err) from None

    def delete_prefix(self, prefix: str) -> None:
        base = self._full(prefix.rstrip("/"))
        names = [k for k in self._keys(base) if k == base or k.startswith(base + "/")]
        for i in range(0, len(names), 1000):
            batch = [{"Key": k} for k in names[i : i + 1000]]
            self._call("delete_objects", Delete={"Objects": batch, "Quiet": True})
        self._forget(prefix.rstrip("/"))

    def list(self, prefix: str) -> Iterator[str]:
        base = self._full(prefix.rstrip("/")) + "/"
        yield from sorted(k[len(self.prefix) :] for k in self._keys(base))

    def ping(self) -> None:
        from botocore.exceptions import BotoCoreError, ClientError

        try:
            self._ping_client.head_bucket(Bucket=self.bucket)
        except (BotoCoreError, ClientError) as err:
            raise OSError(f"{self.describe()}: {type(err).__name__}: {err}") from err


def _prune_empty(folder: Path, root: Path) -> None:
    while folder != root and folder.is_relative_to(root):
        try:
            folder.rmdir()
        except OSError:
            return
        folder = folder.parent


def open_store(where: Path | Settings) -> ArtefactStore:
    """The store the settings name (``FITE_STORE``), or a :class:`LocalStore` at a directory."""
    if isinstance(where, Path | str):
        return LocalStore(Path(where))
    settings = where
    if settings.store == "s3":
        assert settings.s3_bucket is not None  # the settings refuse s3 without a bucket
        return S3Store(
            settings.s3_bucket,
            prefix=settings.s3_prefix,
            endpoint_url=settings.s3_endpoint_url,
            region=settings.s3_region,
            cache_dir=settings.data_dir / "cache" / "s3",
            cache_bytes=int(settings.s3_cache_mb * MB),
        )
    return LocalStore(settings.artefact_dir)
