"""Renders of held-out captures for the relighting evaluation (``uravatar.steps.evaluate``): the
face region of a held-out image, an environment reduced to the avatar's lights, and ours and the
baseline driven and placed by a state (the pipeline's tracking or the truth's)."""

from __future__ import annotations

import numpy as np
import torch

from uravatar.appearance.face_region import template_face_region
from uravatar.avatar.avatar import Avatar
from uravatar.evaluation.flare_baseline import FlareModel, head_faces, mesh_pixels
from uravatar.evaluation.heldout import HeldoutImage, prior_delta_g
from uravatar.evaluation.heldout_tracking import PlacedState
from uravatar.geometry.head_template import HeadTemplate
from uravatar.geometry.prior_layout import prior_uv
from uravatar.personalize.phone_data import face_region_mask
from uravatar.render.lighting import DistantLights, envmap_to_lights


def face_mask(image: HeldoutImage, template: HeadTemplate) -> np.ndarray:
    """The template face-region triangles of the GT mesh at the held-out camera ∩ the GT matte."""
    region = template_face_region(template)
    faces = template.faces[(template.face_material == 0) & region[template.faces].all(1)]
    cam = image.camera
    vertices_cam = image.vertices @ cam.R.numpy().T + cam.t.numpy()
    return face_region_mask(vertices_cam, faces, cam.K.numpy(), cam.height, cam.width) & (image.alpha > 0.5)


def relight_lights(directions: np.ndarray, env: np.ndarray, world_to_body: np.ndarray) -> DistantLights:
    """A world-frame environment map reduced to lights at body-frame ``directions`` [N, 3]."""
    d = np.asarray(directions, np.float64)
    world = envmap_to_lights(env, d @ np.asarray(world_to_body, np.float64))  # rows: Aᵀ d
    return DistantLights(torch.as_tensor(d, dtype=torch.float32), world.intensities.to(torch.float32))


def heldout_tracking_error(
    images: list[HeldoutImage], states: list[PlacedState], template: HeadTemplate
) -> dict[str, float]:
    """Per environment: the median over its images of the median distance (mm) between the
    tracked and the ground-truth face-region vertices in the body frame."""
    n = template.num_head_vertices
    face = template_face_region(template)[:n]
    errors: dict[str, list[float]] = {}
    for im, state in zip(images, states):
        distance = np.linalg.norm(state.vertices_body[:n] - im.vertices[:n], axis=1)[face]
        errors.setdefault(im.environment, []).append(float(np.median(distance) * 1000))
    return {name: float(np.median(values)) for name, values in errors.items()}


def oracle_state(image: HeldoutImage, neutral_head: np.ndarray) -> PlacedState:
    """The oracle's state of a held-out image: the ground-truth mesh's ΔG (against the
    environment's neutral frame), neck and gaze, at the held-out camera."""
    return PlacedState(
        vertices_head=image.vertices_head,
        neutral_head=neutral_head,
        vertices_body=image.vertices,
        neck=image.neck,
        gaze=image.gaze,
        camera=image.camera,
    )


def render_ours(
    avatar: Avatar, images: list[HeldoutImage], states: list[PlacedState], env_lighting: dict
) -> list[np.ndarray]:
    """Each held-out image with the avatar driven by its state (ΔG, neck, gaze) and seen by its
    state's camera: the tracked one (the pipeline) or the truth's (``oracle_state``). The ΔG
    also places the head of an avatar whose guide geometry is tracked."""
    size = avatar.g_mean.shape[0]
    out = []
    for im, state in zip(images, states):
        delta = prior_delta_g(state.vertices_head, state.neutral_head, avatar.template, size)
        z = avatar.expression_code(delta[None])[0]
        frame = avatar.render(
            z,
            torch.as_tensor(state.gaze, dtype=torch.float32),
            torch.as_tensor(state.neck, dtype=torch.float32),
            state.camera,
            env_lighting[im.environment],
            delta_g=delta,
        )
        out.append(frame.image.numpy().astype(np.float64))
    return out


def render_baseline(
    baseline: FlareModel,
    template: HeadTemplate,
    states: list[PlacedState],
    images: list[HeldoutImage],
    lights: dict[str, DistantLights],
) -> list[np.ndarray]:
    """The baseline's mesh (each state's body-frame vertices) at each held-out camera."""
    faces, uv = head_faces(template), prior_uv(template)
    return [
        baseline.render(
            mesh_pixels(
                state.vertices_body[: template.num_head_vertices],
                faces,
                uv,
                im.camera,  # the state's vertices are in the body frame already
                weld=template.rig.weld,
            ),
            lights[im.environment],
        ).astype(np.float64)
        for state, im in zip(states, images)
    ]
