"""The issue's checks on the canonical shapes, on the built-in body with the shipped settings."""

import igl
import numpy as np
import pytest
import trimesh

from fite_core.errors import InvalidInputError
from fite_core.synthetic import OUTFIT_NAMES, resolve_outfits
from fite_core.synthetic.extract import section_loops
from fite_core.synthetic.layers import layer_fields
from tests.fite_core.synthetic.synth_fixtures import built

# Face counts the default preset is sized for (moderate meshes for the pipeline).
FACE_RANGE = (20_000, 60_000)
TIGHT_MAX_OFFSET_M = 0.012  # cloth stands off the skin by its thickness (<= 7 mm) plus meshing error
TIGHT_MAX_GAP_M = 0.03  # every body point is within 3 cm of the tight surface (fingers are merged)


def _mid(canon, upper: str, lower: str) -> float:
    ys = [canon.joint(f"{s}_{j}")[1] for s in ("left", "right") for j in (upper, lower)]
    return float(np.mean(ys))


@pytest.mark.parametrize("body,preset", [("default", "default"), ("default", "test"), ("standin", "test")])
def test_dress_joins_the_legs_skirt_joins_the_thighs(body, preset):
    canon, _, outfits = built(body, preset)
    mid_shin, mid_thigh = _mid(canon, "knee", "ankle"), _mid(canon, "hip", "knee")
    assert section_loops(canon.vertices, canon.faces, mid_shin) == 2
    assert section_loops(canon.vertices, canon.faces, mid_thigh) == 2
    dress, skirt, tight = outfits["dress"], outfits["skirt"], outfits["tight"]
    assert section_loops(dress.vertices, dress.faces, mid_shin) == 1
    assert section_loops(dress.vertices, dress.faces, mid_thigh) == 1
    assert section_loops(skirt.vertices, skirt.faces, mid_thigh) == 1
    assert section_loops(skirt.vertices, skirt.faces, mid_shin) == 2  # short: the shins are bare
    assert section_loops(tight.vertices, tight.faces, mid_thigh) == 2


@pytest.mark.parametrize("name", OUTFIT_NAMES)
def test_canonical_meshes_are_closed_and_moderate(name):
    canon, _, outfits = built("default", "default")
    co = outfits[name]
    tm = trimesh.Trimesh(co.vertices, co.faces, process=False)
    assert tm.is_watertight and tm.is_winding_consistent and tm.volume > 0
    assert FACE_RANGE[0] <= co.faces.shape[0] <= FACE_RANGE[1]
    body_volume = trimesh.Trimesh(canon.vertices, canon.faces, process=False).volume
    assert co.mesh.volume > body_volume


def test_tight_stays_close_to_the_body():
    canon, _, outfits = built("default", "default")
    co = outfits["tight"]
    out = np.sqrt(igl.point_mesh_squared_distance(co.vertices, canon.vertices, canon.faces)[0])
    back = np.sqrt(igl.point_mesh_squared_distance(canon.vertices, co.vertices, co.faces)[0])
    assert out.max() < TIGHT_MAX_OFFSET_M and back.max() < TIGHT_MAX_GAP_M
    # it is a layer over the body: the covered skin (torso, legs) is inside it, by ~ its thickness
    covered = layer_fields(canon.weights, co.outfit.layers).coverage > 0.99
    assert covered.mean() > 0.2  # by vertex count: the head, hands and feet hold most vertices
    winding = igl.fast_winding_number(co.vertices, co.faces, canon.vertices[covered])
    assert np.mean(winding > 0.5) > 0.99
    assert 0.003 < np.median(out) < 0.008


def test_skirt_lengths_follow_their_recipes():
    canon, _, outfits = built("default", "default")
    skirt_hem = outfits["skirt"].skirt.region.hem_y
    dress_hem = outfits["dress"].skirt.region.hem_y
    hip, knee = _mid(canon, "hip", "hip"), _mid(canon, "knee", "knee")
    ankle = _mid(canon, "ankle", "ankle")
    assert knee < skirt_hem < 0.5 * (hip + knee)  # below mid-thigh, above the knee
    assert ankle < dress_hem < 0.5 * (knee + ankle)  # below mid-shin, above the ankle
    # the dress reaches its hem: its lowest cloth is at the hem height (only the feet go lower)
    dress = outfits["dress"]
    cloth = dress.skinning.skirt > 0.99
    assert dress.vertices[cloth, 1].min() == pytest.approx(dress_hem, abs=0.02)


def test_outfit_names_are_checked():
    assert [o.name for o in resolve_outfits("tight, dress")] == ["tight", "dress"]
    for bad, message in (("pants", "unknown outfit 'pants'"), ("", "no outfit"), ("skirt,skirt", "named twice")):
        with pytest.raises(InvalidInputError, match=message) as err:
            resolve_outfits(bad)
        assert "tight, skirt, dress" in str(err.value)
