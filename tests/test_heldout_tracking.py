"""The full-pipeline protocol's tracking of held-out captures (uravatar.evaluation.heldout_tracking)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from conftest import synthesize_environment
from uravatar.appearance.face_region import template_face_region
from uravatar.evaluation.heldout import Rigid
from uravatar.evaluation.heldout_tracking import TrackedHeldout, place_state, track_heldout
from uravatar.geometry.camera import PinholeCamera
from uravatar.geometry.head_template import head_template
from uravatar.headmodel import topology as tpl
from uravatar.io.arrays import load_npz
from uravatar.steps import synth_phone


def _tracked(R: np.ndarray, t: np.ndarray, vertices: np.ndarray) -> TrackedHeldout:
    return TrackedHeldout(
        frames=np.array([7]),
        head_R=R[None],
        head_t=t[None],
        vertices=vertices[None],
        neutral=vertices,
        gaze=np.tile([0.0, 0.0, 1.0], (1, 2, 1)),
        gaze_valid=np.array([[True, False]]),
        figures={},
    )


def test_placed_state_puts_the_pivot_rotated_head_where_the_tracker_put_it():
    rng = np.random.default_rng(3)
    head_R = Rotation.from_rotvec([0.1, -0.25, 0.05]).as_matrix()
    head_t = np.array([0.01, 1.6, -0.02])
    world_to_body = Rigid(Rotation.from_rotvec([0.0, 0.4, 0.0]).as_matrix(), np.array([0.1, -1.5, 0.05]))
    points = rng.normal(scale=0.08, size=(50, 3))
    camera = PinholeCamera(
        K=torch.tensor([[200.0, 0, 64], [0, 200.0, 64], [0, 0, 1]], dtype=torch.float64),
        R=torch.as_tensor(Rotation.from_rotvec([0.05, 3.1, 0.0]).as_matrix()),
        t=torch.tensor([0.0, 0.02, 0.6], dtype=torch.float64),
        width=128,
        height=128,
    )
    state = place_state(
        _tracked(head_R, head_t, points), 7, world_to_body, camera, np.tile([0.0, 0.1, 1.0], (2, 1))
    )

    # the tracked head in the body frame, seen by the held-out camera
    body = world_to_body.apply(points @ head_R.T + head_t)
    np.testing.assert_allclose(state.vertices_body, body, atol=1e-12)
    expected = body @ camera.R.numpy().T + camera.t.numpy()
    # the avatar's neck: N (x − p) + p, seen by the placed camera
    N = Rotation.from_rotvec(state.neck).as_matrix()
    pivot = np.asarray(tpl.NECK_PIVOT)
    avatar = (points - pivot) @ N.T + pivot
    seen = avatar @ state.camera.R.numpy().T + state.camera.t.numpy()
    np.testing.assert_allclose(seen, expected, atol=1e-10)
    # gaze: tracked where valid, the default elsewhere
    np.testing.assert_allclose(state.gaze, [[0.0, 0.0, 1.0], [0.0, 0.1, 1.0]])


@pytest.fixture(scope="module")
def heldout_capture(tmp_path_factory, micro_preset):
    root = tmp_path_factory.mktemp("heldout")
    envs = {
        n: synthesize_environment(root / "envs", n, micro_preset.environment_width)
        for n in ("sky_sun", "indoor_window")
    }
    out = root / "p1"
    synth_phone.main(
        [
            "--subject",
            "p1",
            "--seed",
            "5",
            "--environment",
            f"sky_sun={envs['sky_sun']}",
            "--heldout",
            f"indoor_window={envs['indoor_window']}",
            "--preset-json",
            micro_preset.to_json(),
            "--capture",
            "orbit",
            "--light-transport",
            "rasterized",
            "--path-traced-spp",
            "64",
            "--out",
            str(out),
            "--threads",
            "2",
        ]
    )
    return out


def test_heldout_capture_provides_landmarks_and_masks(heldout_capture, micro_preset):
    held = heldout_capture / "heldout" / "indoor_window"
    meta = json.loads((held / "capture.json").read_text())
    assert meta["landmarks"]["provided"] and meta["masks"]["provided"]
    T, V = micro_preset.heldout_frames, micro_preset.heldout_views
    landmarks = load_npz(held / "landmarks.npz")
    assert landmarks["points"].shape == (T, V, tpl.NUM_LANDMARKS, 2)
    assert load_npz(held / "masks.npz")["masks"].shape == (
        T,
        V,
        micro_preset.studio_height,
        micro_preset.studio_width,
    )


def test_tracking_a_heldout_capture_recovers_its_faces(heldout_capture, micro_preset):
    """Against the ground truth (tests may read it): the tracked face, placed in the world by the
    tracked head pose, lies within a few millimetres of the true one on every held-out frame."""
    template = head_template(
        micro_preset.template_columns, micro_preset.template_rows, micro_preset.eye_segments
    )
    held = heldout_capture / "heldout" / "indoor_window"
    track = track_heldout(held, template, "p1", "evaluate")
    assert track.figures["landmark_source"] == "provided"
    assert track.figures["silhouette_iou_median"] > 0.8
    truth = load_npz(heldout_capture / "ground_truth" / "heldout" / "indoor_window" / "meshes.npz")[
        "vertices"
    ]
    n = template.num_head_vertices
    face = template_face_region(template)[:n]
    for k, frame in enumerate(track.frames):
        world = track.vertices[k][:n] @ track.head_R[k].T + track.head_t[k]
        error_mm = np.linalg.norm(world - truth[frame][:n], axis=1)[face] * 1000
        print(
            f"frame {frame}: face error median {np.median(error_mm):.2f} mm, p90 {np.percentile(error_mm, 90):.2f}"
        )
        assert np.median(error_mm) < 5.0
