"""Safe reading of ``.npz`` archives: never unpickle, refuse object arrays, clear errors.

Every ``np.load`` in fite_core.data goes through :func:`read_npz`, which

- refuses anything that is not a zip archive (a ``.npy`` file or a pickle renamed to ``.npz``);
- opens it with ``allow_pickle=False``;
- inspects the header of *every* member (cheaply, without reading its data) and refuses the
  archive if one holds an object array (``dtype=object``: its data would be a pickle);
- loads only the requested keys (or all), so a large scan used as a pose frame costs little.
"""

from __future__ import annotations

import io
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fite_core.errors import InvalidInputError

PICKLE_MAGIC = b"\x80"  # first byte of a pickle of protocol 2 or later
NPY_SUFFIX = ".npy"


@dataclass(frozen=True)
class NpzContents:
    """Arrays read from an npz archive.

    Attributes:
        keys: every key the archive holds (loaded or not).
        arrays: the loaded arrays, by key.
    """

    keys: tuple[str, ...]
    arrays: dict[str, np.ndarray]


def _member_has_objects(archive: zipfile.ZipFile, member: str) -> bool:
    with archive.open(member) as fh:
        version = np.lib.format.read_magic(fh)
        if version == (1, 0):
            _, _, dtype = np.lib.format.read_array_header_1_0(fh)
        else:
            _, _, dtype = np.lib.format.read_array_header_2_0(fh)
    return bool(dtype.hasobject)


def read_npz(
    file: str | Path | bytes, accepted: str, source: str | None = None, keys: tuple[str, ...] | None = None
) -> NpzContents:
    """Read an npz archive from a path or from bytes, safely.

    Args:
        file: a path, or the archive's bytes (e.g. a member of a zip of frames).
        accepted: what the caller accepts, used in every error message.
        source: name shown in error messages (defaults to the path).
        keys: keys to load (those missing are simply absent from ``arrays``); ``None`` loads all.

    Raises:
        InvalidInputError: not an npz, unreadable, or holding an object (pickled) array.
    """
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
            for member in data.zip.namelist():
                if member.endswith(NPY_SUFFIX) and _member_has_objects(data.zip, member):
                    key = member[: -len(NPY_SUFFIX)]
                    raise InvalidInputError(
                        f"key {key!r} holds an object array (pickled Python objects); pickles are never loaded",
                        f"{accepted}, as numeric (or plain string) arrays",
                        source=source,
                    )
            wanted = all_keys if keys is None else tuple(k for k in keys if k in all_keys)
            arrays = {k: data[k] for k in wanted}
    except InvalidInputError:
        raise
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as err:
        raise InvalidInputError(f"cannot be parsed as an npz archive ({err})", accepted, source=source) from None
    return NpzContents(keys=all_keys, arrays=arrays)
