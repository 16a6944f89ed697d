"""keypoints_2d.zip entries → landmark arrays: the formats read, and the iBUG-68 (+ irises) layout check."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

from uravatar.capture import landmark_layouts as layouts
from uravatar.capture.goliath_phone.assumptions import GOLIATH_PHONE, GoliathPhoneAssumptions

_KEYPOINT_TEXT_SUFFIXES = (".npy", ".txt", ".csv", ".json")


def keypoint_suffixes(assumptions: GoliathPhoneAssumptions = GOLIATH_PHONE) -> tuple[str, ...]:
    """The keypoints_2d.zip entry suffixes parse_keypoints reads."""
    return tuple(assumptions.keypoint_raw_suffixes) + _KEYPOINT_TEXT_SUFFIXES


def parse_keypoints(
    data: bytes, name: str, assumptions: GoliathPhoneAssumptions = GOLIATH_PHONE
) -> np.ndarray:
    """One keypoints_2d.zip entry → float32 [L, 3] (x, y, confidence); rows of (x, y) get
    confidence 1. See GoliathPhoneAssumptions.keypoint_dtype for the formats; an entry with
    another suffix is a ValueError (it is never read as raw floats)."""
    suffix = Path(name).suffix.lower()
    if suffix == ".npy":
        array = np.load(io.BytesIO(data), allow_pickle=False)
    elif suffix in (".txt", ".csv"):
        text = data.decode("utf-8").replace(",", " ")
        array = np.loadtxt(io.StringIO(text), dtype=np.float64, ndmin=2)
    elif suffix == ".json":
        content = json.loads(data.decode("utf-8"))
        if isinstance(content, dict):
            content = next(
                (content[k] for k in ("keypoints", "points", "landmarks") if k in content), content
            )
        array = np.asarray(content, dtype=np.float64)
    elif suffix in assumptions.keypoint_raw_suffixes:
        raw = np.frombuffer(data, dtype=np.dtype(assumptions.keypoint_dtype))
        if raw.size % assumptions.keypoint_stride:
            raise ValueError(f"{name}: {raw.size} values are not (x, y, confidence) triples")
        array = raw.reshape(-1, assumptions.keypoint_stride)
    else:
        raise ValueError(
            f"{name}: suffix {suffix or '(none)'} is not a keypoint format we read ({', '.join(keypoint_suffixes(assumptions))})"
        )
    array = np.asarray(array, dtype=np.float64)
    if array.ndim == 1:
        array = array.reshape(-1, assumptions.keypoint_stride)
    array = array.reshape(-1, array.shape[-1])
    if array.shape[1] == 2:
        array = np.concatenate([array, np.ones((array.shape[0], 1))], axis=1)
    if array.shape[1] < 3:
        raise ValueError(f"{name}: keypoint rows have {array.shape[1]} values, expected (x, y, confidence)")
    return array[:, :3].astype(np.float32)


def check_ibug70_layout(
    points: np.ndarray, confidence: np.ndarray, assumptions: GoliathPhoneAssumptions = GOLIATH_PHONE
) -> dict:
    """Does a 70-point file look like iBUG-68 followed by the subject's left and right iris
    centres (uravatar-70)? Checked on the frames where all 70 points are valid (a face):

    - `eyes_above_mouth`: all eye points 36-47 lie above (towards the brows of) all mouth
      points 48-67, along the eyes-centre → mouth-centre axis, which points down the image;
    - `nose_below_eye_line`: the nose tip 30 lies between the eye line and the mouth centre;
    - `jaw_sides`: jaw ends 0 and 16 lie on opposite sides of the nose tip across the face,
      0 on the side of eye 36-41 and 16 on that of eye 42-47 (either way round: a mirrored
      frame keeps the layout);
    - `irises_in_eyes`: point 68 inside the corner box of eye 42-47 and 69 inside that of
      eye 36-41, each box widened by keypoint_eye_box_margin eye widths.

    Args: points [N, 70, 2] pixels, confidence [N, 70] (0 = not valid).
    Returns {passed, frames_checked, pass_rates {check: share of frames}, failed [checks],
    irises_swapped (68/69 each inside the other eye's box on most frames)}.
    """
    xy = np.asarray(points, np.float64)
    face = (np.asarray(confidence) > 0).all(axis=1) & np.isfinite(xy).all(axis=(1, 2))
    xy = xy[face]
    out = {
        "passed": False,
        "frames_checked": int(face.sum()),
        "pass_rates": {},
        "failed": [],
        "irises_swapped": False,
    }
    if not len(xy):
        out["failed"] = ["no frame has all 70 points valid"]
        return out
    right_eye, left_eye = xy[:, list(layouts.RIGHT_EYE)], xy[:, list(layouts.LEFT_EYE)]
    eyes = xy[:, list(layouts.RIGHT_EYE) + list(layouts.LEFT_EYE)]
    mouth = xy[:, list(layouts.MOUTH_OUTER) + list(layouts.MOUTH_INNER)]
    eye_r, eye_l = right_eye.mean(1), left_eye.mean(1)
    eye_c, mouth_c, nose = (eye_r + eye_l) / 2, mouth.mean(1), xy[:, layouts.NOSE_TIP]
    down = mouth_c - eye_c
    down_len = np.linalg.norm(down, axis=1)
    down = down / np.maximum(down_len, 1e-9)[:, None]
    across = np.stack([down[:, 1], -down[:, 0]], axis=1)

    def along(p: np.ndarray, axis: np.ndarray) -> np.ndarray:
        return ((p - eye_c[:, None]) * axis[:, None]).sum(-1) if p.ndim == 3 else ((p - eye_c) * axis).sum(-1)

    def side(p: np.ndarray) -> np.ndarray:
        return along(p, across) - along(nose, across)

    checks = {
        "eyes_above_mouth": (down_len > 0)
        & (down[:, 1] > 0)
        & (along(eyes, down).max(1) < along(mouth, down).min(1)),
        "nose_below_eye_line": (along(nose, down) > 0) & (along(nose, down) < along(mouth_c, down)),
        "jaw_sides": (side(xy[:, 0]) * side(xy[:, 16]) < 0)
        & (side(xy[:, 0]) * side(eye_r) > 0)
        & (side(xy[:, 16]) * side(eye_l) > 0),
    }

    def inside(point: np.ndarray, eye: np.ndarray) -> np.ndarray:
        low, high = eye.min(1), eye.max(1)
        margin = assumptions.keypoint_eye_box_margin * np.linalg.norm(eye[:, 3] - eye[:, 0], axis=1)[:, None]
        return ((point >= low - margin) & (point <= high + margin)).all(axis=1)

    left_iris, right_iris = xy[:, layouts.LEFT_IRIS], xy[:, layouts.RIGHT_IRIS]
    checks["irises_in_eyes"] = inside(left_iris, left_eye) & inside(right_iris, right_eye)
    swapped = inside(left_iris, right_eye) & inside(right_iris, left_eye)
    out["pass_rates"] = {name: float(ok.mean()) for name, ok in checks.items()}
    out["failed"] = [
        name for name, rate in out["pass_rates"].items() if rate < assumptions.keypoint_layout_min_pass
    ]
    out["irises_swapped"] = bool(swapped.mean() >= assumptions.keypoint_layout_min_pass)
    out["passed"] = not out["failed"]
    return out


def keypoints_to_bundle(
    keypoints: np.ndarray, width: int, height: int, assumptions: GoliathPhoneAssumptions = GOLIATH_PHONE
) -> tuple[np.ndarray, np.ndarray, dict]:
    """Keypoints [N, L, 3] → (points [N, L', 2] float32, confidence [N, L'] float32, capture.json
    `landmarks` entry). Known counts are mapped to uravatar-70; others stay raw. A 70-point
    file that fails check_ibug70_layout stays raw too (entry `layout_check` says why)."""
    xy = keypoints[..., :2].astype(np.float32).copy()
    conf = keypoints[..., 2].astype(np.float32)
    observed = np.isfinite(conf) & np.isfinite(xy).all(axis=-1) & (conf > assumptions.keypoint_min_confidence)
    conf = np.where(observed, conf, 0.0).astype(np.float32)
    valid = conf > 0
    coordinates = "pixels"
    if valid.any() and np.nanmax(np.abs(xy[valid])) <= assumptions.keypoints_normalised_max:
        xy[..., 0] *= width
        xy[..., 1] *= height
        coordinates = "normalised"
    count = int(keypoints.shape[1])
    source_layout = dict(assumptions.keypoint_layouts).get(count)
    entry = {
        "file": "landmarks.npz",
        "provided": True,
        "exact": False,
        "source_count": count,
        "coordinates": coordinates,
    }
    if source_layout == layouts.URAVATAR_70:
        entry["layout_check"] = check_ibug70_layout(xy, conf, assumptions)
        if not entry["layout_check"]["passed"]:
            source_layout = None
    if source_layout is None:
        entry.update(layout=assumptions.unknown_layout, count=count, usable=False, source_layout=None)
        return xy, conf, entry
    points, confidence = layouts.to_uravatar70(xy, conf, source_layout)
    entry.update(
        layout=layouts.URAVATAR_70, count=layouts.URAVATAR_POINTS, usable=True, source_layout=source_layout
    )
    return points.astype(np.float32), confidence.astype(np.float32), entry
