"""Intrinsic decomposition of tracked frames: one shared albedo, per-frame SH illumination.

The image model of a Lambertian surface under distant light (Ramamoorthi & Hanrahan 2001):

    I_p = ρ(x_p) · S_k(n_p),    S_k(n) = shading_basis(n) @ L_k            (L_k: frame k's SH)

with ρ shared by all frames (it is the same skin) and interpolated from per-vertex unknowns of the
tracked template, so every frame constrains the same albedo. Unknowns are found by robust
alternating (iteratively reweighted) least squares:

1. illumination step: for fixed ρ each frame's SH is linear least squares; a shared SH
   (the head frame's, when the head is static in the world: the neutral orbit) is fitted to all
   frames at once and each frame's SH is tied to it with a per-frame weight. Both live in the
   cone of non-negative radiance (``illumination.fit_sh_cone``).
2. albedo step: for fixed illumination ρ solves a sparse linear system: data term plus a
   mesh-Laplacian smoothness prior on luminance and chromaticity. The prior is what makes the
   split well posed: a per-vertex albedo can absorb any shading, but shading that follows the
   normals is cheaper to explain with the SH than with albedo gradients. The Laplacian is
   edge-aware (Welsch weights on the log-albedo jump across each mesh edge, re-estimated every
   iteration), so it flattens albedo within a material and leaves material borders (hairline,
   brows, lips, clothes) free: a prior that smoothed across them would bend the light instead.
3. reweighting: Cauchy weights on the log-ratio residual log(I / ρS) reject cast shadows
   (I ≪ ρS), specular highlights and saturation (I ≫ ρS) that the model cannot explain.

Each frame's ρS product is invariant under ρ → gρ, L → L/g per channel; the solver keeps the
albedo's median at a reference value, and callers apply their own normalisation convention.
Pure numpy/scipy on flattened samples so it can be tested without rendering.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.optimize import nnls
from scipy.sparse.linalg import splu

from uravatar.appearance.illumination import cone_basis, fit_sh_cone, shading_bands
from uravatar.appearance.mesh_operators import (
    edge_weights,
    interpolation_matrix,
    mesh_laplacian,
    unique_edges,
)
from uravatar.appearance.transfer import shaded_basis
from uravatar.render.sh import sh_basis

LUMINANCE = np.array([0.2126, 0.7152, 0.0722])
ALBEDO_FLOOR = 1e-4


def opponent_transform(reference: np.ndarray) -> np.ndarray:
    """[3, 3] rows: luminance, R − κ_R G, B − κ_B G with κ the reference albedo's R/G and B/G.

    The albedo prior weights luminance and chromaticity differently in these coordinates; the
    chromatic rows vanish for a brightness change of the reference colour (ρ ∝ reference), so a
    dark brow on skin costs luminance smoothness only (a linearisation of log-chromaticity).
    """
    g = max(float(reference[1]), 1e-6)
    return np.array([LUMINANCE, [1.0, -reference[0] / g, 0.0], [0.0, -reference[2] / g, 1.0]])


@dataclass(frozen=True)
class IntrinsicSettings:
    """Robust alternating least squares.

    Fields:
        degree: SH degree of the illumination; default 2 (what irradiance determines: bands
            0–2; degree 4 sharpens terminators at 3× the cost).
        iterations: alternations of the illumination and albedo steps; default 12.
        smoothness: weight of the albedo's luminance Laplacian, relative to the mean data weight
            per vertex; default 3000. Strong on purpose: within a material the albedo is close
            to constant at the scale of the template's vertices, and everything that follows the
            normals is left to the light. Material borders are spared by ``edge_scale``.
        chroma_smoothness: the same for the two chromatic channels; default 3000.
        edge_scale: σ of the robust (Welsch) weight of each mesh edge in the smoothness prior,
            on the norm of the log-albedo difference across it (measured on the data-only
            albedo of the previous iteration); default 0.1. Edges between different materials
            (skin–hair, skin–brow, skin–shirt) get almost no weight, so the prior smooths
            within materials and does not bend the light to hide their borders. ``inf`` gives
            the plain (quadratic) Laplacian.
        albedo_ridge: pull of every vertex toward the median albedo, relative like smoothness;
            keeps vertices with little data determined; default 1e-3.
        robust_scale: σ of the Cauchy weight on the log-ratio residual; default 0.12 (a sample
            whose brightness is 12% off the model keeps half its weight).
        tie_weight: default pull of every frame's SH toward the shared SH, relative to the
            frame's data weight (trace of its normal matrix per coefficient); default 1.0.
            ``inf`` makes the frame use the shared SH.
        cone_directions: directions spanning the non-negative radiance cone; default 128.
        cone_ridge: ridge on the cone weights (relative); default 1e-4.
        albedo_reference: median albedo the solver holds (the scale of the ρ·S ambiguity);
            default 0.5.
    """

    degree: int = 2
    iterations: int = 12
    smoothness: float = 3000.0
    chroma_smoothness: float = 3000.0
    edge_scale: float = 0.1
    albedo_ridge: float = 1e-3
    robust_scale: float = 0.12
    tie_weight: float = 1.0
    cone_directions: int = 128
    cone_ridge: float = 1e-4
    albedo_reference: float = 0.5


@dataclass
class IntrinsicSamples:
    """Observations, one row per pixel sample.

    Fields:
        colour: [N, 3] linear radiance.
        normal: [N, 3] unit head-frame normals.
        frame: [N] int frame index 0..K-1.
        corners: [N, 3] int unknown-vertex ids (0..U-1) of the sample's triangle.
        barycentrics: [N, 3].
        weight: [N] prior confidence (geometry: view angle, silhouette distance).
        num_frames: K.
        num_vertices: U.
        occlusion: [N, C] occluded part of the shading transfer (``transfer``), or None for
            unshadowed shading.
    """

    colour: np.ndarray
    normal: np.ndarray
    frame: np.ndarray
    corners: np.ndarray
    barycentrics: np.ndarray
    weight: np.ndarray
    num_frames: int
    num_vertices: int
    occlusion: np.ndarray | None = None

    def shading_rows(self, degree: int) -> np.ndarray:
        """[N, C] shading design rows: S_p = rows @ L."""
        return shaded_basis(self.normal, self.occlusion, degree)


@dataclass
class IntrinsicResult:
    """Fields:
    albedo: [U, 3] per-vertex albedo (smooth model).
    sh: [K, C, 3] per-frame radiance SH, head frame of each frame.
    shared_sh: [C, 3] the shared SH in the reference frame.
    robust_weight: [N] final Cauchy weight of every sample (0..1).
    history: per-iteration figures (weighted relative residual, inlier fraction).
    """

    albedo: np.ndarray
    sh: np.ndarray
    shared_sh: np.ndarray
    robust_weight: np.ndarray
    history: list[dict] = field(default_factory=list)


def cauchy_weight(residual: np.ndarray, scale: float) -> np.ndarray:
    """Cauchy IRLS weight 1 / (1 + (r/σ)²)."""
    return 1.0 / (1.0 + (residual / scale) ** 2)


def log_ratio(colour: np.ndarray, model: np.ndarray, floor: float = 1e-4) -> np.ndarray:
    """[N] log of observed over modelled luminance, floored against division by zero."""
    return np.log(np.maximum(colour @ LUMINANCE, floor) / np.maximum(model @ LUMINANCE, floor))


def _nnls_quadratic(q: np.ndarray, r: np.ndarray, ridge: float) -> np.ndarray:
    """argmin wᵀ Q w − 2 rᵀ w + μ ||w||² over w ≥ 0 (μ relative to mean diag Q)."""
    mu = ridge * max(float(np.mean(np.diag(q))), 1e-30)
    chol = np.linalg.cholesky(q + mu * np.eye(q.shape[0]))
    w, _ = nnls(chol.T, np.linalg.solve(chol, r), maxiter=50 * q.shape[0])
    return w


class _Illumination:
    """The illumination step: normal equations per frame, shared cone fit, tied per-frame fits."""

    def __init__(
        self,
        samples: IntrinsicSamples,
        settings: IntrinsicSettings,
        tie: np.ndarray,
        rotations: np.ndarray | None,
    ):
        self.settings = settings
        self.samples = samples
        self.basis = samples.shading_rows(settings.degree)  # [N, C]
        self.active = shading_bands(settings.degree)
        self.tie = tie
        directions, self.cone = cone_basis(settings.degree, settings.cone_directions)
        # Cone rows of the shared (reference-frame) directions seen in each frame's head frame.
        if rotations is None:
            self.frame_cones = None
        else:
            self.frame_cones = np.stack(
                [sh_basis(directions @ np.asarray(r, np.float64).T, settings.degree) for r in rotations]
            )

    def _normal_equations(
        self, albedo_at: np.ndarray, weight: np.ndarray, channel: int
    ) -> tuple[np.ndarray, np.ndarray]:
        s = self.samples
        k = s.num_frames
        b = self.basis[:, self.active]
        x = albedo_at[:, channel]
        wx = weight * x
        design = b * np.sqrt(weight * x * x)[:, None]
        c = b.shape[1]
        a = np.zeros((k, c, c))
        rhs = np.zeros((k, c))
        order = np.argsort(s.frame, kind="stable")
        bounds = np.searchsorted(s.frame[order], np.arange(k + 1))
        for f in range(k):
            idx = order[bounds[f] : bounds[f + 1]]
            if idx.size:
                a[f] = design[idx].T @ design[idx]
                rhs[f] = b[idx].T @ (wx[idx] * s.colour[idx, channel])
        return a, rhs

    def solve(self, albedo_at: np.ndarray, weight: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-frame SH [K, C, 3] and shared SH [C, 3] for albedo at the samples [N, 3]."""
        st = self.settings
        k = self.samples.num_frames
        full = self.basis.shape[1]
        cone = self.cone[:, self.active]
        per_frame = np.zeros((k, full, 3))
        shared = np.zeros((full, 3))
        for ch in range(3):
            a, rhs = self._normal_equations(albedo_at, weight, ch)
            if self.frame_cones is None:
                shared_c, _ = fit_sh_cone(a.sum(0), rhs.sum(0), cone, st.cone_ridge)
                priors = np.repeat(shared_c[None], k, axis=0)
            else:
                cones = self.frame_cones[:, :, self.active]  # [K, D, C]
                q = np.einsum("kdc,kce,kfe->df", cones, a, cones)
                r = np.einsum("kdc,kc->d", cones, rhs)
                w = _nnls_quadratic(q, r, st.cone_ridge)
                shared_c = cone.T @ w
                priors = np.einsum("kdc,d->kc", cones, w)
            shared[self.active, ch] = shared_c
            for f in range(k):
                data = float(np.trace(a[f])) / a.shape[1]
                if data <= 0 or not np.isfinite(self.tie[f]):
                    per_frame[f, self.active, ch] = priors[f]
                    continue
                c_f, _ = fit_sh_cone(a[f], rhs[f], cone, st.cone_ridge, priors[f], self.tie[f] * data)
                per_frame[f, self.active, ch] = c_f
        return per_frame, shared

    def shading(self, sh: np.ndarray) -> np.ndarray:
        """[N, 3] shading of every sample under its frame's SH [K, C, 3]."""
        return np.einsum("nc,ncj->nj", self.basis, sh[self.samples.frame])


