"""Synthetic clothed people with known canonical geometry (tight, skirt, dress), posed by a real
motion and written as a FITE data set; see :func:`generate`."""

from fite_core.synthetic.extract import ClosedMesh, SynthesisError
from fite_core.synthetic.garment import CanonicalOutfit, build_canonical_outfit, pose_outfit, prepare_grid
from fite_core.synthetic.generator import (
    SYNTH_PRESETS,
    OutfitResult,
    SynthConfig,
    SynthResult,
    canonical_outfits,
    generate,
)
from fite_core.synthetic.outfits import OUTFIT_NAMES, OUTFITS, Outfit, resolve_outfits

__all__ = [
    "OUTFITS",
    "OUTFIT_NAMES",
    "SYNTH_PRESETS",
    "CanonicalOutfit",
    "ClosedMesh",
    "Outfit",
    "OutfitResult",
    "SynthConfig",
    "SynthResult",
    "SynthesisError",
    "build_canonical_outfit",
    "canonical_outfits",
    "generate",
    "pose_outfit",
    "prepare_grid",
    "resolve_outfits",
]
