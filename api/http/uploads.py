"""Streaming ``multipart/form-data`` uploads to disk, with a size limit.

:func:`receive_form` parses the request body while it arrives (python-multipart's streaming
``MultipartParser`` over ``request.stream()``): each file part goes straight into its own file in a
new per-request folder (``tempfile.mkdtemp`` inside ``dest_dir``), hashed with sha256 as it is
written, never held whole in memory; the file writes run in a worker thread, off the event loop.
Text fields are kept in memory, each capped at :data:`TEXT_FIELD_LIMIT` bytes.

Every refusal is an :class:`~api.http.errors.ApiError`, raised after the per-request folder has been
removed, so a refused upload leaves nothing on disk:

=====  ==========================================================================================
415    the Content-Type is not ``multipart/form-data`` with a boundary
413    a declared Content-Length over the limit (before any of the body is read); the body read so
       far over the limit (reading stops at once); a text field over :data:`TEXT_FIELD_LIMIT`
422    a field name that is not accepted (the answer names those accepted); a field sent twice;
       a required file missing; a text field that is not UTF-8 or holds a NUL character
400    a malformed body: bad multipart syntax, a part without ``Content-Disposition: form-data;
       name=...``, a body that ends before the closing boundary, a bad Content-Length
=====  ==========================================================================================

The limit counts the bytes of the whole request body (multipart framing included).

A part is a file or a text field by its *name*: a name of ``file_fields`` is stored as a file whether
or not the client sent a ``filename``, a name of ``text_fields`` is kept as text. A file part with an
empty file name and no content (what a browser sends for a file input left empty) counts as not sent.

Use::

    async with await receive_form(request, tmp, limit_bytes=..., file_fields={"mesh"}) as form:
        store(form.files["mesh"].path)
    # the folder is gone here, whatever happened
"""

from __future__ import annotations

import hashlib
import logging
import re
import shutil
import tempfile
import unicodedata
from collections.abc import Callable, Collection
from contextlib import aclosing
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import anyio.to_thread
from python_multipart import MultipartParser
from python_multipart.exceptions import FormParserError
from python_multipart.multipart import parse_options_header
from starlette.requests import Request

from api.http.errors import ApiError

log = logging.getLogger(__name__)

TEXT_FIELD_LIMIT = 64 * 1024
MAX_FILENAME_CHARS = 255
_MULTIPART = "multipart/form-data"
_ACCEPTED_TYPE = "multipart/form-data with a boundary parameter"
_DEFAULT_FILE_TYPE = "application/octet-stream"
_UNSAFE_NAME_CHARS = re.compile(r"[^A-Za-z0-9_.-]")


@dataclass(frozen=True)
class ReceivedFile:
    """One uploaded file, on disk.

    Attributes:
        path: where it is (inside :attr:`ReceivedForm.directory`).
        filename: the client's file name for display: its last path component only, without control
            characters, at most 255 characters; ``""`` when none was sent.
        content_type: the part's Content-Type (``application/octet-stream`` when none was sent).
        size: its size in bytes.
        sha256: the hex sha256 of its bytes.
    """

    path: Path
    filename: str
    content_type: str
    size: int
    sha256: str


@dataclass
class ReceivedForm:
    """A received form: its files on disk and its text fields.

    Call :meth:`cleanup` (or use it as a context manager, ``async with`` or ``with``) to remove
    :attr:`directory` and every file in it once the files have been moved or copied elsewhere.
    """

    files: dict[str, ReceivedFile]
    fields: dict[str, str]
    directory: Path

    def cleanup(self) -> None:
        """Remove :attr:`directory` and what is left in it (idempotent)."""
        shutil.rmtree(self.directory, ignore_errors=True)

    async def __aenter__(self) -> ReceivedForm:
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.cleanup()

    def __enter__(self) -> ReceivedForm:
        return self

    def __exit__(self, *exc: object) -> None:
        self.cleanup()


def sanitise_filename(raw: str) -> str:
    """A client's file name made safe to display: basename only, no control characters."""
    name = re.split(r"[/\\]", raw)[-1]
    name = "".join(c for c in name if unicodedata.category(c) not in ("Cc", "Cf", "Zl", "Zp")).strip()
    if name in (".", ".."):
        return ""
    return name[:MAX_FILENAME_CHARS]


@dataclass
class _FilePart:
    name: str
    path: Path
    filename: str
    content_type: str
    size: int = 0
    handle: BinaryIO | None = None
    digest: hashlib._Hash = field(default_factory=hashlib.sha256)


@dataclass
class _TextPart:
    name: str
    data: bytearray = field(default_factory=bytearray)