def _albedo_step(
    interp: sp.csr_matrix,
    laplacian: sp.csr_matrix,
    colour: np.ndarray,
    shading: np.ndarray,
    weight: np.ndarray,
    settings: IntrinsicSettings,
    reference: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-vertex albedo [U, 3] for fixed shading: min Σ w (I − S·ρ)² + prior, with the prior in
    the coordinates of ``opponent_transform(reference)``. Channels couple through the prior, so the system is
    solved for all three channels at once ([3U, 3U], sparse). Also returns the data-only
    albedo [U, 3] (no prior: each vertex's weighted I·S / S² ratio), from which edges are
    weighted."""
    u = interp.shape[1]
    blocks = []
    rhs = []
    data_diag = []
    for ch in range(3):
        q = weight * shading[:, ch] ** 2
        m = (interp.T @ sp.diags(q) @ interp).tocsr()
        blocks.append(m)
        data_diag.append(m.diagonal())
        rhs.append(interp.T @ (weight * shading[:, ch] * colour[:, ch]))
    scale = (
        float(np.mean(np.concatenate(data_diag)[np.concatenate(data_diag) > 0]))
        if np.any(np.concatenate(data_diag) > 0)
        else 1.0
    )
    data = sp.block_diag(blocks, format="csr")
    # Prior on opponent channels: Σ_o λ_o ρ_oᵀ L ρ_o with ρ_o = T ρ → (Tᵀ Λ T) ⊗ L.
    lam = np.diag([settings.smoothness, settings.chroma_smoothness, settings.chroma_smoothness]) * scale
    opponent = opponent_transform(reference)
    colour_metric = opponent.T @ lam @ opponent
    prior = sp.kron(sp.csr_matrix(colour_metric), laplacian, format="csr")
    ridge = settings.albedo_ridge * scale
    system = (data + prior + ridge * sp.eye(3 * u)).tocsc()
    vector = np.concatenate(rhs) + ridge * np.repeat(reference, u)
    solution = splu(system).solve(vector)
    diag = np.stack(data_diag, 1)
    raw = np.where(diag > 0, np.stack(rhs, 1) / np.where(diag > 0, diag, 1.0), reference)
    return solution.reshape(3, u).T, raw


def solve_intrinsic(
    samples: IntrinsicSamples,
    edges: np.ndarray,
    settings: IntrinsicSettings | None = None,
    tie_weights: np.ndarray | None = None,
    reference_rotations: np.ndarray | None = None,
    skin: np.ndarray | None = None,
) -> IntrinsicResult:
    """Shared per-vertex albedo and per-frame SH illumination from pixel samples.

    Args:
        samples: observations (``IntrinsicSamples``).
        edges: [E, 2] mesh edges between unknown vertices (for the smoothness prior).
        settings: solver settings.
        tie_weights: [K] per-frame pull toward the shared SH (default ``settings.tie_weight``);
            large or ``inf`` for frames where the head is static in the world (one light in
            the head frame), small where the head turned relative to the world.
        reference_rotations: [K, 3, 3] rotations from the shared SH's frame into each frame's
            head frame (directions ω_k = R_k ω); None when all frames share the head frame.
        skin: [U] bool vertices whose albedo median is held at ``albedo_reference`` (default all).

    Returns:
        ``IntrinsicResult``.
    """
    st = settings or IntrinsicSettings()
    k, u = samples.num_frames, samples.num_vertices
    tie = np.full(k, st.tie_weight) if tie_weights is None else np.asarray(tie_weights, np.float64)
    interp = interpolation_matrix(samples.corners, samples.barycentrics, u)
    edges = unique_edges(edges)
    laplacian = mesh_laplacian(edges, u)
    illumination = _Illumination(samples, st, tie, reference_rotations)
    skin = np.ones(u, bool) if skin is None else np.asarray(skin, bool)

    # Start from uniform light: albedo is the smoothed image, shading constant.
    observed = np.asarray(interp.sum(0)).ravel() > 0
    albedo = np.full((u, 3), st.albedo_reference)
    prior_w = samples.weight.astype(np.float64)
    robust = np.ones_like(prior_w)
    history: list[dict] = []
    sh = shared = None
    for iteration in range(st.iterations):
        weight = prior_w * robust
        if iteration == 0:
            shading = np.ones_like(samples.colour)
        else:
            sh, shared = illumination.solve(interp @ albedo, weight)
            shading = illumination.shading(sh)
        median = (
            np.median((interp @ albedo)[weight > 0], axis=0) if iteration else np.full(3, st.albedo_reference)
        )
        albedo, raw = _albedo_step(interp, laplacian, samples.colour, shading, weight, st, median)
        albedo = np.maximum(albedo, ALBEDO_FLOOR)  # the linear solve can undershoot at dark borders
        laplacian = mesh_laplacian(edges, u, edge_weights(raw, edges, st.edge_scale))
        # Hold the ρ·S scale: albedo median over skin at the reference, illumination inverse.
        sel = skin & observed
        gain = st.albedo_reference / np.maximum(np.median(albedo[sel], axis=0), 1e-6)
        albedo = albedo * gain
        if sh is not None:
            sh, shared = sh / gain, shared / gain
            shading = shading / gain
        model = (interp @ albedo) * shading
        residual = log_ratio(samples.colour, model)
        robust = cauchy_weight(residual, st.robust_scale)
        history.append(
            {
                "iteration": iteration,
                "median_abs_log_residual": float(np.median(np.abs(residual))),
                "inlier_fraction": float(np.mean(np.abs(residual) < 2.0 * st.robust_scale)),
            }
        )
    if sh is None:  # a single iteration: fit the light once for the final albedo
        sh, shared = illumination.solve(interp @ albedo, prior_w * robust)
    return IntrinsicResult(albedo=albedo, sh=sh, shared_sh=shared, robust_weight=robust, history=history)
