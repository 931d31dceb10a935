"""Inputs of the stage-one tests, made once per test run and shared by the xdist workers: the small
synthetic subject (:func:`tests.service_fixtures.make_small_subject`) and a coarse skinning field
of the default body (import the fixtures ``data``, ``coarse_field`` and ``coarse_field_path``)."""

from __future__ import annotations

import functools
from pathlib import Path

import pytest

from fite_core.body import BodyModel, canonical_pose, load_body
from fite_core.skinning import SkinningField, compute_diffused_skinning, load_skinning_field, skinning_preset
from tests.service_fixtures import shared_dir, small_subject

FIELD_RESOLUTION = 32


@functools.cache
def body() -> BodyModel:
    return load_body("default")


def make_coarse_field(out: Path) -> Path:
    """The default body's diffused field at 32³ (20,000 surface samples) as ``out/field.npz``."""
    config = skinning_preset("64").replace(resolution=FIELD_RESOLUTION, num_surface_samples=20_000)
    return compute_diffused_skinning(body(), canonical_pose(), config).save(out / "field.npz")


@pytest.fixture(scope="session")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Small skirt and tight outfits (test preset), read only."""
    return small_subject(tmp_path_factory)


@pytest.fixture(scope="session")
def coarse_field_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return shared_dir(tmp_path_factory, "coarse-field", make_coarse_field) / "field.npz"


@pytest.fixture(scope="session")
def coarse_field(coarse_field_path: Path) -> SkinningField:
    """The coarse field, loaded once per process (change a copy: ``load_skinning_field(coarse_field_path)``)."""
    return load_skinning_field(coarse_field_path)
