"""Reading JSON input files safely: one :class:`InvalidInputError` for every way a file can be bad.

Python's parser recurses once per nesting level, so a hostile file such as ``[[[[...`` (100,000
brackets) raises :class:`RecursionError` inside :func:`json.loads`; it is reported here as "JSON
nested too deeply", as is any later walk over such a structure by the caller (:func:`nesting_guard`).
Real inputs (fits, pose sequences) are nested at most 3 levels deep.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from fite_core.errors import InvalidInputError

TOO_DEEP = "JSON nested too deeply (a hostile or corrupt file?)"


@contextlib.contextmanager
def nesting_guard(accepted: str, source: str | None) -> Iterator[None]:
    """Turn a :class:`RecursionError` raised while parsing or walking JSON data into an
    :class:`InvalidInputError` saying that the JSON is nested too deeply."""
    try:
        yield
    except RecursionError:
        raise InvalidInputError(TOO_DEEP, f"{accepted} (plain JSON nested a few levels deep)", source) from None


def parse_json(text: str, accepted: str, source: str | None) -> Any:
    """The value of a JSON text; raises :class:`InvalidInputError` when it is not JSON or nested too deeply."""
    with nesting_guard(accepted, source):
        try:
            return json.loads(text)
        except json.JSONDecodeError as err:
            raise InvalidInputError(f"cannot be parsed as JSON ({err})", accepted, source) from None


def read_json(path: str | Path, accepted: str, source: str | None = None) -> Any:
    """The value of a JSON file (UTF-8); raises :class:`InvalidInputError` for a missing, unreadable,
    non-UTF-8, non-JSON or too deeply nested file."""
    source = str(path) if source is None else source
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InvalidInputError("file not found", accepted, source) from None
    except (OSError, UnicodeDecodeError) as err:
        raise InvalidInputError(f"cannot read the file as UTF-8 text ({err})", accepted, source) from None
    return parse_json(text, accepted, source)
