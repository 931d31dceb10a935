"""Byte-reproducible artefact writers for the synthetic data set (atomic, like every artefact).

``numpy.savez`` stamps each zip member with the current time, so two identical runs would give
different bytes. These writers produce the same npz layout (one ``.npy`` member per key, readable
by ``numpy.load`` and :func:`fite_core.data.scan.load_scan`) with a fixed timestamp, and JSON with
sorted keys.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from fite_core.atomic import atomic_open
from fite_core.config_io import plain_values
from fite_core.data.scan import Scan

# The earliest date a zip archive can store: used for every member so the bytes never depend on time.
ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)
JSON_INDENT = 2


def write_npz_reproducible(path: str | Path, arrays: dict[str, np.ndarray], compress: bool = False) -> Path:
    """Write arrays as an npz whose bytes depend only on the arrays (atomically)."""
    path = Path(path)
    method = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with atomic_open(path, "wb") as fh, zipfile.ZipFile(fh, mode="w", compression=method, allowZip64=True) as zf:
        for key in arrays:
            info = zipfile.ZipInfo(f"{key}.npy", date_time=ZIP_EPOCH)
            info.compress_type = method
            info.external_attr = 0o600 << 16
            with zf.open(info, "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.ascontiguousarray(arrays[key]), allow_pickle=False)
    return path


def write_scan(path: str | Path, scan: Scan, betas: np.ndarray | None = None) -> Path:
    """A FITE scan npz (the keys of :func:`fite_core.data.scan.save_scan`, plus the fit's ``betas``
    when given), byte-reproducible."""
    arrays = scan.to_npz_dict()
    if betas is not None:
        arrays["betas"] = np.asarray(betas, dtype=np.float64)  # the true shape, exactly
    return write_npz_reproducible(path, arrays)


def write_json(path: str | Path, obj: Any) -> Path:
    """Write JSON (sorted keys, numpy values made plain) atomically."""
    path = Path(path)
    text = json.dumps(plain_values(obj), indent=JSON_INDENT, sort_keys=True) + "\n"
    with atomic_open(path, "w") as fh:
        fh.write(text)
    return path
