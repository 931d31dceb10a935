"""Decompression bombs for tests, written without holding what they unpack to in memory.

An npz member of N MiB of zeros is one deflate stream: the npy header, then the same self-contained
compressed MiB of zeros N times (each block ends with a full flush, so no block refers to another),
then the final block; the zip around it is written by hand (zipfile cannot take compressed data).
Writing the issue's bomb (three 700 MiB members, about 2 MB on disk) takes well under a second.
"""

from __future__ import annotations

import io
import struct
import zlib
from pathlib import Path

import numpy as np

MIB = 2**20


def _npy_header(num_bytes: int) -> bytes:
    head = io.BytesIO()
    shape = (num_bytes // 12, 3)  # float32 points
    np.lib.format.write_array_header_1_0(head, {"descr": "<f4", "fortran_order": False, "shape": shape})
    return head.getvalue()


def _zero_member(mib: int) -> tuple[bytes, int, int]:
    """(deflated data, crc32, unpacked size) of an npy array of ``mib`` MiB of zeros."""
    header = _npy_header(mib * MIB)
    comp = zlib.compressobj(9, zlib.DEFLATED, -15)
    first = comp.compress(header) + comp.flush(zlib.Z_FULL_FLUSH)
    zero = bytes(MIB)
    block = comp.compress(zero) + comp.flush(zlib.Z_FULL_FLUSH)
    data = first + block * mib + comp.flush()
    crc = zlib.crc32(header)
    for _ in range(mib):
        crc = zlib.crc32(zero, crc)
    return data, crc, len(header) + mib * MIB


def write_zip(path: Path, members: list[tuple[str, bytes, int, int, int]]) -> Path:
    """A zip of ``(name, data, crc, unpacked size, method)`` members (method 8 deflate, 0 stored)."""
    out = io.BytesIO()
    central = []
    for name, data, crc, size, method in members:
        raw = name.encode()
        offset = out.tell()
        out.write(
            struct.pack("<4sHHHHHIIIHH", b"PK\x03\x04", 20, 0, method, 0, 0x21, crc, len(data), size, len(raw), 0)
        )
        out.write(raw)
        out.write(data)
        central.append(
            struct.pack(
                "<4sHHHHHHIIIHHHHHII",
                *(b"PK\x01\x02", 20, 20, 0, method, 0, 0x21, crc, len(data), size, len(raw), 0, 0, 0, 0, 0, offset),
            )
            + raw
        )
    start = out.tell()
    for entry in central:
        out.write(entry)
    end = out.tell()
    out.write(struct.pack("<4sHHHHIIH", b"PK\x05\x06", 0, 0, len(central), len(central), end - start, start, 0))
    path.write_bytes(out.getvalue())
    return path


def zero_npz(path: Path, names: tuple[str, ...], mib: int = 700, extra: dict[str, np.ndarray] | None = None) -> Path:
    """An npz whose members ``names`` each unpack to ``mib`` MiB of zeros (plus ``extra`` real arrays)."""
    data, crc, size = _zero_member(mib)
    members = [(f"{n}.npy", data, crc, size, 8) for n in names]
    for key, arr in (extra or {}).items():
        buf = io.BytesIO()
        np.save(buf, arr)
        raw = buf.getvalue()
        members.append((f"{key}.npy", raw, zlib.crc32(raw), len(raw), 0))
    return write_zip(path, members)


def stored_zip(path: Path, files: dict[str, Path]) -> Path:
    """A zip holding ``files`` stored (not compressed): its own ratio is 1 whatever they unpack to."""
    members = []
    for name, src in files.items():
        raw = src.read_bytes()
        members.append((name, raw, zlib.crc32(raw), len(raw), 0))
    return write_zip(path, members)
