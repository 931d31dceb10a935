"""The point avatar of stage two (paper Eq. 8): pose encoder, C, D and the local transforms.

Frames. ``transforms`` are the relative joint transforms canonical -> posed
(:func:`fite_core.body.lbs.relative_transforms`) of the *full* pose, root orientation included,
so that the output is in the scan's frame; the scan's translation is either already in them or
passed as ``transl`` and added at the end. The position maps are rendered by the caller with
the root orientation removed and no translation (FITE_NOTES "Step 3"), so the pose features do
not depend on the global orientation and a rotated pose rotates the output rigidly.

Per point k (canonical template point p_k with skinning weights w_k and feature g_k):

- c_k = C(g_k) (scaled by ``corrector.scale``), the template correction (0 without C:
  ``use_corrector=False``, the ``pop`` baseline);
- (r̂_k, n̂_k) = D(φ_k, g_k, p_k) with φ_k the pixel-aligned pose feature of p_k;
- T_k = Σ_j w_kj A_j (blended 4 x 4 transform), R_k its 3 x 3 part (not orthonormalised);
- r_k = ``residual_scale`` x R_k r̂_k, n_k = normalise(R_k n̂_k);
- q_k = T_k (p_k + c_k) + r_k (+ transl).

A batch may mix outfits (stage two's training puts every outfit in every batch:
:mod:`fite_core.avatar.batches`): then ``points``, ``weights``, ``geom`` and ``uv`` carry a leading batch
dimension, one point set per pose (each pose's own outfit's template points, the same count N
for all), and the decoder's BatchNorm normalises over all of them at once.

Dimension legend: B batch (poses), V views, H/W map size, N template points, J joints,
G C_geom, P C_pose.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from jaxtyping import Float
from torch import Tensor, nn

from fite_core.avatar.config import AvatarNetConfig
from fite_core.avatar.decoder import ShapeDecoder, TemplateCorrector
from fite_core.avatar.features import Projection, default_projection, sample_features
from fite_core.avatar.unet import PoseEncoder
from fite_core.body.lbs import apply_transforms, blend_transforms
from fite_core.errors import ShapeError

NORMAL_EPS = 1e-8


@dataclass(frozen=True)
class AvatarOutput:
    """Result of :class:`PointAvatar`, all in the scan's frame (translation included).

    Attributes:
        points: q_k, the clothed points.
        normals: unit normals n_k.
        residuals: r_k, the posed, scaled residuals (metres), for the residual regulariser.
        corrections: c_k, the template corrections in canonical space (metres), for their regulariser
            (one row per point, or per pose and point when the point sets are per pose).
        lbs_points: T_k (p_k + c_k) + transl, the corrected template posed by LBS only.
    """

    points: Float[Tensor, "B N 3"]
    normals: Float[Tensor, "B N 3"]
    residuals: Float[Tensor, "B N 3"]
    corrections: Float[Tensor, "N 3"] | Float[Tensor, "B N 3"]
    lbs_points: Float[Tensor, "B N 3"]


def _shape(name: str, t: Tensor, want: tuple[int | None, ...], text: str) -> None:
    if t.ndim != len(want) or any(w is not None and s != w for s, w in zip(t.shape, want, strict=True)):
        raise ShapeError(f"{name} has shape {tuple(t.shape)}", accepted=text)


class PointAvatar(nn.Module):
    """U-Nets (one per view), C and D, shared across outfits; g_k is an input (see the module docstring)."""

    def __init__(self, config: AvatarNetConfig, project: Projection | None = None) -> None:
        super().__init__()
        self.config = config
        self.project: Projection = project if project is not None else default_projection()
        self.encoder = PoseEncoder(config.unet, config.num_views)
        self.corrector = (
            TemplateCorrector(config.corrector, config.geom_dim, config.zero_init_outputs)
            if config.use_corrector
            else None
        )
        self.decoder = ShapeDecoder(config.decoder, config.pose_dim, config.geom_dim, config.zero_init_outputs)
        self.to(torch.device(config.device))

    def project_template(self, points: Float[Tensor, "N 3"]) -> Float[Tensor, "V N 2"]:
        """Normalised coordinates of the template points in every view (constant per template: cache it)."""
        return self.project(points)

    def forward(
        self,
        posmaps: Float[Tensor, "B V 3 H W"],
        points: Float[Tensor, "N 3"] | Float[Tensor, "B N 3"],
        weights: Float[Tensor, "N J"] | Float[Tensor, "B N J"],
        geom: Float[Tensor, "N G"] | Float[Tensor, "B N G"],
        transforms: Float[Tensor, "B J 4 4"],
        transl: Float[Tensor, "B 3"] | None = None,
        uv: Float[Tensor, "V N 2"] | Float[Tensor, "B V N 2"] | None = None,
    ) -> AvatarOutput:
        """Clothed points and normals of template points in B poses.

        Args:
            posmaps: position maps of the poses (root orientation removed, no translation).
            points: canonical template points p_k (any subset of the template, e.g. a random batch),
                one set for every pose (N x 3) or one per pose (B x N x 3: poses of several outfits).
            weights: their skinning weights (N x J, or B x N x J with per-pose points).
            geom: their geometric features g_k (the outfit's rows of :class:`GeometricFeatures`;
                B x N x G with per-pose points).
            transforms: relative joint transforms canonical -> posed, root orientation included.
            transl: translation added at the end (None: none, or already in ``transforms``).
            uv: ``project_template(points)`` if already computed (B x V x N x 2 with per-pose points).
        """
        cfg = self.config
        b = posmaps.shape[0]
        res = cfg.resolution
        _shape("posmaps", posmaps, (None, cfg.num_views, 3, res, res), f"B x {cfg.num_views} x 3 x {res} x {res}")
        per_pose = points.ndim == 3
        lead: tuple[int, ...] = (b,) if per_pose else ()
        lead_text = f"{b} x " if per_pose else ""
        _shape("points", points, (*lead, None, 3), f"{lead_text}N x 3")
        n = points.shape[-2]
        _shape("weights", weights, (*lead, n, None), f"{lead_text}{n} x J (one row per point)")
        _shape("geom", geom, (*lead, n, cfg.geom_dim), f"{lead_text}{n} x {cfg.geom_dim}")
        j = weights.shape[-1]
        _shape("transforms", transforms, (b, j, 4, 4), f"{b} x {j} x 4 x 4 (one per pose and joint)")
        if transl is not None:
            _shape("transl", transl, (b, 3), f"{b} x 3")
        if uv is None:
            uv = torch.stack([self.project_template(p) for p in points]) if per_pose else self.project_template(points)
        _shape("uv", uv, (*lead, cfg.num_views, n, 2), f"{lead_text}{cfg.num_views} x {n} x 2")

        pose_feat = sample_features(self.encoder(posmaps), uv)
        corrections = self.corrector(geom) if self.corrector is not None else geom.new_zeros(*geom.shape[:-1], 3)
        local = self.decoder(pose_feat, geom.expand(b, -1, -1), points.expand(b, -1, -1))

        blended = blend_transforms(weights, transforms)
        rot = blended[..., :3, :3]
        lbs_points = apply_transforms((points + corrections).expand(b, -1, -1), blended)
        residuals = cfg.residual_scale * (rot @ local.residual[..., None])[..., 0]
        normals = F.normalize((rot @ local.normal[..., None])[..., 0], dim=-1, eps=NORMAL_EPS)
        if transl is not None:
            lbs_points = lbs_points + transl[:, None, :]
        return AvatarOutput(
            points=lbs_points + residuals,
            normals=normals,
            residuals=residuals,
            corrections=corrections,
            lbs_points=lbs_points,
        )
