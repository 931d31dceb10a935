"""Safe reading of ``.npz`` archives: never unpickle, refuse object arrays, clear errors.

Every ``np.load`` in fite_core.data goes through :func:`read_npz`, which

- refuses anything that is not a zip archive (a ``.npy`` file or a pickle renamed to ``.npz``);
- opens it with ``allow_pickle=False``;
- inspects the header of *every* member (cheaply, without reading its data) and refuses the
  archive if one holds an object array (``dtype=object``: its data would be a pickle), or declares
  a shape whose data cannot be in the member (more bytes than the member's uncompressed size in the
  zip: a forged or truncated header, which numpy would first allocate) or is larger than
  :data:`MAX_ARRAY_BYTES` (:class:`~fite_core.errors.ResourceLimitError`); members that are not
  ``.npy`` arrays (numpy returns their raw bytes) are held to the same limit;
- loads only the requested keys (or all), so a large scan used as a pose frame costs little.
"""

from __future__ import annotations

import io
import math
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fite_core.errors import InvalidInputError, ResourceLimitError

PICKLE_MAGIC = b"\x80"  # first byte of a pickle of protocol 2 or later
NPY_SUFFIX = ".npy"
# Largest array (or raw member) an archive may hold: an 8.7M-point scan's points are 100 MiB, so
# 4 GiB is far above any real input and below what a worker can allocate. Override per call with
# read_npz(max_array_bytes=...).
MAX_ARRAY_BYTES = 4 * 2**30


@dataclass(frozen=True)
class NpzContents:
    """Arrays read from an npz archive.

    Attributes:
        keys: every key the archive holds (loaded or not).
        arrays: the loaded arrays, by key.
    """

    keys: tuple[str, ...]
    arrays: dict[str, np.ndarray]


def _size(num_bytes: int) -> str:
    """A byte count in words (``224 GiB``)."""
    for unit, scale in (("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if num_bytes >= scale:
            return f"{num_bytes / scale:.4g} {unit}"
    return f"{num_bytes} bytes"


def _check_member(
    archive: zipfile.ZipFile, info: zipfile.ZipInfo, accepted: str, source: str, max_array_bytes: int
) -> None:
    """Refuse a member whose header declares an object array, or more data than it holds or than
    ``max_array_bytes``; reads only the member's header."""
    key = info.filename[: -len(NPY_SUFFIX)] if info.filename.endswith(NPY_SUFFIX) else info.filename
    limit = f"{accepted}, with arrays of at most {_size(max_array_bytes)} each"
    with archive.open(info) as fh:
        try:
            version = np.lib.format.read_magic(fh)
        except ValueError:
            version = None  # not an .npy array: numpy would hand back its raw bytes
        if version is None:
            if info.file_size > max_array_bytes:
                raise ResourceLimitError(
                    f"member {info.filename!r} unpacks to {_size(info.file_size)}", limit, source=source
                )
            return
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
        else:
            shape, _, dtype = np.lib.format.read_array_header_2_0(fh)
        header_bytes = fh.tell()
    if dtype.hasobject:
        raise InvalidInputError(
            f"key {key!r} holds an object array (pickled Python objects); pickles are never loaded",
            f"{accepted}, as numeric (or plain string) arrays",
            source=source,
        )
    if any(n < 0 for n in shape):
        raise InvalidInputError(f"key {key!r} declares the shape {shape}", accepted, source=source)
    count = math.prod(shape)
    declared = count * dtype.itemsize
    held = max(info.file_size - header_bytes, 0)
    what = f"key {key!r} declares shape {shape} of {dtype} ({_size(declared)})"
    if declared > held:
        raise InvalidInputError(
            f"{what} but its member holds only {_size(held)} of data (a forged or truncated header)",
            f"{accepted}, whole arrays as numpy writes them",
            source=source,
        )
    if max(declared, count) > max_array_bytes:
        raise ResourceLimitError(f"{what}, over the limit of {_size(max_array_bytes)}", limit, source=source)


def read_npz(
    file: str | Path | bytes,
    accepted: str,
    source: str | None = None,
    keys: tuple[str, ...] | None = None,
    max_array_bytes: int | None = None,
) -> NpzContents:
    """Read an npz archive from a path or from bytes, safely.

    Args:
        file: a path, or the archive's bytes (e.g. a member of a zip of frames).
        accepted: what the caller accepts, used in every error message.
        source: name shown in error messages (defaults to the path).
        keys: keys to load (those missing are simply absent from ``arrays``); ``None`` loads all.
        max_array_bytes: largest array (or raw member) accepted; ``None``: :data:`MAX_ARRAY_BYTES`.

    Raises:
        InvalidInputError: not an npz, unreadable, holding an object (pickled) array, or a member
            whose header declares more data than the member holds.
        ResourceLimitError: a member larger than ``max_array_bytes`` (checked before any is loaded).
    """
    if max_array_bytes is None:
        max_array_bytes = MAX_ARRAY_BYTES
    if source is None:
        source = str(file) if not isinstance(file, bytes) else "<bytes>"
    try:
        if isinstance(file, bytes):
            head = file[:1]
        else:
            with Path(file).open("rb") as fh:
                head = fh.read(1)
    except FileNotFoundError:
        raise InvalidInputError("file not found", accepted, source=source) from None
    except OSError as err:
        raise InvalidInputError(f"cannot read the file ({err.strerror or err})", accepted, source=source) from None
    handle = io.BytesIO(file) if isinstance(file, bytes) else Path(file)
    if not zipfile.is_zipfile(handle):
        if head == PICKLE_MAGIC:
            problem = "is a Python pickle, not an npz archive; pickles are never loaded"
        elif len(head) == 0:
            problem = "is empty, not an npz archive"
        else:
            problem = "cannot be parsed as an npz (zip) archive"
        raise InvalidInputError(problem, accepted, source=source)
    if isinstance(handle, io.BytesIO):
        handle.seek(0)
    try:
        with np.load(handle, allow_pickle=False) as data:
            all_keys = tuple(data.files)
            for info in data.zip.infolist():
                _check_member(data.zip, info, accepted, source, max_array_bytes)
            wanted = all_keys if keys is None else tuple(k for k in keys if k in all_keys)
            arrays = {k: data[k] for k in wanted}
    except InvalidInputError:
        raise
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, NotImplementedError, RuntimeError) as err:
        # NotImplementedError: an unsupported compression method; RuntimeError: an encrypted member.
        raise InvalidInputError(f"cannot be parsed as an npz archive ({err})", accepted, source=source) from None
    except MemoryError:
        raise ResourceLimitError("not enough memory to load its arrays", f"{accepted}, smaller", source) from None
    return NpzContents(keys=all_keys, arrays=arrays)
