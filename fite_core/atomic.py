"""Atomic artefact writes: write to a temporary file beside the target, then rename.

A reader never sees a half-written artefact, and a failed or cancelled write leaves nothing.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np

_FILE_MODE = 0o666


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(target: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``target``; on success it is renamed onto ``target``.

    The temporary name keeps the target's suffix, so writers that pick a format from the
    suffix (``np.savez`` appends ``.npz`` otherwise) behave.
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=f".tmp{target.suffix}", dir=target.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        os.chmod(tmp, _FILE_MODE & ~_current_umask())  # mkstemp makes 0600 files; use the usual mode
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


@contextlib.contextmanager
def atomic_open(target: str | os.PathLike[str], mode: str = "wb") -> Iterator[IO[Any]]:
    """Open a temporary file for writing; it replaces ``target`` only if the block succeeds."""
    with atomic_path(target) as tmp, open(tmp, mode) as fh:
        yield fh


def torch_save(payload: Any, fh: IO[bytes]) -> None:
    """``torch.save(payload, fh)`` that raises the operating system's :class:`OSError` when a write fails.

    Given a path, ``torch.save`` writes through its own C++ stream and a full disk surfaces as
    ``RuntimeError: ... unexpected pos N vs M`` with no trace of the cause; through a Python file
    object the ``OSError`` (``ENOSPC``, ...) is kept as the ``RuntimeError``'s context, and raised here.
    """
    import torch

    try:
        torch.save(payload, fh)
    except RuntimeError as err:
        cause = err.__context__
        if isinstance(cause, OSError):
            raise OSError(cause.errno, cause.strerror, getattr(fh, "name", None)) from err
        raise


def save_torch_atomic(target: str | os.PathLike[str], payload: Any) -> Path:
    """Save ``payload`` with ``torch.save`` atomically (see :func:`torch_save`) and return its path."""
    target = Path(target)
    with atomic_open(target, "wb") as fh:
        torch_save(payload, fh)
    return target


def save_npz_atomic(target: str | os.PathLike[str], compressed: bool = False, **arrays: Any) -> Path:
    """Save arrays as an ``.npz`` file atomically and return its path."""
    target = Path(target)
    with atomic_open(target, "wb") as fh:
        (np.savez_compressed if compressed else np.savez)(fh, **arrays)
    return target
