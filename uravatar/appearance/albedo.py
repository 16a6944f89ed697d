"""Albedo and illumination of a tracked capture (URAvatar Sec. 3.2.6, by inverse rendering).

The paper de-lights frames with a proprietary portrait relighting network (SwitchLight) and
takes its illumination estimate as the light fit's initialisation (Sec. 3.3.1). We estimate both
from the tracked geometry instead: ``intrinsic.solve_intrinsic`` finds one albedo shared by all
frames and per-frame SH illumination in the head frame; each frame is then de-lit,
albedo = I / S_k(n), with clipped pixels flagged by a confidence and, in captures with a
still-head segment (``pulls_toward_smooth_albedo``), pixels the model cannot explain (cast shadows,
highlights) pulled toward the shared smooth albedo. The screen-space albedo is
what ``uv_bake`` unwraps into T_mean.
"""

from __future__ import annotations

import numpy as np

from uravatar.appearance.albedo_settings import AlbedoEstimate, AlbedoSettings
from uravatar.appearance.intrinsic import (
    LUMINANCE,
    IntrinsicResult,
    IntrinsicSamples,
    cauchy_weight,
    solve_intrinsic,
)
from uravatar.appearance.screen import ScreenGeometry, frame_geometries, vertex_normals
from uravatar.appearance.transfer import shaded_basis, shadowed_transfer


def head_skin_faces(faces: np.ndarray, face_material: np.ndarray, num_head_vertices: int) -> np.ndarray:
    """[F] bool: faces of the head surface (material 0, all corners head vertices)."""
    return (np.asarray(face_material) == 0) & (np.asarray(faces) < num_head_vertices).all(1)


def _frame_samples(
    frame: np.ndarray, geo: ScreenGeometry, usable_face: np.ndarray, settings: AlbedoSettings
) -> tuple[np.ndarray, np.ndarray]:
    """Flat pixel indices and prior weights of one frame's usable samples."""
    tri = geo.triangle
    ok = geo.foreground & usable_face[np.where(tri >= 0, tri, 0)]
    ok &= geo.view_cos >= settings.min_view_cos
    ok &= geo.silhouette_distance >= 1.0
    ok &= frame.max(-1) < settings.saturation
    ok &= frame @ LUMINANCE > settings.dark_floor
    idx = np.flatnonzero(ok)
    if idx.size > settings.max_samples_per_frame:
        idx = idx[np.linspace(0, idx.size - 1, settings.max_samples_per_frame).round().astype(np.int64)]
    ramp = np.clip(geo.silhouette_distance.ravel()[idx] / settings.silhouette_ramp_px, 0.0, 1.0)
    return idx, geo.view_cos.ravel()[idx] * ramp


def _normalization_gain(
    result: IntrinsicResult, samples: IntrinsicSamples, reference: np.ndarray, settings: AlbedoSettings
) -> np.ndarray:
    """[3] g with albedo → g·albedo, SH → SH/g implementing ``settings.normalization``.

    ``reference`` [U] bool: unknowns of the face region (median statistics)."""
    if settings.normalization == "none":
        return np.ones(3)
    median = np.median(result.albedo[reference], axis=0)
    if settings.normalization == "reference_albedo":
        return np.asarray(settings.reference_albedo, np.float64) / np.maximum(median, 1e-8)
    basis = samples.shading_rows(settings.intrinsic.degree)
    shading = np.einsum("nc,ncj->nj", basis, result.sh[samples.frame])
    w = samples.weight * result.robust_weight
    mean = (w[:, None] * shading).sum(0) / max(float(w.sum()), 1e-30)
    gain = mean / float(mean @ LUMINANCE)  # achromatic mean shading of luminance 1
    if settings.level == "face":
        gain *= settings.face_luminance / max(float((median * gain) @ LUMINANCE), 1e-8)
    return gain


def _vertex_occlusion(
    vertices: np.ndarray, faces: np.ndarray, weld: np.ndarray | None, settings: AlbedoSettings
) -> list[np.ndarray]:
    """Per-frame [V, C] occlusion transfer, computed once per distinct mesh."""
    out: list[np.ndarray] = []
    last = None
    for k in range(len(vertices)):
        if last is not None and np.array_equal(vertices[k], vertices[last]):
            out.append(out[last])
            continue
        normals = vertex_normals(vertices[k], faces, weld)
        out.append(
            shadowed_transfer(vertices[k], faces, normals, settings.intrinsic.degree, settings.transfer)
        )
        last = k
    return out


