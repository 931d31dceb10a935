"""The built-in outfits, as typed recipes: layers over the body, an optional skirt, how it is
skinned and how it deforms with the pose.

- ``tight``: a long-sleeved top and leggings, a thin layer over the body (the skin shows at the
  head, neck, hands and feet); skinned by the body's own weights.
- ``skirt``: a short-sleeved top and a short A-line skirt ending at mid-thigh; the skirt joins
  the thighs and is skinned by a smooth pelvis/hips blend.
- ``dress``: a sleeveless bodice and a long bell skirt flaring to just above the ankles; it joins
  the legs (a topology the bare body does not have) and is skinned by a pelvis/hips/knees blend.
"""

from __future__ import annotations

from dataclasses import dataclass

from fite_core.errors import InvalidInputError
from fite_core.synthetic.deformation import HemSwing, WrinkleSite
from fite_core.synthetic.garment_skinning import SkirtSkinning
from fite_core.synthetic.layers import LayerSpec
from fite_core.synthetic.shapes import SkirtSpec

TORSO = ("pelvis", "spine1", "spine2", "spine3")
SHOULDERS = ("left_collar", "right_collar", "left_shoulder", "right_shoulder")
FOREARMS = ("left_elbow", "right_elbow")
LEGS = ("left_hip", "right_hip", "left_knee", "right_knee")


@dataclass(frozen=True)
class Outfit:
    """One outfit's recipe.

    Attributes:
        name: the outfit's name (``tight``, ``skirt``, ``dress``).
        layers: thin layers over the body.
        skirt: the skirt's geometry (``None``: no skirt).
        skirt_skinning: how the skirt's weights blend (with ``skirt``).
        wrinkles: pose-dependent wrinkle sites.
        hem_swing: how the skirt's hem follows the hips (with ``skirt``).
    """

    name: str
    layers: tuple[LayerSpec, ...]
    skirt: SkirtSpec | None = None
    skirt_skinning: SkirtSkinning | None = None
    wrinkles: tuple[WrinkleSite, ...] = ()
    hem_swing: HemSwing | None = None


def _sides(joint: str, toward: str, **kwargs: float) -> tuple[WrinkleSite, WrinkleSite]:
    return (
        WrinkleSite(f"left_{joint}", f"left_{toward}", **kwargs),
        WrinkleSite(f"right_{joint}", f"right_{toward}", **kwargs),
    )


WAIST = WrinkleSite("spine1", "spine2", radius_m=0.12, wavelength_m=0.045, amplitude_m=0.006)

TIGHT = Outfit(
    name="tight",
    layers=(
        LayerSpec("top", TORSO[1:] + SHOULDERS + FOREARMS, thickness_m=0.007),
        LayerSpec("leggings", ("pelvis",) + LEGS, thickness_m=0.005),
    ),
    wrinkles=(*_sides("elbow", "wrist"), *_sides("knee", "ankle"), WAIST),
)

SKIRT = Outfit(
    name="skirt",
    layers=(LayerSpec("top", TORSO + SHOULDERS, thickness_m=0.007),),
    skirt=SkirtSpec(top_frac=0.55, hem_segment="thigh", hem_frac=0.75, flare_m=0.04, fold_count=8, fold_depth_m=0.008),
    skirt_skinning=SkirtSkinning(leg_share=0.55, knee_share=0.0),
    wrinkles=(*_sides("shoulder", "elbow", radius_m=0.07), WAIST),
    hem_swing=HemSwing(gain=0.3, max_m=0.05),
)

DRESS = Outfit(
    name="dress",
    layers=(LayerSpec("bodice", TORSO, thickness_m=0.006),),
    skirt=SkirtSpec(
        top_frac=0.7,
        hem_segment="shin",
        hem_frac=0.8,
        flare_m=0.06,
        flare_power=1.5,
        fold_count=10,
        fold_depth_m=0.015,
        edge_radius_m=0.008,
    ),
    skirt_skinning=SkirtSkinning(leg_share=0.7, knee_share=0.3, lateral_width_m=0.07, body_blend_m=0.1),
    wrinkles=(WAIST, *_sides("knee", "ankle", radius_m=0.16, wavelength_m=0.06, amplitude_m=0.008)),
    hem_swing=HemSwing(gain=0.35, max_m=0.08),
)

OUTFITS: dict[str, Outfit] = {o.name: o for o in (TIGHT, SKIRT, DRESS)}
OUTFIT_NAMES: tuple[str, ...] = tuple(OUTFITS)


def resolve_outfits(names: str | tuple[str, ...] | list[str]) -> tuple[Outfit, ...]:
    """Outfits from names (a comma-separated string or a sequence); clear errors otherwise."""
    items = [n.strip() for n in names.split(",")] if isinstance(names, str) else [str(n).strip() for n in names]
    items = [n for n in items if n]
    accepted = f"a comma-separated list of outfit names out of {', '.join(OUTFIT_NAMES)}"
    if not items:
        raise InvalidInputError("no outfit named", accepted)
    unknown = [n for n in items if n not in OUTFITS]
    if unknown:
        raise InvalidInputError(f"unknown outfit {', '.join(repr(n) for n in unknown)}", accepted)
    dupes = sorted({n for n in items if items.count(n) > 1})
    if dupes:
        raise InvalidInputError(f"outfit {', '.join(repr(n) for n in dupes)} named twice", accepted + ", each once")
    return tuple(OUTFITS[n] for n in items)
