"""The web viewer: its page at ``/viewer`` and its bundle at ``/viewer/assets/...``.

The bundle (three.js and the viewer's own modules, built by esbuild) is made by ``make viewer`` (part
of ``make install``) into ``api/http/viewer/dist/`` beside the page, and served from the source tree (the
editable install). Without it, ``/viewer`` answers 503 and says how to build it. The page needs no API
key; it sends the key the user types to the /v1 routes it calls.

Caching: the page is revalidated on every load (``no-cache``, with an ETag); it names the assets with
the bundle's content hash (``?v=``), so that an asset asked for with the current hash is cached for a
year (``immutable``) and a new build is fetched at once. Both are sent gzipped to clients accepting it.
These routes are not API operations: they are left out of the OpenAPI schema.
"""

from __future__ import annotations

import gzip
import hashlib
from dataclasses import dataclass
from pathlib import Path

from fastapi import APIRouter, Request, Response

from api.http.errors import ApiError
from api.http.ranges import download_response, head_too

router = APIRouter(include_in_schema=False)

VIEWER_DIR = Path(__file__).resolve().parents[1] / "viewer"
#: The built files (``make viewer``); a module attribute so that tests can point it elsewhere.
DIST_DIR = VIEWER_DIR / "dist"
PAGE = VIEWER_DIR / "index.html"
ASSETS = {"viewer.js": "text/javascript; charset=utf-8", "viewer.css": "text/css; charset=utf-8"}
VERSION_MARK = "__VERSION__"
AUTH_MARK = "__AUTH_MODE__"
IMMUTABLE = "public, max-age=31536000, immutable"
REVALIDATE = "no-cache"
CSP = (
    "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
    "connect-src 'self'; object-src 'none'; base-uri 'none'; frame-ancestors 'none'"
)
NOT_BUILT = "viewer not built: run make install"


@dataclass(frozen=True)
class Build:
    """The built assets, read once per change of the files (size and mtime)."""

    stamp: tuple
    version: str
    files: dict[str, bytes]
    gzipped: dict[str, bytes]


_cache: dict[Path, Build] = {}


def _stamp(dist: Path) -> tuple:
    paths = [dist / name for name in ASSETS] + [dist / f"{name}.gz" for name in ASSETS] + [PAGE]
    out = []
    for p in paths:
        try:
            st = p.stat()
        except FileNotFoundError:
            out.append((p.name, None))
            continue
        out.append((p.name, st.st_size, st.st_mtime_ns))
    return tuple(out)


def current_build(dist: Path | None = None) -> Build:
    """The built assets of ``dist`` (default :data:`DIST_DIR`).

    Raises:
        ApiError: 503 when the bundle has not been built.
    """
    dist = DIST_DIR if dist is None else dist
    stamp = _stamp(dist)
    cached = _cache.get(dist)
    if cached is not None and cached.stamp == stamp:
        return cached
    try:
        files = {name: (dist / name).read_bytes() for name in ASSETS}
    except FileNotFoundError:
        raise ApiError(503, NOT_BUILT, "a server whose viewer bundle was built (make viewer)") from None
    gzipped = {}
    for name in ASSETS:
        gz = dist / f"{name}.gz"
        if gz.is_file() and gzip.decompress(gz.read_bytes()) == files[name]:  # a stale .gz is not sent
            gzipped[name] = gz.read_bytes()
    digest = hashlib.sha256()
    for name in sorted(files):
        digest.update(name.encode() + b"\0" + files[name])
    build = Build(stamp=stamp, version=digest.hexdigest()[:16], files=files, gzipped=gzipped)
    _cache[dist] = build
    return build


def _accepts_gzip(request: Request) -> bool:
    """Whether ``Accept-Encoding`` allows gzip (``gzip`` or ``*`` with a q above 0)."""
    for part in request.headers.get("accept-encoding", "").split(","):
        coding, *params = (p.strip() for p in part.split(";"))
        if coding.lower() not in ("gzip", "*"):
            continue
        q = 1.0
        for param in params:
            key, _, value = param.partition("=")
            if key.strip().lower() == "q":
                try:
                    q = float(value)
                except ValueError:
                    q = 0.0
        if q > 0:
            return True
    return False


def _send(request: Request, body: bytes, gz: bytes | None, etag: str, media_type: str, cache: str) -> Response:
    zipped = gz is not None and _accepts_gzip(request)
    response = download_response(
        request,
        etag=f"{etag}-gz" if zipped else etag,
        media_type=media_type,
        data=gz if zipped else body,
        cache_control=cache,
    )
    response.headers["Vary"] = "Accept-Encoding"
    response.headers["X-Content-Type-Options"] = "nosniff"
    if zipped:
        response.headers["Content-Encoding"] = "gzip"
    return response


@head_too(router, "/viewer")
@router.get("/viewer")
def viewer_page(request: Request) -> Response:
    """The viewer's page (no API key needed). It is told the server's auth mode, so that in keys mode it
    asks for a key before calling /v1."""
    build = current_build()
    auth = getattr(request.app.state.services.settings, "auth_mode", "open")
    text = PAGE.read_text(encoding="utf-8").replace(VERSION_MARK, build.version).replace(AUTH_MARK, auth)
    page = text.encode("utf-8")
    etag = hashlib.sha256(page).hexdigest()[:32]
    response = _send(request, page, None, etag, "text/html; charset=utf-8", REVALIDATE)
    response.headers["Content-Security-Policy"] = CSP
    return response


@head_too(router, "/viewer/assets/{name}")
@router.get("/viewer/assets/{name}")
def viewer_asset(name: str, request: Request, v: str | None = None) -> Response:
    """One built asset; cached for a year when asked for by its current version."""
    media_type = ASSETS.get(name)
    if media_type is None:
        raise ApiError(404, f"no viewer asset {name!r}", f"one of {sorted(ASSETS)}")
    build = current_build()
    cache = IMMUTABLE if v == build.version else REVALIDATE
    return _send(request, build.files[name], build.gzipped.get(name), f"{build.version}-{name}", media_type, cache)