def estimate_albedo(
    frames: np.ndarray,
    masks: np.ndarray,
    vertices: np.ndarray,
    faces: np.ndarray,
    face_material: np.ndarray,
    num_head_vertices: int,
    head_R: np.ndarray,
    head_t: np.ndarray,
    K: np.ndarray,
    weld: np.ndarray | None = None,
    settings: AlbedoSettings | None = None,
    tie_weights: np.ndarray | None = None,
    reference_rotations: np.ndarray | None = None,
    geometries: list[ScreenGeometry] | None = None,
    reference_vertices: np.ndarray | None = None,
    delight: bool = True,
    pull: bool = True,
) -> AlbedoEstimate:
    """Shared albedo and per-frame SH illumination of tracked frames, and the de-lit frames: an
    ``AlbedoEstimate``.

    Args:
        frames: [K, H, W, 3] scene-linear frames.
        masks: [K, H, W] person masks (0/1 or 0/255).
        vertices: [K, V, 3] tracked head-frame vertices (template topology).
        faces: [F, 3] template faces; face_material: [F] (0 skin, 1 eye).
        num_head_vertices: vertices before the eyeballs.
        head_R: [K, 3, 3], head_t: [K, 3] head → camera (x_cam = R x_head + t, metres).
        K: [K, 3, 3] intrinsics.
        weld: [V] canonical vertex ids (seam duplicates → one unknown, smooth normals); the
            template's ``rig.weld``. Default: every vertex its own.
        settings: ``AlbedoSettings``.
        tie_weights: [K] pull of each frame's SH toward the shared SH (``inf``: use it, as in
            the neutral orbit, where the head is static in the world).
        reference_rotations: [K, 3, 3] shared frame → head frame of each frame, when the head
            turns relative to the light (None: the shared SH is in the head frame).
        geometries: the frames' ``screen.frame_geometries`` when already computed.
        reference_vertices: [V] bool, the face region (``face_region.face_region_vertices``)
            whose albedo statistics fix the normalisation; default every observed vertex.
        delight: also de-light every frame (``screen_albedo``, ``confidence``, ``shading``); False
            leaves them None, for callers that stream frames (``delight_frame``; memory).
        pull: de-light with ``delight_frame``'s ``pull`` (``pulls_toward_smooth_albedo`` says
            for which captures); default True.
    """
    st = settings or AlbedoSettings()
    frames = np.asarray(frames)
    faces = np.asarray(faces, np.int64)
    ids = np.arange(vertices.shape[1]) if weld is None else np.asarray(weld, np.int64)
    usable_face = head_skin_faces(faces, face_material, num_head_vertices)
    if geometries is None:
        height, width = frames.shape[1:3]
        geometries = frame_geometries(vertices, faces, head_R, head_t, K, width, height, masks, weld)
    occlusion = _vertex_occlusion(vertices, faces, weld, st) if st.occlusion else [None] * len(frames)
    samples, lookup, edges = _intrinsic_samples(frames, geometries, faces, ids, usable_face, occlusion, st)
    result = solve_intrinsic(samples, edges, st.intrinsic, tie_weights, reference_rotations)
    reference = _reference_unknowns(reference_vertices, lookup, ids, samples.num_vertices)
    gain = _normalization_gain(result, samples, reference, st)
    sh = result.sh / gain

    vertex_albedo, observed = _vertex_albedo(result.albedo * gain, lookup[ids])
    screen_albedo, confidence, shading = (
        _delight_all(frames, geometries, sh, faces, vertex_albedo, observed, usable_face, st, occlusion, pull)
        if delight
        else (None, None, None)
    )
    return AlbedoEstimate(
        screen_albedo=screen_albedo,
        confidence=confidence,
        shading=shading,
        foreground=np.stack([g.foreground for g in geometries]),
        sh=sh,
        shared_sh=result.shared_sh / gain,
        vertex_albedo=vertex_albedo,
        vertex_observed=observed,
        degree=st.intrinsic.degree,
        figures=_figures(samples, result, gain),
    )