class _Receiver:
    """The parser's callbacks. They run inside ``parser.write``, synchronously: file work is queued
    in :attr:`ops` and done by :meth:`flush` in a worker thread after each chunk."""

    def __init__(
        self, directory: Path, file_fields: Collection[str], text_fields: Collection[str], accepted: str
    ) -> None:
        self.directory = directory
        self.file_fields = set(file_fields)
        self.text_fields = set(text_fields)
        self.accepted = accepted
        self.files: dict[str, _FilePart] = {}
        self.opened: list[_FilePart] = []
        self._file_count = 0
        self.fields: dict[str, str] = {}
        self.seen: set[str] = set()
        self.ops: list[Callable[[], None]] = []
        self.ended = False
        self._headers: list[tuple[bytes, bytes]] = []
        self._hname = bytearray()
        self._hvalue = bytearray()
        self._part: _FilePart | _TextPart | None = None

    # -- parser callbacks --------------------------------------------------------------------

    def on_part_begin(self) -> None:
        self._headers = []
        self._part = None

    def on_header_field(self, data: bytes, start: int, end: int) -> None:
        self._hname += data[start:end]

    def on_header_value(self, data: bytes, start: int, end: int) -> None:
        self._hvalue += data[start:end]

    def on_header_end(self) -> None:
        self._headers.append((bytes(self._hname).strip().lower(), bytes(self._hvalue).strip()))
        self._hname = bytearray()
        self._hvalue = bytearray()

    def on_headers_finished(self) -> None:
        headers = dict(self._headers)
        disposition, options = parse_options_header(headers.get(b"content-disposition"))
        if disposition != b"form-data" or b"name" not in options:
            raise ApiError(
                400,
                "a part of the multipart body has no 'Content-Disposition: form-data; name=...' header",
                "parts with a Content-Disposition: form-data header naming the field",
            )
        name = options[b"name"].decode("utf-8", errors="replace")
        if name not in self.file_fields and name not in self.text_fields:
            raise ApiError(422, f"unknown form field {name!r}", self.accepted, extra={"field": name})
        if name in self.seen:
            raise ApiError(
                422,
                f"form field {name!r} is sent more than once",
                f"each field once; {self.accepted}",
                extra={"field": name},
            )
        self.seen.add(name)
        if name in self.text_fields:
            self._part = _TextPart(name)
            return
        filename = sanitise_filename(options.get(b"filename", b"").decode("utf-8", errors="replace"))
        ctype = headers.get(b"content-type", b"").decode("latin-1").strip() or _DEFAULT_FILE_TYPE
        self._file_count += 1
        path = self.directory / f"{self._file_count:02d}-{_UNSAFE_NAME_CHARS.sub('_', name)[:64]}"
        part = _FilePart(name, path, filename, ctype)
        self.files[name] = part
        self._part = part

        def open_file() -> None:
            part.handle = open(part.path, "xb")  # closed by close_file, or by close_all on a refusal
            self.opened.append(part)

        self.ops.append(open_file)

    def on_part_data(self, data: bytes, start: int, end: int) -> None:
        part = self._part
        if isinstance(part, _TextPart):
            if len(part.data) + (end - start) > TEXT_FIELD_LIMIT:
                raise ApiError(
                    413,
                    f"text field {part.name!r} is longer than {TEXT_FIELD_LIMIT} bytes",
                    f"text fields of at most {TEXT_FIELD_LIMIT} bytes (64 KiB)",
                    extra={"field": part.name},
                )
            part.data += data[start:end]
        elif isinstance(part, _FilePart):
            piece = memoryview(data)[start:end]  # no copy; written before the next chunk is parsed
            part.size += len(piece)

            def write() -> None:
                assert part.handle is not None
                part.handle.write(piece)
                part.digest.update(piece)

            self.ops.append(write)

    def on_part_end(self) -> None:
        part = self._part
        self._part = None
        if isinstance(part, _TextPart):
            try:
                self.fields[part.name] = part.data.decode("utf-8")
            except UnicodeDecodeError:
                raise ApiError(
                    422, f"text field {part.name!r} is not UTF-8", "UTF-8 text", extra={"field": part.name}
                ) from None
            if "\x00" in self.fields[part.name]:
                raise ApiError(
                    422,
                    f"text field {part.name!r} holds a NUL character",
                    "text without NUL characters (U+0000)",
                    extra={"field": part.name},
                )
        elif isinstance(part, _FilePart):
            empty_browser_input = part.filename == "" and part.size == 0

            def close_file() -> None:
                assert part.handle is not None
                part.handle.close()
                part.handle = None
                if empty_browser_input:
                    part.path.unlink()

            if empty_browser_input:
                del self.files[part.name]
            self.ops.append(close_file)

    def on_end(self) -> None:
        self.ended = True

    def callbacks(self) -> dict[str, Callable[..., None]]:
        return {
            "on_part_begin": self.on_part_begin,
            "on_part_data": self.on_part_data,
            "on_part_end": self.on_part_end,
            "on_header_field": self.on_header_field,
            "on_header_value": self.on_header_value,
            "on_header_end": self.on_header_end,
            "on_headers_finished": self.on_headers_finished,
            "on_end": self.on_end,
        }

    # -- file work ---------------------------------------------------------------------------

    def flush(self) -> None:
        ops, self.ops = self.ops, []
        for op in ops:
            op()

    def close_all(self) -> None:
        for part in self.opened:
            if part.handle is not None:
                part.handle.close()
                part.handle = None


