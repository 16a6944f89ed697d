"""Staged inverse-rendering fit of the tracked head (URAvatar Sec. 3.2.5, PiCA-style tracking):

1. rigid: per-frame head-pose refinements only (template shape), landmarks + silhouette;
2. identity: the identity offset map and eye positions on the frames of the neutral segment,
   adding photometric consistency with a jointly fitted UV texture and a mesh Laplacian;
3. expression: per-frame codes and the expression decoder on every frame, with neutral-segment
   codes pinned at zero and temporal smoothness of codes and poses.

The silhouette term samples the mask's signed distance at surface points on the rendered
outline; the photometric term renders the texture through the differentiable rasterizer, so
both move vertices. Everything runs on the frames' own pixels, never on ground truth.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np
import torch
from torch import Tensor
from torch.nn import functional as F
from tqdm import tqdm

from uravatar.geometry.head_template import HeadTemplate
from uravatar.geometry.rasterizer import Fragments, interpolate, rasterize_screen
from uravatar.tracking import losses as L
from uravatar.tracking.head_model import TrackedHead
from uravatar.tracking.inputs import MeshTrackInputs
from uravatar.tracking.settings import MeshTrackSettings

_LOG = logging.getLogger("mesh_track")


@dataclass
class TrackingResult:
    """vertices [K, V, 3] head frame; head_R [K, 3, 3], head_t [K, 3] refined poses; codes
    [K, C]; neutral [V, 3] (identity shape, neutral expression, eyes forward, no neck turn);
    texture [T, T, 3] linear; history: one dict of loss terms per step (with its stage)."""

    vertices: np.ndarray
    head_R: np.ndarray
    head_t: np.ndarray
    codes: np.ndarray
    neutral: np.ndarray
    texture: np.ndarray
    history: list[dict[str, float]]
    model: TrackedHead


class _Targets:
    """Tensors of the inputs prepared once: landmarks, weights, signed distances, images."""

    def __init__(self, inputs: MeshTrackInputs, template: HeadTemplate, settings: MeshTrackSettings) -> None:
        self.px = inputs.width / 180.0
        self.K = torch.as_tensor(inputs.K, dtype=torch.float32)
        # A frame without a face has NaN landmarks; weight 0 times NaN is still NaN, and one NaN
        # in the loss would poison every parameter at the first step.
        found = np.isfinite(inputs.points).all(-1) & np.isfinite(inputs.confidence)
        self.points = torch.as_tensor(
            np.where(found[..., None], inputs.points, 0.0).astype(inputs.points.dtype)
        )
        confidence = np.where(found, inputs.confidence, 0.0)
        weights = confidence * (confidence >= settings.min_confidence)
        weights[:, :17] *= settings.w_contour_landmarks
        weights[:, list(settings.heldout_landmarks)] = 0.0  # measured, never fitted
        weights *= inputs.usable[:, None]
        self.landmark_weights = torch.as_tensor(weights, dtype=torch.float32)
        self.sdf = torch.as_tensor(np.stack([L.signed_distance(m) for m in inputs.masks]))[:, None]
        scale = settings.render_scale
        self.small_size = (max(8, round(inputs.height * scale)), max(8, round(inputs.width * scale)))
        h, w = self.small_size
        self.small_frames = torch.as_tensor(
            np.stack([cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA) for f in inputs.frames])
        )
        small_masks = np.stack(
            [cv2.resize(m.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST) for m in inputs.masks]
        )
        self.small_masks = torch.as_tensor(
            np.stack([cv2.erode(m, np.ones((3, 3), np.uint8)) for m in small_masks]) > 0
        )
        sx, sy = w / inputs.width, h / inputs.height
        S = torch.tensor([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1]], dtype=torch.float32)
        self.small_K = S @ self.K
        self.timestamps = torch.tensor(np.array(inputs.timestamps), dtype=torch.float32)
        gaps = np.diff(inputs.timestamps)
        self.gaps = torch.as_tensor(
            np.maximum(gaps / max(np.median(gaps), 1e-6), 1e-3) if len(gaps) else np.ones(0),
            dtype=torch.float32,
        )
        self.skin_faces = torch.as_tensor(template.face_material == 0)
        colmap = np.char.startswith(inputs.pose_source.astype(str), "colmap")
        self.pose_prior = torch.as_tensor(
            np.where(colmap, settings.w_pose_prior, settings.w_pose_prior_free), dtype=torch.float32
        )
        self.static = torch.as_tensor(inputs.static & inputs.usable)
        rows = inputs.code_rows
        self.code_rows = torch.as_tensor(rows)
        code_static = np.zeros(int(rows.max()) + 1 if rows.size else 0, bool)
        np.logical_or.at(code_static, rows, inputs.static & inputs.usable)
        self.code_static = torch.as_tensor(code_static)
        # Temporal smoothness of codes only when each frame has its own code in time order.
        self.codes_in_time = inputs.code_index is None
        self.usable = torch.as_tensor(inputs.usable)
        # The identity stage fits the neutral segment, or every frame when there is none.
        self.identity_frames = self.static if bool(self.static.any()) else self.usable


def _in_view(pixels: Tensor, z: Tensor, height: int, width: int) -> Tensor:
    return (
        (z > 1e-3)
        & (pixels[..., 0] >= 0)
        & (pixels[..., 0] <= width - 1)
        & (pixels[..., 1] >= 0)
        & (pixels[..., 1] <= height - 1)
    )


def render_fragments(vertices_cam: Tensor, faces: Tensor, K: Tensor, size: tuple[int, int]) -> Fragments:
    """Rasterize one frame's camera-frame ``vertices [V, 3]`` with intrinsics ``K [3, 3]``."""
    pixels = L.project(vertices_cam[None], K[None])[0]
    return rasterize_screen(pixels, vertices_cam[:, 2], faces, size[0], size[1])


