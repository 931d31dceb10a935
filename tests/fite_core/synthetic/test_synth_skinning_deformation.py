import numpy as np
import pytest

from fite_core.body import JOINT_INDEX
from fite_core.synthetic.deformation import (
    HemSwing,
    WrinkleSite,
    hem_swing_offsets,
    site_state,
    wrinkle_offsets,
    wrinkle_offsets_reference,
)
from fite_core.synthetic.garment_skinning import (
    SkirtRegion,
    SkirtSkinning,
    garment_skinning,
    skirt_fields,
    skirt_weights_reference,
)
from fite_core.synthetic.generator import SynthConfig, diffused_weights_fn
from tests.fite_core.synthetic.synth_fixtures import built

REGION = SkirtRegion(top_y=-0.1, hem_y=-0.5, centre_x=0.0, knee_y=-0.62)
SKIN = SkirtSkinning(leg_share=0.7, knee_share=0.3, lateral_width_m=0.06, body_blend_m=0.05)


def test_skirt_weights_fast_match_reference():
    rng = np.random.default_rng(1)
    pts = rng.uniform([-0.4, -1.0, -0.3], [0.4, 0.1, 0.3], (300, 3))
    dist = rng.uniform(0.0, 0.1, 300)
    w, share, depth, left = skirt_fields(pts, dist, REGION, SKIN)
    assert np.allclose(w.sum(1), 1.0) and w.min() >= 0.0
    for i in range(300):
        ref, ref_share = skirt_weights_reference(pts[i], float(dist[i]), REGION, SKIN)
        expect = np.zeros(24)
        for name, value in ref.items():
            expect[JOINT_INDEX[name]] = value
        np.testing.assert_allclose(w[i], expect, atol=1e-12)
        assert share[i] == pytest.approx(ref_share, abs=1e-12)
    assert np.all((depth >= 0) & (depth <= 1) & (left >= 0) & (left <= 1))


def test_skirt_weights_span_both_legs_smoothly():
    # across the midline at the hem: the left share goes smoothly from right to left leg
    x = np.linspace(-0.3, 0.3, 61)
    pts = np.stack([x, np.full_like(x, REGION.hem_y), np.zeros_like(x)], 1)
    w, _, _, _ = skirt_fields(pts, np.full(61, 1.0), REGION, SKIN)
    lh, rh = w[:, JOINT_INDEX["left_hip"]], w[:, JOINT_INDEX["right_hip"]]
    assert np.all(np.diff(lh) > 0) and np.all(np.diff(rh) < 0)
    assert lh[30] == pytest.approx(rh[30]) and w[30, JOINT_INDEX["pelvis"]] == pytest.approx(1 - SKIN.leg_share)
    assert np.abs(np.diff(w, axis=0)).sum(1).max() < 0.1  # 1 cm steps: no jumps


@pytest.mark.parametrize("name", ["tight", "skirt", "dress"])
def test_garment_weights_are_normalised(name):
    canon, _, outfits = built("default", "test")
    sk = outfits[name].skinning
    assert np.allclose(sk.weights.sum(1), 1.0, atol=1e-9) and sk.weights.min() >= -1e-12
    assert np.all((sk.cloth >= 0) & (sk.cloth <= 1))
    if name == "tight":
        assert np.all(sk.skirt == 0)
    else:
        assert sk.skirt.max() == pytest.approx(1.0, abs=1e-6)


def test_diffused_skirt_interior_takes_the_field_weights():
    canon, _, outfits = built("default", "test")
    weights_fn = diffused_weights_fn(canon.body, canon.pose, SynthConfig.from_preset("test").skinning_resolution)
    for name in ("skirt", "dress"):
        co = outfits[name]
        far = co.skinning.skirt == 1.0  # away from the skin and below the skirt's top: the skirt's own weights
        assert far.sum() > 500
        np.testing.assert_allclose(co.skinning.weights[far], weights_fn(co.vertices[far]), atol=1e-9)
        # the dress is skinned to the legs it covers: the hem moves with the knees and shins
        hem = far & (co.skinning.depth > 0.9)
        legs = co.skinning.weights[hem][
            :, [JOINT_INDEX[j] for j in ("left_knee", "right_knee", "left_ankle", "right_ankle")]
        ]
        if name == "dress":
            assert legs.sum(1).mean() > 0.5


