"""Session-cached inputs of the stage-one tests: a small synthetic data set and a coarse field."""

from __future__ import annotations

import functools
from pathlib import Path

from fite_core.body import BodyModel, canonical_pose, load_body
from fite_core.skinning import SkinningField, compute_diffused_skinning, skinning_preset
from fite_core.synthetic import generate

FIELD_RESOLUTION = 32


@functools.cache
def body() -> BodyModel:
    return load_body("default")


@functools.cache
def coarse_field() -> SkinningField:
    config = skinning_preset("64").replace(resolution=FIELD_RESOLUTION, num_surface_samples=20_000)
    return compute_diffused_skinning(body(), canonical_pose(), config)


def synth_data(root: Path) -> Path:
    """Small skirt and tight outfits (test preset) under ``root``; returns ``root``."""
    if not (root / "skirt" / "manifest.json").exists():
        generate(root, "tight,skirt", frames=6, seed=0, body=body(), config="test")
    return root
