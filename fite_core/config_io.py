"""Typed configs from plain dicts (JSON/YAML), shared by the stage configs.

A stage config is a frozen dataclass whose fields are plain values or nested section
dataclasses; :func:`config_from_dict` rebuilds one from :func:`dataclasses.asdict` output and
refuses unknown keys with a message that lists the known ones.
"""

from __future__ import annotations

from dataclasses import fields
from typing import Any, TypeVar

from fite_core.errors import InvalidInputError

T = TypeVar("T")


def config_from_dict(cls: type[T], d: dict[str, Any], sections: dict[str, type], what: str) -> T:
    """Inverse of ``asdict`` for ``cls`` whose fields named in ``sections`` are section dataclasses.

    Lists inside sections become tuples (JSON has no tuples). ``what`` names the config in errors.
    """
    known = {f.name for f in fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(d) - known)
    if unknown:
        raise InvalidInputError(f"unknown {what} config keys {unknown}", ", ".join(sorted(known)))
    kwargs: dict[str, Any] = {}
    for key, value in d.items():
        section = sections.get(key)
        if section is None:
            kwargs[key] = value
            continue
        section_fields = {f.name for f in fields(section)}
        bad = sorted(set(value) - section_fields)
        if bad:
            raise InvalidInputError(f"unknown {key} config keys {bad}", ", ".join(sorted(section_fields)))
        kwargs[key] = section(**{k: tuple(v) if isinstance(v, list) else v for k, v in value.items()})
    return cls(**kwargs)
