"""The albedo estimate's settings and result (``uravatar.appearance.albedo``)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from uravatar.appearance.intrinsic import (
    IntrinsicSettings,
)
from uravatar.appearance.transfer import TransferSettings

NORMALIZATIONS = ("grey_light", "reference_albedo", "none")


LEVELS = ("face", "radiance")


# ColorChecker "light skin" patch (sRGB 194, 150, 130) in linear sRGB: a neutral skin reference.
LIGHT_SKIN_REFERENCE = (0.539, 0.305, 0.223)


@dataclass(frozen=True)
class AlbedoSettings:
    """Albedo estimation of a tracked capture.

    Fields:
        intrinsic: settings of the alternating solver (SH degree, priors, robust scale).
        occlusion: shade with shadowed diffuse transfer (``transfer``: the mesh's own
            occlusion of the light in eye sockets, under the nose and chin); computed once per
            distinct tracked mesh (~1 s; once for a neutral orbit). Default False: at SH degree 2
            it helps soft light and hurts a hard sun about equally on the synthetic world; with
            degree 4 it helps both (T_mean ΔE −0.1 to −0.3).
        transfer: visibility sampling of the shadowed transfer.
        max_samples_per_frame: pixels per frame the solver sees (a regular subsample of the
            usable ones); default 6000, enough for ~10⁴ albedo unknowns over a dozen frames.
        min_view_cos: samples need n·v at least this (grazing pixels mix surface and
            background, and their normals are least reliable); default 0.3.
        silhouette_ramp_px: sample weight ramps from 0 at the silhouette to 1 this many pixels
            inside (mask and tracking errors live at the outline); default 4.
        saturation: a pixel with any channel at or above this is clipped: never a sample, zero
            confidence; default 0.98.
        dark_floor: samples need luminance above this (noise dominates below); default 0.002.
        outlier_scale: σ of the log-ratio confidence of the de-lit pixels: confidence =
            1 / (1 + (log(I / ρS) / σ)²) against the shared smooth albedo ρ; default 0.15: pores
            (±7%) keep confidence 0.8, cast shadows and highlights fall to the smooth albedo.
            On the synthetic world 0.15 beats 0.25 and 0.35 against ground truth (I/S carries
            noise and shading error comparable to fine skin detail); larger keeps more detail.
            Applied only where ``estimate_albedo``'s ``pull`` is set
            (``albedo.pulls_toward_smooth_albedo`` says for which captures and why).
        min_shading_fraction: pixels whose shading is below this fraction of the frame's median
            shading get zero confidence (I/S amplifies noise); default 0.05.
        normalization: how the per-channel ρ·S ambiguity is fixed (no image can: a subject's
            colour and the light's colour only appear as their product). ``grey_light``
            (default): the mean shading over the observed head is achromatic (grey world on
            the illuminant), so the albedo keeps the subject's own colour wherever the light is
            near white (the studio; most rooms). ``reference_albedo``: the face-region median
            albedo equals ``reference_albedo`` (a skin prior; removes the light's colour
            entirely, and with it the subject's skin hue). ``none``: the solver's scale.
        level: the overall brightness under ``grey_light``: ``face`` (default) sets the median
            face-region albedo luminance to ``face_luminance`` (exposure-independent, what auto
            exposure leaves knowable), ``radiance`` sets the mean shading luminance to 1
            (albedo in the frames' units).
        face_luminance: median face albedo luminance under level ``face``; default 0.347 (the
            luminance of ``reference_albedo``).
        reference_albedo: linear sRGB skin colour of ``reference_albedo`` normalisation;
            default the ColorChecker light-skin patch.
    """

    intrinsic: IntrinsicSettings = field(default_factory=IntrinsicSettings)
    occlusion: bool = False
    transfer: TransferSettings = field(default_factory=TransferSettings)
    max_samples_per_frame: int = 6000
    min_view_cos: float = 0.3
    silhouette_ramp_px: float = 4.0
    saturation: float = 0.98
    dark_floor: float = 0.002
    outlier_scale: float = 0.15
    min_shading_fraction: float = 0.05
    normalization: str = "grey_light"
    level: str = "face"
    face_luminance: float = 0.347
    reference_albedo: tuple[float, float, float] = LIGHT_SKIN_REFERENCE

    def __post_init__(self) -> None:
        if self.normalization not in NORMALIZATIONS:
            raise ValueError(f"normalization must be one of {NORMALIZATIONS}, got {self.normalization!r}")
        if self.level not in LEVELS:
            raise ValueError(f"level must be one of {LEVELS}, got {self.level!r}")


@dataclass
class AlbedoEstimate:
    """Result of ``estimate_albedo`` (K frames of H × W, C = (degree+1)² SH coefficients).

    Fields:
        screen_albedo: [K, H, W, 3] float32 de-lit albedo (0 on background); None when
            ``estimate_albedo(..., delight=False)``.
        confidence: [K, H, W] float32 in [0, 1]: how well the pixel fits the shared albedo and
            the frame's light (0 on background, clipped or unlit pixels), or None.
        shading: [K, H, W, 3] float32 S_k(n) = E/π of each foreground pixel, or None.
        foreground: [K, H, W] bool, mesh coverage ∧ person mask.
        sh: [K, C, 3] per-frame radiance SH in each frame's head frame.
        shared_sh: [C, 3] shared radiance SH (head frame of a static head, or the reference
            frame of ``reference_rotations``).
        vertex_albedo: [V, 3] the smooth shared albedo at template vertices (0 where unseen).
        vertex_observed: [V] bool.
        degree: SH degree.
        figures: headline numbers (samples, inlier fraction, residual, normalisation gain).
    """

    screen_albedo: np.ndarray | None
    confidence: np.ndarray | None
    shading: np.ndarray | None
    foreground: np.ndarray
    sh: np.ndarray
    shared_sh: np.ndarray
    vertex_albedo: np.ndarray
    vertex_observed: np.ndarray
    degree: int
    figures: dict = field(default_factory=dict)