def test_blended_skirt_interior_weights_are_smooth_across_edges():
    _, _, outfits = built("default", "default", "blended")
    for name in ("skirt", "dress"):
        co = outfits[name]
        f = co.faces
        e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        m = co.skinning.skirt
        interior = (m[e[:, 0]] > 0.99) & (m[e[:, 1]] > 0.99)
        assert interior.sum() > 10000
        jump = np.abs(co.skinning.weights[e[interior, 0]] - co.skinning.weights[e[interior, 1]]).sum(1)
        assert jump.max() < 0.15, name


def test_thin_layer_takes_the_body_weights_at_the_skin():
    canon, _, _ = built("default", "test")
    sk = garment_skinning(canon.vertices, canon, (), None, None)
    np.testing.assert_allclose(sk.weights, canon.weights / canon.weights.sum(1, keepdims=True), atol=1e-6)
    assert sk.body_distance.max() < 1e-9


SITES = (
    WrinkleSite("left_elbow", "left_wrist"),
    WrinkleSite("spine1", "spine2", radius_m=0.12, wavelength_m=0.045),
)


def test_wrinkles_fast_match_reference_and_vanish_at_rest():
    canon, _, outfits = built("default", "test")
    co = outfits["tight"]
    rng = np.random.default_rng(3)
    pose = canon.pose + 0.6 * rng.standard_normal(72)
    idx = rng.choice(co.vertices.shape[0], 400, replace=False)
    args = (co.vertices[idx], co.normals[idx], co.skinning.cloth[idx], SITES, canon.joints)
    fast = wrinkle_offsets(*args, pose)
    np.testing.assert_allclose(fast, wrinkle_offsets_reference(*args, pose), atol=1e-12)
    assert np.abs(fast).max() > 1e-4
    np.testing.assert_array_equal(wrinkle_offsets(*args, canon.pose), 0.0)


def test_wrinkle_amplitude_and_phase_follow_the_bend():
    canon, _, _ = built("default", "test")
    site = SITES[0]
    j = JOINT_INDEX["left_elbow"]
    amps, phases = [], []
    for angle in (0.0, 0.5, 1.0, 2.0):
        pose = np.zeros(72)
        pose[3 * j + 1] = angle
        st = site_state(site, canon.joints, pose)
        amps.append(st.amplitude)
        phases.append(st.phase)
    assert amps[0] == 0.0 and np.all(np.diff(amps) > 0) and amps[-1] <= site.amplitude_m
    assert np.all(np.diff(phases) > 0)


def test_hem_swings_towards_the_hip_flexion():
    canon, _, outfits = built("default", "test")
    co = outfits["dress"]
    sk = co.skinning
    swing = HemSwing(gain=0.3, max_m=0.05, side_mix=0.5)
    args = (sk.depth, sk.skirt, sk.left, swing)
    assert np.all(hem_swing_offsets(*args, canon.pose, canon.pose, canon.body.joints) == 0.0)
    pose = canon.pose.copy()
    pose[3 * JOINT_INDEX["left_hip"]] = -1.2  # left thigh forward (+z)
    off = hem_swing_offsets(*args, pose, canon.pose, canon.body.joints)
    hem = (sk.depth > 0.95) & (sk.skirt > 0.99)
    assert hem.sum() > 50
    assert np.all(off[hem, 2] > 0.0) and np.all(off[:, 1] == 0.0)
    assert np.linalg.norm(off, axis=1).max() <= swing.max_m + 1e-12
    left, right = hem & (sk.left > 0.9), hem & (sk.left < 0.1)
    assert off[left, 2].mean() > off[right, 2].mean()  # the moving leg's side swings more
    top = sk.depth < 0.05
    assert np.abs(off[top]).max() < 0.05 * np.abs(off[hem]).max()
