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
- with ``allowed``, refuses an archive holding a member outside the keys its format allows, before
  anything is inflated (a scan npz with unknown keys is refused whole);
- loads only the requested keys (or all), so a large scan used as a pose frame costs little: a member
  that is not asked for is never inflated (its header alone is read);
- before loading, refuses a member whose declared size is more than :data:`MAX_RATIO` times its
  compressed size (beyond :data:`RATIO_FLOOR_BYTES`: real arrays compress a few times at most, a bomb of
  zeros a thousand times), and takes the declared sizes of the loaded members from an optional
  :class:`DecompressionBudget` shared by every archive of one input (an upload, a zip of scans), so the
  memory an input costs is bounded by the budget, whatever its archives claim.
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
# Most a loaded member may inflate relative to its compressed size (members over RATIO_FLOOR_BYTES only).
MAX_RATIO = 100.0
RATIO_FLOOR_BYTES = 2**20


class DecompressionBudget:
    """Bytes the archives of one input may inflate in all (shared by every :func:`read_npz` of that input).

    Attributes:
        limit_bytes: the total.
        used_bytes: taken so far.
    """

    def __init__(self, limit_bytes: int) -> None:
        self.limit_bytes = int(limit_bytes)
        self.used_bytes = 0

    def take(self, num_bytes: int, what: str, accepted: str, source: str | None) -> None:
        """Count ``num_bytes`` more; :class:`ResourceLimitError` (nothing counted) when over the total."""
        if self.used_bytes + num_bytes > self.limit_bytes:
            raise ResourceLimitError(
                f"{what} unpacks to {_size(num_bytes)}, over the input's budget of {_size(self.limit_bytes)} "
                f"unpacked ({_size(self.used_bytes)} already used)",
                f"{accepted}, unpacking to at most {_size(self.limit_bytes)} in all",
                source=source,
            )
        self.used_bytes += num_bytes


def member_key(name: str) -> str:
    """The key numpy gives an npz member (its name without ``.npy``)."""
    return name[: -len(NPY_SUFFIX)] if name.endswith(NPY_SUFFIX) else name


def check_ratio(info: zipfile.ZipInfo, accepted: str, source: str | None, max_ratio: float | None = None) -> None:
    """Refuse a zip member that declares more than ``max_ratio`` (default :data:`MAX_RATIO`) times its
    compressed size (over :data:`RATIO_FLOOR_BYTES`): a decompression bomb; reads nothing."""
    if max_ratio is None:
        max_ratio = MAX_RATIO
    if info.file_size > RATIO_FLOOR_BYTES and info.file_size > max_ratio * max(info.compress_size, 1):
        ratio = info.file_size / max(info.compress_size, 1)
        raise ResourceLimitError(
            f"member {info.filename!r} unpacks to {_size(info.file_size)} from {_size(info.compress_size)} "
            f"({ratio:.0f} times; a decompression bomb)",
            f"{accepted}, whose members unpack to at most {max_ratio:g} times their compressed size",
            source=source,
        )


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
    key = member_key(info.filename)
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


def _check_allowed(infos: list[zipfile.ZipInfo], allowed: tuple[str, ...], accepted: str, source: str) -> None:
    unknown = [i.filename for i in infos if member_key(i.filename) not in allowed]
    if unknown:
        raise InvalidInputError(
            f"the archive holds members that are not keys of this format: {unknown[:5]}",
            f"{accepted}; allowed keys: {', '.join(allowed)}",
            source=source,
        )


def read_npz(
    file: str | Path | bytes,
    accepted: str,
    source: str | None = None,
    keys: tuple[str, ...] | None = None,
    max_array_bytes: int | None = None,
    allowed: tuple[str, ...] | None = None,
    budget: DecompressionBudget | None = None,
) -> NpzContents:
    """Read an npz archive from a path or from bytes, safely.

    Args:
        file: a path, or the archive's bytes (e.g. a member of a zip of frames).
        accepted: what the caller accepts, used in every error message.
        source: name shown in error messages (defaults to the path).
        keys: keys to load (those missing are simply absent from ``arrays``); ``None`` loads all.
        max_array_bytes: largest array (or raw member) accepted; ``None``: :data:`MAX_ARRAY_BYTES`.
        allowed: the keys the format allows (``None``: any); another member refuses the archive before
            anything is inflated.
        budget: the input's :class:`DecompressionBudget`, charged the declared sizes of the loaded keys.

    Raises:
        InvalidInputError: not an npz, unreadable, a member outside ``allowed``, holding an object
            (pickled) array, or a member whose header declares more data than the member holds.
        ResourceLimitError: a member larger than ``max_array_bytes``, a loaded member over
            :data:`MAX_RATIO`, or loaded keys over ``budget`` (all checked before any is loaded).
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
            infos = data.zip.infolist()
            if allowed is not None:
                _check_allowed(infos, allowed, accepted, source)
            for info in infos:
                _check_member(data.zip, info, accepted, source, max_array_bytes)
            wanted = all_keys if keys is None else tuple(k for k in keys if k in all_keys)
            loaded = [i for i in infos if member_key(i.filename) in wanted]
            for info in loaded:
                check_ratio(info, accepted, source)
            if budget is not None:
                budget.take(sum(i.file_size for i in loaded), f"{source}'s arrays {list(wanted)}", accepted, source)
            arrays = {k: data[k] for k in wanted}
    except InvalidInputError:
        raise
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, NotImplementedError, RuntimeError) as err:
        # NotImplementedError: an unsupported compression method; RuntimeError: an encrypted member.
        raise InvalidInputError(f"cannot be parsed as an npz archive ({err})", accepted, source=source) from None
    except MemoryError:
        raise ResourceLimitError("not enough memory to load its arrays", f"{accepted}, smaller", source) from None
    return NpzContents(keys=all_keys, arrays=arrays)