def _outline_points(fragments: Fragments, faces: Tensor, vertices_cam: Tensor, border: int = 2) -> Tensor:
    """Surface points ``[N, 3]`` (differentiable in the vertices) under the pixels on the
    rendered silhouette's outline, away from the image border."""
    mask = (fragments.triangle_id >= 0).to(torch.float32)[None, None]
    eroded = -F.max_pool2d(-mask, 3, stride=1, padding=1)
    outline = (mask - eroded)[0, 0] > 0
    outline[:border], outline[-border:], outline[:, :border], outline[:, -border:] = (
        False,
        False,
        False,
        False,
    )
    rows, cols = outline.nonzero(as_tuple=True)
    tri = fragments.triangle_id[rows, cols]
    bary = fragments.barycentrics[rows, cols].detach()
    corners = vertices_cam[faces[tri]]
    return (bary[..., None] * corners).sum(1)


class _Fitter:
    def __init__(self, inputs: MeshTrackInputs, template: HeadTemplate, settings: MeshTrackSettings) -> None:
        self.inputs, self.template, self.settings = inputs, template, settings
        self.model = TrackedHead(
            template,
            inputs.head_R,
            inputs.head_t,
            inputs.neck,
            inputs.gaze,
            inputs.gaze_valid,
            settings.geometry,
            inputs.code_rows,
        )
        self.targets = _Targets(inputs, template, settings)
        self.faces = torch.as_tensor(template.faces, dtype=torch.long)
        n_head = template.num_head_vertices
        self.laplacian = L.uniform_laplacian(
            template.faces[template.face_material == 0], template.rig.topology.weld, n_head
        )
        frames = inputs.frames[inputs.usable]
        mean_colour = (
            np.median(frames[inputs.masks[inputs.usable]], axis=0) if frames.size else np.full(3, 0.3)
        )
        size = settings.texture_size
        self.texture = torch.nn.Parameter(
            torch.as_tensor(np.log(np.maximum(mean_colour, 1e-3)), dtype=torch.float32)
            .view(1, 3, 1, 1)
            .repeat(1, 1, size, size)
        )
        self.log_gain = torch.nn.Parameter(torch.zeros(inputs.count, 3))
        self.uv = torch.as_tensor(template.uv, dtype=torch.float32)
        self.rng = np.random.default_rng(settings.seed)
        self.history: list[dict[str, float]] = []
        self.all_frames = torch.arange(inputs.count)

    def _landmark_terms(
        self, stage: str, frames: Tensor, vertices: Tensor, landmarks: Tensor
    ) -> dict[str, Tensor]:
        t, s = self.targets, self.settings
        projected = L.project(landmarks, t.K[frames])
        weights = t.landmark_weights[frames]
        if stage == "identity":
            weights = weights * t.identity_frames[frames, None]
        h, w = self.inputs.height, self.inputs.width
        pixels = L.project(vertices[:, : self.template.num_head_vertices], t.K[frames])
        in_view = (
            _in_view(pixels, vertices[:, : self.template.num_head_vertices, 2], h, w) & t.usable[frames, None]
        )
        return {
            "landmarks": L.landmark_loss(projected / t.px, t.points[frames] / t.px, weights, s.huber_px),
            "inside": L.inside_loss(t.sdf[frames] / t.px, pixels, in_view),
        }

    def _render_terms(self, stage: str, batch: Tensor, vertices: Tensor) -> dict[str, Tensor]:
        t, s = self.targets, self.settings
        contour, photometric = [], []
        texture = torch.exp(self.texture)
        for i, k in enumerate(batch.tolist()):
            verts = vertices[i]
            fragments = render_fragments(verts, self.faces, t.small_K[k], t.small_size)
            points = _outline_points(fragments, self.faces, verts)
            if points.shape[0]:
                pixels = L.project(points[None], t.K[k : k + 1])
                contour.append(
                    L.contour_loss(
                        t.sdf[k : k + 1] / t.px,
                        pixels / t.px,
                        torch.ones(1, points.shape[0]),
                        s.huber_px,
                        one_sided=s.contour_one_sided,
                    )
                )
            if stage != "rigid":
                uv = interpolate(self.uv, self.faces, fragments)
                grid = uv[None] * 2 - 1
                rendered = F.grid_sample(
                    texture, grid, mode="bilinear", padding_mode="border", align_corners=False
                )[0].permute(1, 2, 0)
                rendered = rendered * torch.exp(self.log_gain[k])
                tri = fragments.triangle_id
                weight = (tri >= 0) & t.small_masks[k] & t.skin_faces[tri.clamp(min=0)]
                photometric.append(
                    L.photometric_loss(
                        rendered[None], t.small_frames[k : k + 1], weight[None].to(torch.float32)
                    )
                )
        terms = {"contour": torch.stack(contour).mean() if contour else vertices.new_zeros(())}
        if photometric:
            terms["photometric"] = torch.stack(photometric).mean()
        return terms

    def _regularizers(self, stage: str) -> dict[str, Tensor]:
        m, t = self.model, self.targets
        terms = {
            "pose_prior": (
                t.pose_prior
                * (
                    (torch.rad2deg(m.rotation_deltas) ** 2).sum(-1)
                    + ((m.translation_deltas * 1000) ** 2).sum(-1)
                )
            ).mean(),
        }
        if len(t.gaps):
            poses = torch.cat([torch.rad2deg(m.rotation_deltas), m.translation_deltas * 1000], 1)
            terms["pose_temporal"] = L.temporal_loss(poses, t.gaps)
        if stage in ("identity", "expression"):
            ident = m.geometry.identity_offsets()[None] * 1000
            terms["laplacian_identity"] = L.laplacian_loss(self.laplacian, ident)
            terms["identity_prior"] = (ident**2).sum(-1).mean()
        if stage == "expression":
            codes = m.codes * (~t.code_static)[:, None]
            terms["code"] = (codes**2).sum(-1).mean()
            if len(t.gaps) and t.codes_in_time:
                terms["code_temporal"] = L.temporal_loss(codes, t.gaps)
        return terms

    def _expression_terms(self, batch: Tensor) -> dict[str, Tensor]:
        """Laplacian of the batch's expression offsets and their magnitude beyond the free radius."""
        m, s = self.model, self.settings
        maps = m.geometry.expression_maps(
            m.codes[m.code_index[batch]] * (~self.targets.static[batch])[:, None]
        )
        offsets = m.geometry.at_vertices(maps) * 1000
        excess = torch.relu(offsets.norm(dim=-1) - s.expression_free_mm)
        return {
            "laplacian_expression": L.laplacian_loss(self.laplacian, offsets),
            "expression_prior": (excess**2).mean(),
        }

    def _optimizer(self, stage: str) -> torch.optim.Optimizer:
        m, s = self.model, self.settings
        groups = [{"params": [m.rotation_deltas, m.translation_deltas], "lr": s.lr_pose}]
        if stage in ("identity", "expression"):
            ident_lr = s.lr_identity if stage == "identity" else s.lr_identity * 0.3
            groups += [
                {"params": [m.geometry.identity_map, m.eye_offsets], "lr": ident_lr},
                {"params": [self.texture, self.log_gain], "lr": s.lr_texture},
            ]
        if stage == "expression":
            groups += [
                {"params": list(m.geometry.decoder.parameters()), "lr": s.lr_decoder},
                {"params": [m.codes], "lr": s.lr_codes},
            ]
        return torch.optim.Adam(groups)

    def _weights(self) -> dict[str, float]:
        s = self.settings
        return {
            "landmarks": s.w_landmarks,
            "inside": s.w_inside,
            "contour": s.w_contour,
            "photometric": s.w_photometric,
            "laplacian_identity": s.w_laplacian_identity,
            "laplacian_expression": s.w_laplacian_expression,
            "identity_prior": s.w_identity_prior,
            "expression_prior": s.w_expression_prior,
            "code": s.w_code,
            "code_temporal": s.w_code_temporal,
            "pose_prior": 1.0,
            "pose_temporal": s.w_pose_temporal,
        }

    def _batch(self, stage: str) -> Tensor:
        pool = np.flatnonzero(
            (self.targets.identity_frames if stage == "identity" else self.targets.usable).numpy()
        )
        size = min(self.settings.batch_frames, pool.size)
        return torch.as_tensor(np.sort(self.rng.choice(pool, size=size, replace=False)))

    def _renders(self, stage: str) -> bool:
        """Whether any rendered term has weight in ``stage`` (rasterizing is most of a step)."""
        s = self.settings
        return s.w_contour > 0 or (stage != "rigid" and s.w_photometric > 0)

    def run_stage(self, stage: str) -> None:
        iterations = self.settings.iterations.get(stage, 0)
        optimizer = self._optimizer(stage)
        weights = self._weights()
        with_expression = stage == "expression"
        for step in tqdm(range(iterations), desc=f"mesh_track {stage}", mininterval=5.0, leave=False):
            optimizer.zero_grad(set_to_none=True)
            vertices, landmarks = self.model.camera_frame(self.all_frames, with_expression)
            terms = self._landmark_terms(stage, self.all_frames, vertices, landmarks)
            batch = self._batch(stage)
            if self._renders(stage):
                terms.update(self._render_terms(stage, batch, vertices[batch]))
            terms.update(self._regularizers(stage))
            if with_expression:
                terms.update(self._expression_terms(batch))
            total = sum(weights[name] * value for name, value in terms.items())
            if not torch.isfinite(total):
                bad = sorted(name for name, value in terms.items() if not torch.isfinite(value))
                raise FloatingPointError(
                    f"mesh_track {stage} step {step}: the loss is not finite (terms {', '.join(bad)})"
                )
            total.backward()
            if with_expression:
                with torch.no_grad():
                    self.model.codes.grad[self.targets.code_static] = 0
            optimizer.step()
            record = {"stage": stage, "step": step, "total": total.item()}
            record.update({name: value.item() for name, value in terms.items()})
            self.history.append(record)
        if iterations:
            last = self.history[-1]
            _LOG.info(
                "stage %s: %d steps, total %.4f, landmarks %.3f, contour %s, photometric %s",
                stage,
                iterations,
                last["total"],
                last["landmarks"],
                f"{last.get('contour', float('nan')):.3f}",
                f"{last.get('photometric', float('nan')):.4f}",
            )

    def result(self) -> TrackingResult:
        m = self.model
        with_expression = "expression" in self.settings.stages
        with torch.no_grad():
            vertices, _ = m.head_frame(self.all_frames, with_expression)
            R, t = m.poses(self.all_frames)
            neutral_codes = torch.zeros(1, m.codes.shape[1])
            offsets = m.geometry(neutral_codes, with_expression=False)[0]
            neutral = m.template_vertices.clone()
            neutral[: m.num_head_vertices] += offsets
            for e in range(2):
                lo = m.num_head_vertices + e * m.eye_vertex_count
                neutral[lo : lo + m.eye_vertex_count] += m.eye_offsets[e]
            texture = torch.exp(self.texture)[0].permute(1, 2, 0)
        codes = (
            m.codes.detach() * (~self.targets.code_static)[:, None]
            if with_expression
            else torch.zeros_like(m.codes)
        )
        return TrackingResult(
            vertices=vertices.numpy().astype(np.float32),
            head_R=R.numpy().astype(np.float64),
            head_t=t.numpy().astype(np.float64),
            codes=codes.numpy().astype(np.float32),
            neutral=neutral.numpy().astype(np.float32),
            texture=texture.numpy().astype(np.float32),
            history=self.history,
            model=m,
        )


def track_mesh(
    inputs: MeshTrackInputs, template: HeadTemplate, settings: MeshTrackSettings | None = None
) -> TrackingResult:
    """Fits the tracked head to the frames in the configured stages; see the module docstring."""
    settings = settings or MeshTrackSettings()
    torch.manual_seed(settings.seed)
    fitter = _Fitter(inputs, template, settings)
    for stage in settings.stages:
        fitter.run_stage(stage)
    return fitter.result()