def _accepted_fields(file_fields: Collection[str], text_fields: Collection[str]) -> str:
    parts = []
    if file_fields:
        parts.append("file fields " + ", ".join(repr(f) for f in sorted(file_fields)))
    if text_fields:
        parts.append("text fields " + ", ".join(repr(f) for f in sorted(text_fields)))
    return "; ".join(parts) or "no fields"


def _check_headers(request: Request, limit_bytes: int) -> bytes:
    """The boundary, after the checks that need no body (415, 413, 400)."""
    ctype, params = parse_options_header(request.headers.get("content-type"))
    boundary = params.get(b"boundary", b"")
    if ctype != _MULTIPART.encode() or not boundary:
        got = request.headers.get("content-type") or "none"
        raise ApiError(415, f"Content-Type {got!r} is not accepted here", _ACCEPTED_TYPE)
    declared = request.headers.get("content-length")
    if declared is not None:
        if not declared.strip().isdigit():
            raise ApiError(400, f"Content-Length {declared!r} is not a number of bytes", "a decimal Content-Length")
        if int(declared) > limit_bytes:
            raise ApiError(
                413,
                f"the request body of {int(declared)} bytes is over the limit of {limit_bytes} bytes",
                f"a request body of at most {limit_bytes} bytes",
            )
    return boundary


async def receive_form(
    request: Request,
    dest_dir: Path,
    *,
    limit_bytes: int,
    file_fields: Collection[str],
    text_fields: Collection[str] = (),
    required_files: Collection[str] = (),
) -> ReceivedForm:
    """Receive a ``multipart/form-data`` body into a new folder inside ``dest_dir``.

    Args:
        request: the request; its body must not have been read.
        dest_dir: where the per-request folder is made (created if missing).
        limit_bytes: the most bytes the whole request body may have.
        file_fields: the names of the accepted file fields.
        text_fields: the names of the accepted text fields.
        required_files: the file fields that must be sent (a subset of ``file_fields``).

    Returns:
        The form; the caller must :meth:`~ReceivedForm.cleanup` it (or use it as a context manager).

    Raises:
        ApiError: 415, 413, 422 or 400 as the module's documentation says; nothing is left on disk then.
        ValueError: inconsistent arguments (a programming error).
    """
    if limit_bytes < 1:
        raise ValueError(f"limit_bytes must be positive, not {limit_bytes}")
    if set(file_fields) & set(text_fields):
        raise ValueError(f"fields both file and text: {sorted(set(file_fields) & set(text_fields))}")
    if not set(required_files) <= set(file_fields):
        raise ValueError(f"required files not among the file fields: {sorted(set(required_files) - set(file_fields))}")
    boundary = _check_headers(request, limit_bytes)

    dest_dir = Path(dest_dir)
    dest_dir.mkdir(parents=True, exist_ok=True)
    directory = Path(tempfile.mkdtemp(prefix="upload-", dir=dest_dir))
    receiver = _Receiver(directory, file_fields, text_fields, _accepted_fields(file_fields, text_fields))
    try:
        try:
            parser = MultipartParser(boundary, receiver.callbacks())  # type: ignore[arg-type]
        except FormParserError as e:
            raise ApiError(415, f"bad multipart boundary ({e})", _ACCEPTED_TYPE) from None
        total = 0
        async with aclosing(request.stream()) as stream:
            async for chunk in stream:
                if not chunk:
                    continue
                total += len(chunk)
                if total > limit_bytes:
                    raise ApiError(
                        413,
                        f"the request body is over the limit of {limit_bytes} bytes",
                        f"a request body of at most {limit_bytes} bytes",
                    )
                try:
                    parser.write(chunk)
                except FormParserError as e:
                    raise ApiError(400, f"malformed multipart body ({e})", "a multipart/form-data body") from None
                if receiver.ops:
                    await anyio.to_thread.run_sync(receiver.flush)
        parser.finalize()
        if not receiver.ended:
            raise ApiError(
                400,
                f"the multipart body ends after {total} bytes, before its closing boundary (truncated)",
                "a complete multipart/form-data body",
            )
        missing = sorted(set(required_files) - set(receiver.files))
        if missing:
            raise ApiError(
                422,
                "missing file field" + ("s " if len(missing) > 1 else " ") + ", ".join(repr(m) for m in missing),
                "a form with the file fields " + ", ".join(repr(f) for f in sorted(required_files)),
                extra={"field": missing[0]},
            )
    except BaseException:
        receiver.close_all()
        shutil.rmtree(directory, ignore_errors=True)
        raise

    files = {
        name: ReceivedFile(p.path, p.filename, p.content_type, p.size, p.digest.hexdigest())
        for name, p in receiver.files.items()
    }
    log.debug("received %d bytes: files %s, fields %s in %s", total, list(files), list(receiver.fields), directory)
    return ReceivedForm(files=files, fields=dict(receiver.fields), directory=directory)


__all__ = ["TEXT_FIELD_LIMIT", "ReceivedFile", "ReceivedForm", "receive_form", "sanitise_filename"]
