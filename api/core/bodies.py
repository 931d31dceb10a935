"""Body models the server knows: the built-in ``default`` and those configured (FITE_BODY_MODELS),
shaped by a subject's betas when the model has shape blendshapes. Loading imports torch, so it
happens on first use, not at start-up."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING

from api.core.errors import InvalidRequestError
from api.core.settings import Settings

if TYPE_CHECKING:
    from fite_core.body.model import BodyModel

DEFAULT = "default"
BETAS_ATOL = 1e-4


def body_names(settings: Settings) -> list[str]:
    return [DEFAULT, *sorted(settings.body_models)]


def body_spec(settings: Settings, name: str) -> str:
    if name == DEFAULT:
        return DEFAULT
    if name not in settings.body_models:
        raise InvalidRequestError(
            f"unknown body {name!r}", f"one of: {', '.join(body_names(settings))} (GET /v1/bodies)"
        )
    return str(Path(settings.body_models[name]).resolve())


@lru_cache(maxsize=16)
def _load(spec: str) -> BodyModel:
    from fite_core.body import load_body

    return load_body(spec)


@lru_cache(maxsize=64)
def _shaped(spec: str, betas: tuple[float, ...]) -> BodyModel:
    import numpy as np

    return _load(spec).shaped(np.asarray(betas, dtype=np.float64))


def num_betas(body: BodyModel) -> int:
    return body.num_betas


def subject_body(settings: Settings, name: str, betas: list[float] | None) -> BodyModel:
    """The (shaped) body of a subject; :class:`InvalidRequestError` (422) when betas do not fit the model."""
    base = _load(body_spec(settings, name))
    if not betas:
        return base
    count = num_betas(base)
    if count == 0:
        raise InvalidRequestError(
            f"body {name!r} has no shape blendshapes, but {len(betas)} betas were given", "betas omitted (null)"
        )
    if len(betas) > count:
        raise InvalidRequestError(f"{len(betas)} betas for body {name!r}", f"at most {count} betas", field="betas")
    limit = base.beta_limit
    if limit is not None:
        outside = [(k, b) for k, b in enumerate(betas) if abs(b) > limit]
        if outside:
            k, b = outside[0]
            raise InvalidRequestError(
                f"beta {k} is {b:g}, outside the shape space of body {name!r}",
                f"at most {count} betas, each in [-{limit:g}, {limit:g}]",
                field="betas",
            )
    return _shaped(body_spec(settings, name), tuple(float(b) for b in betas))


def check_fit_betas(subject_betas: list[float] | None, fit_betas: object, source: str) -> None:
    """Refuse a fit whose betas disagree with its subject's (fits without betas are accepted)."""
    import numpy as np

    if fit_betas is None:
        return
    fit = np.asarray(fit_betas, dtype=np.float64).ravel()
    ref = np.zeros(max(len(fit), len(subject_betas or [])))
    ref[: len(subject_betas or [])] = subject_betas or []
    padded = np.zeros_like(ref)
    padded[: len(fit)] = fit
    if not np.allclose(padded, ref, atol=BETAS_ATOL):
        worst = int(np.argmax(np.abs(padded - ref)))
        raise InvalidRequestError(
            f"{source}: the fit's betas differ from the subject's "
            f"(beta {worst}: {padded[worst]:.4g} vs {ref[worst]:.4g})",
            "fits of this subject's shape (the betas given when the subject was created), or a fit without betas",
        )
