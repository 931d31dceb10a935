"""Conditional (``If-None-Match``) and ranged (``Range``, ``If-Range``) responses for downloads.

:func:`download_response` serves either bytes in memory or a file, streamed in 64 KiB chunks, with:

- ``ETag`` (strong, quoted), ``Accept-Ranges: bytes``, ``Cache-Control`` and, given a file name,
  ``Content-Disposition: attachment`` on every response it returns (200, 206, 304);
- ``If-None-Match`` (a list of tags or ``*``, weak comparison) matching the tag → 304 without a body;
- one ``Range`` of bytes (``bytes=a-b``, ``bytes=a-``, ``bytes=-n``) → 206 with ``Content-Range``;
  a ``Range`` that asks for several ranges, each well formed, is answered with the whole body (200),
  as RFC 9110 allows (no ``multipart/byteranges``);
- ``If-Range`` with an entity tag that is not this one (strong comparison), or with a date (these
  responses carry no ``Last-Modified``) → the ``Range`` is ignored and the whole body sent (200);
- a malformed or unsatisfiable ``Range`` → :class:`~api.http.errors.ApiError` 416 with
  ``Content-Range: bytes */size`` (a problem+json body, with ``ETag``, ``Accept-Ranges`` and
  ``Cache-Control`` but no ``Content-Disposition``);
- ``HEAD``: the headers of the ``GET`` answer (``Content-Length`` included) without a body, and the
  file is not opened.

``If-None-Match`` is evaluated before ``Range`` (RFC 9110 section 13.2.2).
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar
from urllib.parse import quote

import anyio
from fastapi import APIRouter
from starlette.requests import Request
from starlette.responses import Response, StreamingResponse

from api.http.errors import ApiError

log = logging.getLogger(__name__)

Endpoint = TypeVar("Endpoint", bound=Callable[..., object])

CHUNK_BYTES = 64 * 1024
DEFAULT_CACHE_CONTROL = "private, max-age=0, must-revalidate"

_ETAGC = re.compile(r"^[\x21\x23-\x7e\x80-\xff]*$")  # RFC 9110 etagc: no space, no DQUOTE, no controls
_TAG_IN_LIST = re.compile(r'\s*(?:(W/)?"([^"]*)"|(\*))\s*(?:,|$)')
_RANGE_SPEC = re.compile(r"^\s*(\d*)\s*-\s*(\d*)\s*$")


@dataclass(frozen=True)
class ByteRange:
    """An inclusive byte range ``first``..``last`` of a body of ``size`` bytes."""

    first: int
    last: int
    size: int

    @property
    def length(self) -> int:
        return self.last - self.first + 1

    def content_range(self) -> str:
        return f"bytes {self.first}-{self.last}/{self.size}"


def quote_etag(etag: str) -> str:
    """``etag`` as a strong entity tag: quoted (kept as is if already quoted).

    Raises:
        ValueError: a weak tag, or characters an entity tag cannot hold (a programming error).
    """
    if etag.startswith("W/"):
        raise ValueError(f"download ETag {etag!r} is weak; a strong tag is needed for ranges")
    opaque = etag[1:-1] if len(etag) >= 2 and etag[0] == etag[-1] == '"' else etag
    if not opaque or not _ETAGC.match(opaque):
        raise ValueError(f"download ETag {etag!r} is empty or holds a quote, space or control character")
    return f'"{opaque}"'


def _parse_tag_list(value: str) -> list[tuple[bool, str]] | None:
    """The tags of an ``If-None-Match`` value as (weak, opaque); ``[(False, '*')]`` for ``*``;
    ``None`` when the value cannot be parsed."""
    tags: list[tuple[bool, str]] = []
    pos = 0
    value = value.strip()
    while pos < len(value):
        m = _TAG_IN_LIST.match(value, pos)
        if m is None or m.end() == pos:
            return None
        if m.group(3):
            tags.append((False, "*"))
        else:
            tags.append((bool(m.group(1)), m.group(2)))
        pos = m.end()
    return tags


def if_none_match_hits(header: str | None, etag: str) -> bool:
    """Whether an ``If-None-Match`` value matches ``etag`` (quoted) by weak comparison."""
    if header is None:
        return False
    tags = _parse_tag_list(header)
    if not tags:
        return False  # an unparsable condition is ignored (the full answer is always correct)
    opaque = etag[1:-1]
    return any(t == "*" or t == opaque for _, t in tags)


def if_range_allows(header: str | None, etag: str) -> bool:
    """Whether a ``Range`` may be honoured given ``If-Range``: absent, or this exact strong tag."""
    if header is None:
        return True
    return header.strip() == etag  # a weak tag or a date never matches (RFC 9110 section 13.1.5)


def _range_error(size: int, problem: str, common: dict[str, str]) -> ApiError:
    accepted = (
        f"a byte range within 0-{size - 1} (bytes=first-last, bytes=first- or bytes=-suffix_length)"
        if size > 0
        else "no Range: the content is empty"
    )
    return ApiError(416, problem, accepted, headers={**common, "Content-Range": f"bytes */{size}"})


def parse_range(header: str, size: int, common: dict[str, str] | None = None) -> ByteRange | None:
    """The byte range a ``Range`` value asks for, clamped to ``size``.

    Returns ``None`` for several ranges (the caller then sends the whole body).

    Raises:
        ApiError: 416 for a malformed or unsatisfiable range.
    """
    common = common or {}
    unit, eq, specs = header.partition("=")
    if not eq or unit.strip().lower() != "bytes":
        raise _range_error(size, f"malformed Range {header!r}: not a bytes range", common)
    parts = specs.split(",")
    parsed = []
    for spec in parts:
        m = _RANGE_SPEC.match(spec)
        if m is None or (not m.group(1) and not m.group(2)):
            raise _range_error(size, f"malformed Range {header!r}", common)
        first = int(m.group(1)) if m.group(1) else None
        last = int(m.group(2)) if m.group(2) else None
        if first is not None and last is not None and last < first:
            raise _range_error(size, f"malformed Range {header!r}: the last byte is before the first", common)
        parsed.append((first, last))
    if len(parsed) > 1:
        return None
    first, last = parsed[0]
    if first is None:  # suffix: the last `last` bytes
        assert last is not None
        if last == 0 or size == 0:
            raise _range_error(size, f"Range {header!r} selects no byte of {size}", common)
        return ByteRange(max(size - last, 0), size - 1, size)
    if first >= size:
        raise _range_error(size, f"Range {header!r} starts beyond the {size} bytes of the content", common)
    return ByteRange(first, size - 1 if last is None else min(last, size - 1), size)


def content_disposition(filename: str) -> str:
    """``attachment; filename="..."`` with an ASCII fallback and ``filename*`` for other characters."""
    clean = "".join(c for c in filename if c.isprintable() and c not in "\r\n")
    clean = clean.replace("/", "_").replace("\\", "_") or "download"
    ascii_name = "".join(c if 0x20 <= ord(c) < 0x7F and c != '"' else "_" for c in clean)
    value = f'attachment; filename="{ascii_name}"'
    if ascii_name != clean:
        value += f"; filename*=UTF-8''{quote(clean, safe='')}"
    return value


async def _file_chunks(path: Path, first: int, length: int) -> AsyncIterator[bytes]:
    remaining = length
    async with await anyio.open_file(path, "rb") as f:
        if first:
            await f.seek(first)
        while remaining > 0:
            chunk = await f.read(min(CHUNK_BYTES, remaining))
            if not chunk:
                log.warning("%s ended %d bytes early while being sent", path, remaining)
                return
            remaining -= len(chunk)
            yield chunk


def download_response(
    request: Request,
    *,
    etag: str,
    media_type: str,
    path: Path | None = None,
    data: bytes | None = None,
    filename: str | None = None,
    cache_control: str = DEFAULT_CACHE_CONTROL,
) -> Response:
    """The answer to a download request of ``data`` or of the file at ``path`` (exactly one).

    Args:
        request: the request (its method and its ``If-None-Match``, ``Range`` and ``If-Range`` headers).
        etag: the content's strong entity tag, quoted or not (e.g. its sha256 in hex).
        media_type: the ``Content-Type`` of the content.
        path: a file to stream (it must exist; it is read in 64 KiB chunks, never whole).
        data: bytes to send.
        filename: the name proposed to the client (``Content-Disposition: attachment``), or none.
        cache_control: the ``Cache-Control`` value.

    Raises:
        ApiError: 416 for a malformed or unsatisfiable ``Range``.
        ValueError: both or neither of ``path`` and ``data``, or an invalid ``etag``.
    """
    if (path is None) == (data is None):
        raise ValueError("download_response needs exactly one of path and data")
    tag = quote_etag(etag)
    common = {"ETag": tag, "Accept-Ranges": "bytes", "Cache-Control": cache_control}
    headers = dict(common)
    if filename is not None:
        headers["Content-Disposition"] = content_disposition(filename)

    if if_none_match_hits(request.headers.get("if-none-match"), tag):
        return Response(status_code=304, headers=headers)

    size = os.stat(path).st_size if path is not None else len(data)  # type: ignore[arg-type]
    rng: ByteRange | None = None
    range_header = request.headers.get("range")
    if range_header is not None and if_range_allows(request.headers.get("if-range"), tag):
        rng = parse_range(range_header, size, common)
    first, length, status = (rng.first, rng.length, 206) if rng else (0, size, 200)
    if rng is not None:
        headers["Content-Range"] = rng.content_range()
    headers["Content-Length"] = str(length)

    if request.method == "HEAD":
        return Response(status_code=status, headers=headers, media_type=media_type)
    if data is not None:
        body = bytes(data)
        return Response(body if length == size else body[first : first + length], status, headers, media_type)
    assert path is not None
    return StreamingResponse(_file_chunks(Path(path), first, length), status, headers, media_type)


def head_too(router: APIRouter, path: str) -> Callable[[Endpoint], Endpoint]:
    """Registers a download endpoint on ``path`` for ``HEAD`` as well (FastAPI answers only the methods a
    route declares; clients and caches ask ``HEAD`` for a file's size and tag). The same function, so the
    same checks, the router's dependencies (the API key) included; :func:`download_response` sends the
    headers without the body. Left out of the OpenAPI schema (one operation per download).
    Use it beside the ``GET`` decorator, with the same path."""

    def register(endpoint: Endpoint) -> Endpoint:
        router.add_api_route(path, endpoint, methods=["HEAD"], include_in_schema=False)
        return endpoint

    return register
