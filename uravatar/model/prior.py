"""The universal relightable prior: encoders, decoders and eye model composed (URAvatar Sec. 3.2).

    E_id(T_mean, G_mean)        → Θ_g, Θ_fi, Θ_fv, {o, ρ}                 Eq. (1)
    E_eye(T_eye, G_eye)         → Θ_ei, Θ_ea                               Eq. (10)
    E_exp(ΔG_exp)               → μ, σ;  z = μ + σ ε                      Eqs. (5)–(6)
    D_g(z, e, r_n; Θ_g)         → guide mesh t̂ (then neck LBS)            Eq. (7)
    D_fi(z, e, r_n; Θ_fi)       → δt, q, s, d^c, d^m, σ                    Eq. (8)
    D_fv(z, e, r_n, ω_o; Θ_fv)  → δn, v                                    Eq. (9)
    D_ei, D_ea, D_ev            → eye Gaussians                            Eqs. (11)–(13)

``UniversalPrior.decode_maps`` runs the networks only (UV maps; works on the meta device at paper
size); ``forward`` also builds the guide mesh and anchors the Gaussians on it, which needs a
``PriorTemplate``. Everything is in the canonical head frame (metres): the camera centre, the
gaze and the lights must be given in it. ω_o is the unit direction from the head centre (the
frame's origin) to the camera, the same for the face and eye decoders, so D_ev's inputs carry no
identity information.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from uravatar.model.assembly import PriorGaussians, eye_gaussians, face_gaussians
from uravatar.model.config import ModelConfig
from uravatar.model.decoders import (
    GeometryDecoder,
    GeometryMaps,
    ViewDependentDecoder,
    ViewDependentMaps,
    ViewIndependentDecoder,
    ViewIndependentMaps,
)
from uravatar.model.expression_encoder import ExpressionCode, ExpressionEncoder
from uravatar.model.eye_model import EyeMaps, EyeModel, crop_eye_regions
from uravatar.model.guide_mesh import GuideMesh, build_guide_mesh
from uravatar.model.identity_encoder import FaceIdentityCode, IdentityEncoder
from uravatar.model.losses import kl_divergence
from uravatar.model.template import PriorTemplate

# Where the guide mesh's head comes from: D_g's offsets decoded from the code (the paper,
# Eq. (7)), or the driving ΔG itself, the tracked mesh, when the avatar is driven by one (an
# avatar driven by a code alone always decodes it). A finetune setting, recorded in model.json.
GUIDE_DECODED = "decoded"
GUIDE_TRACKED = "tracked"
GUIDE_GEOMETRIES = (GUIDE_DECODED, GUIDE_TRACKED)


@dataclass
class IdentityCode:
    """Everything identity-specific the decoders need.

    Fields:
        face: E_id output (Θ_g, Θ_fi, Θ_fv, opacity, albedo).
        eye: E_eye output {"eye_independent": Θ_ei, "eye_albedo": Θ_ea}, maps [B·2, C, S, S].
        g_mean: [B, 3, H, W] the mean geometry map, the base of the guide mesh.
    """

    face: FaceIdentityCode
    eye: dict[str, list[Tensor]]
    g_mean: Tensor


@dataclass
class PriorMaps:
    """All decoder outputs as UV maps (see each dataclass)."""

    geometry: GeometryMaps
    view_independent: ViewIndependentMaps
    view_dependent: ViewDependentMaps
    eye: EyeMaps


@dataclass
class PriorOutput:
    """Result of ``UniversalPrior.forward``.

    Fields:
        gaussians: face then eye Gaussians, [B, N, ...] (``PriorGaussians``).
        guide: the posed and canonical guide mesh the Gaussians are anchored to.
        expression: μ, log σ², z of E_exp.
        maps: the decoded UV maps.
        kl: scalar KL(q(z | ΔG) ‖ N(0, I)), mean over batch and latent entries.
        decoded_guide: D_g's guide mesh where ``guide`` was placed by the driving ΔG instead
            (None: ``guide`` is D_g's); L_geo supervises this one, so D_g keeps learning the
            subject's expressions for the avatar driven by a code alone (``geometry_guide``).
    """

    gaussians: PriorGaussians
    guide: GuideMesh
    expression: ExpressionCode
    maps: PriorMaps
    kl: Tensor
    decoded_guide: GuideMesh | None = None

    @property
    def geometry_guide(self) -> GuideMesh:
        """The guide mesh L_geo compares with the tracked meshes: D_g's."""
        return self.guide if self.decoded_guide is None else self.decoded_guide


def head_view_direction(camera_center: Tensor) -> Tensor:
    """ω_o [B, 3]: unit direction from the head centre (origin) to camera centres [B, 3]."""
    return F.normalize(camera_center, dim=-1)


class UniversalPrior(nn.Module):
    """URAvatar's universal relightable prior (Sec. 3.2, Fig. 5).

    Args:
        config: network sizes (``uravatar.model.config``).
        template: template buffers; required by ``forward`` / ``decode`` (anchoring), not by
            ``encode_expression`` / ``decode_maps``, so the networks alone can be built on the
            meta device.

    Submodules (the parameter groups Φ of Sec. 3.2.5): identity_encoder (Φ_id),
    expression_encoder (Φ_exp), geometry_decoder (Φ_g), view_independent_decoder (Φ_fi),
    view_dependent_decoder (Φ_fv), eye_model.encoder (Φ_eye), eye_model.independent_decoder
    (Φ_ei), eye_model.albedo_decoder (Φ_ea), eye_model.visibility_decoder (Φ_ev).

    ``guide_geometry`` (not a parameter): ``GUIDE_DECODED`` (default) or ``GUIDE_TRACKED``, where
    ``forward`` places the guide mesh's head by its ΔG input instead of D_g's offsets.
    """

    guide_geometry: str = GUIDE_DECODED

    def __init__(self, config: ModelConfig, template: PriorTemplate | None = None) -> None:
        super().__init__()
        self.config = config
        self.geometry_decoder = GeometryDecoder(config)
        self.view_independent_decoder = ViewIndependentDecoder(config)
        self.view_dependent_decoder = ViewDependentDecoder(config)
        self.identity_encoder = IdentityEncoder(
            config,
            {
                "geometry": self.geometry_decoder.level_shapes,
                "view_independent": self.view_independent_decoder.level_shapes,
                "view_dependent": self.view_dependent_decoder.level_shapes,
            },
        )
        self.expression_encoder = ExpressionEncoder(config)
        self.eye_model = EyeModel(config)
        self.template = template

    def _require_template(self) -> PriorTemplate:
        if self.template is None:
            raise ValueError(
                "UniversalPrior needs a PriorTemplate for eye crops, the guide mesh and anchoring"
            )
        return self.template

    def encode_identity(
        self, t_mean: Tensor, g_mean: Tensor, t_eye: Tensor | None = None, g_eye: Tensor | None = None
    ) -> IdentityCode:
        """E_id and E_eye (Eqs. (1), (10)).

        Args:
            t_mean, g_mean: [B, 3, H, W] mean albedo texture and mean geometry map (head UV layout).
            t_eye, g_eye: [B, 2, 3, h, w] eye crops; default: cropped from t_mean and g_mean over
                the template's eye boxes (needs the template).
        """
        if t_eye is None or g_eye is None:
            boxes = self._require_template().eye_boxes
            size = self.config.eye_map_size
            t_eye = crop_eye_regions(t_mean, boxes, size) if t_eye is None else t_eye
            g_eye = crop_eye_regions(g_mean, boxes, size) if g_eye is None else g_eye
        return IdentityCode(
            face=self.identity_encoder(t_mean, g_mean), eye=self.eye_model.encode(t_eye, g_eye), g_mean=g_mean
        )

    def encode_expression(
        self,
        delta_g: Tensor,
        sample: bool | None = None,
        generator: torch.Generator | None = None,
        noise: Tensor | None = None,
    ) -> ExpressionCode:
        """E_exp (Eqs. (5)–(6)) of ΔG_exp [B, 3, H, W]; samples z in training mode by default
        (with ``noise`` ε [B, D] when given)."""
        return self.expression_encoder(delta_g, sample=sample, generator=generator, noise=noise)

    def decode_maps(
        self, identity: IdentityCode, z: Tensor, gaze: Tensor, neck: Tensor, view_dir: Tensor
    ) -> PriorMaps:
        """All decoders (Eqs. (7)–(9), (11)–(13)) as UV maps.

        Args:
            identity: encoder outputs.
            z: [B, latent_dim] expression code.
            gaze: [B, 2, 3] unit gaze directions e_l, e_r.
            neck: [B, 3] axis-angle neck rotation r_n.
            view_dir: [B, 3] unit ω_o (``head_view_direction``).
        """
        biases = identity.face.biases
        return PriorMaps(
            geometry=self.geometry_decoder(z, gaze, neck, biases["geometry"]),
            view_independent=self.view_independent_decoder(z, gaze, neck, biases["view_independent"]),
            view_dependent=self.view_dependent_decoder(z, gaze, neck, view_dir, biases["view_dependent"]),
            eye=self.eye_model.decode(identity.eye, gaze, view_dir),
        )

    def decode(
        self,
        identity: IdentityCode,
        expression: ExpressionCode,
        gaze: Tensor,
        neck: Tensor,
        camera_center: Tensor,
        head_offsets: Tensor | None = None,
    ) -> PriorOutput:
        """Decode an identity and expression for a head state and camera into anchored Gaussians.

        Args:
            identity: ``encode_identity`` output.
            expression: ``encode_expression`` output (or an ``ExpressionCode`` built for driving).
            gaze: [B, 2, 3] unit gaze directions (canonical head frame).
            neck: [B, 3] axis-angle r_n.
            camera_center: [B, 3] camera centres in the head frame (metres).
            head_offsets: [B, 3, H, W] the driving ΔG to place the guide mesh's head by instead
                of D_g's offsets (``build_guide_mesh``); None: D_g's, as the paper.
        """
        template = self._require_template()
        maps = self.decode_maps(identity, expression.z, gaze, neck, head_view_direction(camera_center))
        guide = build_guide_mesh(maps.geometry, identity.g_mean, gaze, neck, template, head_offsets)
        decoded = (
            None
            if head_offsets is None
            else build_guide_mesh(maps.geometry, identity.g_mean, gaze, neck, template)
        )
        gaussians = PriorGaussians.cat(
            [
                face_gaussians(
                    identity.face, maps.view_independent, maps.view_dependent, guide, template, self.config
                ),
                eye_gaussians(maps.eye, guide, template, self.config),
            ]
        )
        return PriorOutput(
            gaussians=gaussians,
            guide=guide,
            expression=expression,
            maps=maps,
            kl=kl_divergence(expression.mu, expression.logvar),
            decoded_guide=decoded,
        )

    def forward(
        self,
        t_mean: Tensor,
        g_mean: Tensor,
        delta_g: Tensor,
        gaze: Tensor,
        neck: Tensor,
        camera_center: Tensor,
        sample: bool | None = None,
        noise: Tensor | None = None,
    ) -> PriorOutput:
        """Encode and decode one batch (Fig. 3a).

        Args:
            t_mean: [B, 3, H, W] mean albedo texture T_mean.
            g_mean: [B, 3, H, W] mean geometry map G_mean (metres).
            delta_g: [B, 3, H', W'] ΔG_exp = G_exp − G_mean (metres).
            gaze: [B, 2, 3] unit gaze directions.
            neck: [B, 3] axis-angle neck rotation.
            camera_center: [B, 3] camera centres (head frame).
            sample: reparameterise z (default: in training mode).
            noise: optional reparameterisation ε [B, latent_dim].

        Returns:
            ``PriorOutput``; render it with ``uravatar.model.render.render_prior``.
        """
        identity = self.encode_identity(t_mean, g_mean)
        expression = self.encode_expression(delta_g, sample=sample, noise=noise)
        head_offsets = delta_g if self.guide_geometry == GUIDE_TRACKED else None
        return self.decode(identity, expression, gaze, neck, camera_center, head_offsets)
