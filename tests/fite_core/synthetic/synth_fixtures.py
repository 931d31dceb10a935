"""Shared, cached inputs of the synthetic-generator tests (built once per test session)."""

from __future__ import annotations

import functools

from fite_core.body import BodyModel, load_body
from fite_core.synthetic import OUTFITS, CanonicalOutfit, SynthConfig, canonical_outfits
from fite_core.synthetic.canonical_body import CanonicalBody
from fite_core.synthetic.garment import ShapeGrid
from tests.fite_core.synthetic.standin_body import make_standin_body


@functools.cache
def standin() -> BodyModel:
    return make_standin_body()


@functools.cache
def default_body() -> BodyModel:
    return load_body("default")


@functools.cache
def built(
    body: str, preset: str, skirt_model: str | None = None
) -> tuple[CanonicalBody, ShapeGrid, dict[str, CanonicalOutfit]]:
    """Canonical outfits of every built-in outfit on ``body`` ("default" or "standin")."""
    model = default_body() if body == "default" else standin()
    overrides = {} if skirt_model is None else {"skirt_model": skirt_model}
    config = SynthConfig.from_preset(preset, **overrides)
    canon, grid, outfits = canonical_outfits(model, tuple(OUTFITS.values()), config)
    return canon, grid, {co.outfit.name: co for co in outfits}