def _vertex_albedo(albedo: np.ndarray, canonical: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every template vertex's albedo [V, 3] from its canonical unknown's (``canonical`` [V],
    -1 where unobserved), and which vertices were observed [V]."""
    vertex_albedo = np.zeros((len(canonical), 3))
    observed = canonical >= 0
    vertex_albedo[observed] = albedo[canonical[observed]]
    return vertex_albedo, observed


def _figures(samples: IntrinsicSamples, result: IntrinsicResult, gain: np.ndarray) -> dict:
    last = result.history[-1] if result.history else {}
    return {
        "samples": int(samples.colour.shape[0]),
        "albedo_unknowns": int(samples.num_vertices),
        "inlier_fraction": last.get("inlier_fraction"),
        "median_abs_log_residual": last.get("median_abs_log_residual"),
        "normalization_gain": gain.tolist(),
        "history": result.history,
    }


def _intrinsic_samples(
    frames: np.ndarray,
    geometries: list[ScreenGeometry],
    faces: np.ndarray,
    ids: np.ndarray,
    usable_face: np.ndarray,
    occlusion: list,
    st: AlbedoSettings,
) -> tuple[IntrinsicSamples, np.ndarray, np.ndarray]:
    """The solver's samples over every frame, the vertex → unknown lookup [V] (−1: no sample
    touches it) and the edges [E, 2] of the head surface among the unknowns."""
    parts: dict[str, list] = {
        k: [] for k in ("colour", "normal", "frame", "corners", "bary", "weight", "occlusion")
    }
    for k, geo in enumerate(geometries):
        image = np.asarray(frames[k], np.float64)
        idx, w = _frame_samples(image, geo, usable_face, st)
        tri = geo.triangle.ravel()[idx]
        if occlusion[k] is not None:
            parts["occlusion"].append(
                np.einsum("nk,nkc->nc", geo.barycentrics.reshape(-1, 3)[idx], occlusion[k][faces[tri]])
            )
        parts["colour"].append(image.reshape(-1, 3)[idx])
        parts["normal"].append(geo.normal.reshape(-1, 3)[idx])
        parts["frame"].append(np.full(idx.size, k))
        parts["corners"].append(ids[faces[tri]])
        parts["bary"].append(geo.barycentrics.reshape(-1, 3)[idx])
        parts["weight"].append(w)
    cat = {k: np.concatenate(v) for k, v in parts.items() if v}

    # Unknowns: the (welded) vertices that samples touch; edges of the head surface among them.
    used, compact = np.unique(cat["corners"], return_inverse=True)
    lookup = np.full(len(ids), -1)
    lookup[used] = np.arange(used.size)
    head_faces = ids[faces[usable_face]]
    edges = np.concatenate([head_faces[:, [0, 1]], head_faces[:, [1, 2]], head_faces[:, [2, 0]]])
    edges = lookup[edges]
    edges = edges[(edges >= 0).all(1)]
    samples = IntrinsicSamples(
        colour=cat["colour"],
        normal=cat["normal"],
        frame=cat["frame"],
        corners=compact.reshape(-1, 3),
        barycentrics=cat["bary"],
        weight=cat["weight"],
        num_frames=len(geometries),
        num_vertices=used.size,
        occlusion=cat.get("occlusion"),
    )
    return samples, lookup, edges


def _reference_unknowns(
    reference_vertices: np.ndarray | None, lookup: np.ndarray, ids: np.ndarray, count: int
) -> np.ndarray:
    """[count] the unknowns whose albedo fixes the normalisation: those of ``reference_vertices``
    where any has a sample, else all."""
    reference = np.ones(count, bool)
    if reference_vertices is not None:
        chosen = lookup[ids[np.flatnonzero(reference_vertices)]]
        if (chosen >= 0).any():
            reference[:] = False
            reference[chosen[chosen >= 0]] = True
    return reference


def pulls_toward_smooth_albedo(static: np.ndarray) -> bool:
    """Whether a capture is de-lit with the pull toward the smooth albedo (``delight_frame``), in
    every frame: a capture with a still-head segment (``static`` [K], the neutral orbit) is, one
    without (a real selfie clip) is not.

    Under a still head a cast shadow is the same in every frame, and only the smooth model can
    flag it. Where the head moves under the light, shadows move over the face and T_mean's merge
    across frames rejects them (``uv_bake``). The smooth albedo lives on the template's vertices
    (about 50 across the face) and holds no eyebrow, lip line or spectacle rim, so the pull took
    them for shadows: on the real clip glasses_talking (no still-head frames) T_mean was a smear
    of the face with the pull and shows its features without it; its avatar reproduced the clip
    at 25.21 dB instead of 24.89, the zero-shot prior at 22.94 instead of 21.53 (validation;
    docs/appearance_stages.md). A capture with a still-head segment keeps the pull on its moving
    frames too: the merge weighs their detail against the pulled majority and rejects most of it,
    while their shadows stay (the synthetic validation subject val_a, pulled on its 40 orbit
    frames only, relit at MAE / MSE / SSIM 0.0781 / 0.0114 / 0.7986 against 0.0774 / 0.0113 /
    0.8009 pulled throughout).
    """
    return bool(np.asarray(static, bool).any())


def _delight_all(
    frames, geometries, sh, faces, vertex_albedo, observed, usable_face, st, occlusion, pull
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every frame de-lit (``delight_frame``): albedo [K, H, W, 3], confidence [K, H, W],
    shading [K, H, W, 3]."""
    num_frames, height, width = np.asarray(frames).shape[:3]
    screen_albedo = np.zeros((num_frames, height, width, 3), np.float32)
    confidence = np.zeros((num_frames, height, width), np.float32)
    shading = np.zeros((num_frames, height, width, 3), np.float32)
    for k, geo in enumerate(geometries):
        screen_albedo[k], confidence[k], shading[k] = delight_frame(
            np.asarray(frames[k], np.float64),
            geo,
            sh[k],
            faces,
            vertex_albedo,
            observed,
            usable_face,
            st,
            occlusion[k],
            pull=pull,
        )
    return screen_albedo, confidence, shading


