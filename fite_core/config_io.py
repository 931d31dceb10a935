"""Typed configs from plain dicts (JSON/YAML), shared by the stage configs.

A stage config is a frozen dataclass whose fields are plain values or nested section
dataclasses; :func:`config_from_dict` rebuilds one from :func:`dataclasses.asdict` output and
refuses unknown keys with a message that lists the known ones. :func:`check_positive` and
:func:`check_positive_int` are the positivity checks of the configs; :func:`plain_values` turns
numpy/paths into JSON-like values.
"""

from __future__ import annotations

from dataclasses import fields
from pathlib import PurePath
from typing import Any, TypeVar

import numpy as np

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


def check_positive(name: str, value: object, what: str = "a positive number") -> None:
    """Refuse anything but a real number > 0 (a bool, a string, NaN, 0 or less) naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not value > 0:
        raise InvalidInputError(f"{name} = {value!r}", what)


def check_positive_int(name: str, value: object, upper: int | None = None) -> None:
    """Refuse anything but an integer >= 1 (and <= ``upper`` when given; a bool is no integer)."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1 or (upper is not None and value > upper):
        accepted = f"an integer in [1, {upper}]" if upper is not None else "a positive integer"
        raise InvalidInputError(f"{name} = {value!r}", accepted)


def plain_values(obj: Any) -> Any:
    """JSON-like values only (dicts with string keys, lists, str, int, float, bool, None): numpy
    arrays and scalars become lists and numbers, paths strings, tuples lists. Anything else is a
    bug of the caller (:class:`TypeError`): JSON files and weights-only checkpoints hold nothing else."""
    if isinstance(obj, dict):
        return {str(k): plain_values(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [plain_values(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return plain_values(obj.tolist())
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, PurePath):
        return str(obj)
    if obj is None or isinstance(obj, bool | int | float | str):
        return obj
    raise TypeError(f"{type(obj).__name__} is not a plain (JSON-like) value")
