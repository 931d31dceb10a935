"""Zip archives given by users: member names that would escape the folder they are unpacked into.

A member named ``../x.npz``, ``a/../../x.npz``, ``/etc/x.npz`` or ``C:\\x.npz`` would land outside
the target folder of a careless extractor ("zip slip"). fite_core never extracts such archives to
disk by member name, but an archive holding one is malformed or hostile, so it is refused whole
(:func:`check_member_names`) rather than read in part.
"""

from __future__ import annotations

import re
import zipfile

from fite_core.errors import InvalidInputError

_DRIVE = re.compile(r"^[A-Za-z]:")
SAFE_NAMES_ACCEPTED = "member names relative to the archive's root (no absolute paths, drive letters or '..')"


def escaping_name(name: str) -> str | None:
    """Why the member name ``name`` escapes the archive's root (``None`` when it does not)."""
    normal = name.replace("\\", "/")
    if normal.startswith("/"):
        return "an absolute path"
    if _DRIVE.match(normal):
        return "a path with a drive letter"
    if ".." in normal.split("/"):
        return "a path leading out of the archive ('..')"
    return None


def check_member_names(archive: zipfile.ZipFile, accepted: str, source: str | None) -> None:
    """Refuse ``archive`` when one of its member names escapes its root (:func:`escaping_name`); the
    error names the member."""
    for info in archive.infolist():
        why = escaping_name(info.filename)
        if why is not None:
            raise InvalidInputError(
                f"member {info.filename!r} is {why}; a zip whose member names escape its folder is not accepted",
                f"{accepted}, with {SAFE_NAMES_ACCEPTED}",
                source,
            )