def delight_frame(
    frame: np.ndarray,
    geo: ScreenGeometry,
    sh: np.ndarray,
    faces: np.ndarray,
    vertex_albedo: np.ndarray,
    vertex_observed: np.ndarray,
    model_faces: np.ndarray,
    settings: AlbedoSettings,
    vertex_occlusion: np.ndarray | None = None,
    pull: bool = True,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """De-lit albedo [H, W, 3], confidence [H, W] and shading [H, W, 3] of one frame
    (``vertex_occlusion`` [V, C]: the shadowed-transfer correction, or None).

    albedo = I / S(n) where the pixel fits the model; with ``pull``, toward the shared smooth
    albedo ρ where it does not: albedo = c · I/S + (1 − c) · ρ with c the log-ratio confidence
    (faces without a model albedo, e.g. the eyes, keep I/S and their confidence from clipping and
    shading only). Without ``pull`` every lit pixel keeps I/S, confidence from clipping only.

    Public so a step can stream frames: ``delight_frame(frame_k, geo_k, est.sh[k], faces,
    est.vertex_albedo, est.vertex_observed, head_skin_faces(...), settings)``.

    Args:
        frame: [H, W, 3] linear frame.
        geo: its ``ScreenGeometry``.
        sh: [C, 3] the frame's radiance SH (head frame).
        faces: [F, 3] template faces.
        vertex_albedo: [V, 3] shared smooth albedo; vertex_observed: [V] bool.
        model_faces: [F] bool faces the smooth albedo models (``head_skin_faces``).
        settings: ``AlbedoSettings`` (confidence scale, clipping, shading floor).
        vertex_occlusion: [V, C] occlusion transfer, or None.
        pull: pull pixels that stray from ρ toward it (``pulls_toward_smooth_albedo`` says where).
    """
    fg = geo.foreground
    degree = int(np.sqrt(sh.shape[0])) - 1
    occ = None
    if vertex_occlusion is not None:
        corners_fg = faces[geo.triangle[fg]]
        occ = np.einsum("nk,nkc->nc", geo.barycentrics[fg], vertex_occlusion[corners_fg])
    shading = np.zeros(fg.shape + (3,))
    shading[fg] = shaded_basis(geo.normal[fg], occ, degree) @ sh
    lum = shading @ LUMINANCE
    median = float(np.median(lum[fg])) if fg.any() else 1.0
    lit = fg & (lum > settings.min_shading_fraction * median) & (shading.min(-1) > 0)
    raw = np.where(lit[..., None], frame / np.where(shading > 0, shading, 1.0), 0.0)

    tri = np.where(geo.triangle >= 0, geo.triangle, 0)
    corners = faces[tri]
    has_model = lit & model_faces[tri] & vertex_observed[corners].all(-1)
    model = np.einsum("hwk,hwkc->hwc", geo.barycentrics, vertex_albedo[corners])
    ratio = np.log(np.maximum(raw @ LUMINANCE, 1e-4) / np.maximum(model @ LUMINANCE, 1e-4))
    conf = np.where(has_model & pull, cauchy_weight(ratio, settings.outlier_scale), 1.0)
    conf = np.where(lit & (frame.max(-1) < settings.saturation), conf, 0.0)
    albedo = np.where(has_model[..., None], conf[..., None] * raw + (1.0 - conf[..., None]) * model, raw)
    albedo = np.where(lit[..., None], albedo, 0.0)
    return albedo.astype(np.float32), conf.astype(np.float32), shading.astype(np.float32)
