"""03_head_pose's report: the figures of the tracked head (sources, intrinsics and their interval,
plausibility of the pose against the camera), the warnings they raise, and ``poses.png``."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial.transform import Rotation

from uravatar.capture.focal_search import focal_interval
from uravatar.capture.head_pose import TrackedHead
from uravatar.capture.head_pose_inputs import HeadPoseInputs
from uravatar.capture.head_pose_settings import SOURCE_COLMAP

if TYPE_CHECKING:  # type names only: gaze imports the head-pose modules
    from uravatar.capture.gaze import GazeAndNeck
    from uravatar.geometry.head_template import HeadTemplate


def _counts(values: np.ndarray) -> dict[str, int]:
    names, counts = np.unique(np.asarray(values, str), return_counts=True)
    return {str(n): int(c) for n, c in zip(names, counts)}


def _frames_section(inputs: HeadPoseInputs, tracked: TrackedHead) -> dict:
    track = tracked.track
    return {
        "count": inputs.count,
        "valid": int(track.valid.sum()),
        "landmarks_valid": int(inputs.valid.sum()),
        "static_head": int(inputs.static.sum()),
        "colmap_registered": len(inputs.colmap),
        "colmap_static_head": int(sum(inputs.static[k] for k in inputs.colmap)),
        "pnp_solved": int(tracked.have.sum()),
        "sources": _counts(track.source),
        "segments": _counts(inputs.segment),
    }


def _intrinsics_section(inputs: HeadPoseInputs, tracked: TrackedHead) -> dict:
    return {
        "source": tracked.intrinsics.source,
        "K": tracked.intrinsics.K.tolist(),
        "dist": np.asarray(tracked.intrinsics.dist).tolist(),
        # over the recorded picture's long side, not the face crop's: the phone's field of view
        "focal_over_long_side": float(tracked.intrinsics.K[0, 0] / inputs.long_side),
        "long_side_px": inputs.long_side,
        "principal_point": list(inputs.principal_point) if inputs.principal_point else None,
        "provided": inputs.provided_intrinsics,
        "focal_search": tracked.intrinsics.search,
        "focal_interval_over_long_side": focal_interval(tracked.intrinsics.search, inputs.long_side),
    }


def stage_report(
    inputs: HeadPoseInputs, tracked: TrackedHead, measured: "GazeAndNeck", template: "HeadTemplate"
) -> dict:
    """report.json content: frames and pose sources, intrinsics, reprojection, PnP vs COLMAP
    consistency, subject landmarks, world cameras, eyeballs, neck and gaze ranges.

    Consistency is given twice: `template_pnp_vs_colmap` (PnP against the average head, fully
    independent of COLMAP) and `subject_pnp_vs_colmap` (against the subject landmarks, which
    COLMAP's cameras helped triangulate), each the smoothed PnP track on the static-head
    frames COLMAP registered."""
    from uravatar.capture.gaze import gaze_convergence
    from uravatar.capture.pose_angles import head_yaw_pitch_roll

    track = tracked.track
    rms = track.rms_px[np.isfinite(track.rms_px)]
    head = np.degrees(head_yaw_pitch_roll(track.R[track.valid])) if track.valid.any() else np.zeros((0, 3))
    subject_shift = np.linalg.norm(tracked.subject.landmarks - template.landmarks, axis=1)
    neck_deg = np.degrees(np.linalg.norm(measured.neck, axis=1))
    return {
        "frames": _frames_section(inputs, tracked),
        "intrinsics": _intrinsics_section(inputs, tracked),
        "reprojection": {
            "median_rms_px": float(np.median(rms)) if len(rms) else None,
            "template_median_rms_px": float(np.nanmedian(tracked.template_track.rms_px))
            if np.isfinite(tracked.template_track.rms_px).any()
            else None,
            "median_inliers": float(np.median(track.inliers[tracked.have])) if tracked.have.any() else None,
        },
        "consistency": tracked.consistency,
        "subject_landmarks": {
            "source": tracked.subject.source,
            "frames": tracked.subject.frames,
            "scale_to_template": tracked.subject.scale,
            "median_offset_from_template_m": float(np.median(subject_shift)),
            "max_offset_from_template_m": float(np.max(subject_shift)),
        },
        "world_cameras": _counts(tracked.world_source),
        "eyeballs": {
            "centres": measured.eye_centres.tolist(),
            "fitted": measured.eye_fitted.tolist(),
            "shift_from_template_m": np.linalg.norm(
                measured.eye_centres - template.eye_centres, axis=1
            ).tolist(),
            "radius_m": float(template.eye_radius),
        },
        "neck": {
            "max_deg": float(neck_deg.max()) if len(neck_deg) else 0.0,
            "median_moving_deg": float(np.median(neck_deg[~inputs.static]))
            if (~inputs.static).any()
            else 0.0,
            "measured_frames": int((~inputs.static).sum()),
        },
        "gaze": {
            "valid_left": int(measured.gaze_valid[:, 0].sum()),
            "valid_right": int(measured.gaze_valid[:, 1].sum()),
            "convergence": gaze_convergence(
                measured.gaze,
                track.raw_R,
                track.raw_t,
                measured.eye_centres,
                measured.gaze_valid & track.valid[:, None],
            ),
        },
        "capture_mode": inputs.capture_mode or None,
        "found_segments": _counts(tracked.found_segments) if tracked.found_segments is not None else None,
        "head_vs_camera_deg": {
            "yaw_median": float(np.median(head[:, 0])) if len(head) else None,
            "pitch_median": float(np.median(head[:, 1])) if len(head) else None,
            "roll_median": float(np.median(head[:, 2])) if len(head) else None,
            "yaw_range": [float(head[:, 0].min()), float(head[:, 0].max())] if len(head) else None,
        },
    }


@dataclass(frozen=True)
class PlausibilityThresholds:
    """Ground-truth-free checks of 03_head_pose's output; crossing one is a warning in the
    report, the log and the manifest (the mesh tracker's gates decide whether the chain stops).

    Fields:
        min_vergence_deg: -4 degrees, median signed vergence of a plain clip: eyes fixing a
            point converge (positive), and cannot diverge by more than a few degrees (the
            divergent fusional amplitude of human eyes is about 2 degrees at distance; the
            rest is measurement noise). Below it the eyeball model or the head pose is off.
        max_gaze_to_camera_deg: 30 degrees, median angle between gaze and the ray to the
            camera: a selfie looks at the screen, a few degrees from the lens.
        max_median_rms_px: 0.03 of the short side: the landmarks' PnP reprojection.
    """

    min_vergence_deg: float = -4.0
    max_gaze_to_camera_deg: float = 30.0
    max_median_rms_px: float = 0.03


def plausibility_warnings(
    report: dict,
    width: int,
    height: int,
    labelled: bool,
    thresholds: PlausibilityThresholds = PlausibilityThresholds(),
) -> list[str]:
    """The thresholds the report's figures cross, each with its likely cause. The gaze checks
    apply to plain clips (a selfie looks near the lens); a labelled capture's gaze segment
    looks around on purpose."""
    out = []
    conv = report["gaze"]["convergence"]
    if (
        not labelled
        and conv["vergence_deg_median"] is not None
        and conv["vergence_deg_median"] < thresholds.min_vergence_deg
    ):
        out.append(
            f"the eyes diverge by {-conv['vergence_deg_median']:.1f} degrees (median signed vergence; at least {thresholds.min_vergence_deg:.0f}): the eyeball centres or the head pose are off (glasses that hide the irises, a poor subject-landmark fit)"
        )
    if (
        not labelled
        and conv["to_camera_deg_median"] is not None
        and conv["to_camera_deg_median"] > thresholds.max_gaze_to_camera_deg
    ):
        out.append(
            f"gaze is {conv['to_camera_deg_median']:.0f} degrees from the lens (median; at most {thresholds.max_gaze_to_camera_deg:.0f}): either the subject looked away or the eyeball model is off"
        )
    rms = report["reprojection"]["median_rms_px"]
    if rms is not None and rms > thresholds.max_median_rms_px * min(width, height):
        out.append(
            f"landmark PnP reprojection {rms:.1f} px median (at most {thresholds.max_median_rms_px * min(width, height):.1f}): the template does not explain the landmarks (a wrong focal length, or the landmarks are poor)"
        )
    return out


def plot_poses(
    path: Path, inputs: HeadPoseInputs, tracked: TrackedHead, measured: "GazeAndNeck", subject: str
) -> None:
    """poses.png: head yaw/pitch/roll relative to a frontal camera, the neck's yaw/pitch/roll
    and both eyes' gaze yaw/pitch, over output frames, static-head frames shaded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from uravatar.capture.pose_angles import gaze_yaw_pitch, head_yaw_pitch_roll, yaw_pitch_roll

    k = np.arange(inputs.count)
    head = np.degrees(head_yaw_pitch_roll(tracked.track.R))
    neck = np.degrees(yaw_pitch_roll(Rotation.from_rotvec(measured.neck).as_matrix()))
    gaze = np.degrees(gaze_yaw_pitch(measured.gaze))
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    series = [
        ("head vs camera (deg)", [(head[:, i], n) for i, n in enumerate(("yaw", "pitch", "roll"))]),
        ("neck (deg)", [(neck[:, i], n) for i, n in enumerate(("yaw", "pitch", "roll"))]),
        (
            "gaze (deg)",
            [
                (gaze[:, 0, 0], "left yaw"),
                (gaze[:, 0, 1], "left pitch"),
                (gaze[:, 1, 0], "right yaw"),
                (gaze[:, 1, 1], "right pitch"),
            ],
        ),
    ]
    for ax, (title, lines) in zip(axes, series):
        for values, name in lines:
            ax.plot(k, values, label=name, lw=1.2)
        for j in np.flatnonzero(inputs.static):
            ax.axvspan(j - 0.5, j + 0.5, color="0.92", lw=0)
        ax.set_ylabel(title)
        ax.legend(loc="upper right", fontsize=7, ncol=4)
        ax.grid(alpha=0.3)
    colmap = [j for j in k if tracked.track.source[j] == SOURCE_COLMAP]
    axes[0].plot(colmap, head[colmap, 0], "k.", ms=3, label="colmap")
    axes[-1].set_xlabel("output frame (grey: static head)")
    fig.suptitle(f"{subject}: head pose, neck and gaze")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
