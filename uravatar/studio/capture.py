"""What the studio chain reads: a calibrated, multi-view, multi-light capture bundle.

The layout (docs/studio_capture.md) is the one the synthetic world writes and the one
``import_goliath_studio`` converts Goliath captures into (docs/studio_capture.md):
``capture.json``, ``calibration.json`` (OpenCV world → camera), ``lights.json`` (light positions
in metres, RGB intensities, patterns, each frame's pattern), ``landmarks.npz`` (points
[F, V, 70, 2], confidence [F, V, 70]), ``images/cam{id}/{frame:06d}.exr`` (scene-linear) and
``masks/cam{id}/{frame:06d}.png``; optionally ``views.npz`` (``present [F, V]``: an imported
capture may lack some views of a frame) and per-pattern ``intensities`` in lights.json (Goliath's
light-on durations differ between patterns). Every problem is a ``StageInputError`` naming the subject,
the stage that reads and what to fix.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from uravatar.io.arrays import load_npz
from uravatar.io.errors import StageInputError
from uravatar.io.images import read_exr, read_png

IMAGE_PATTERN = "images/cam{camera}/{frame:06d}.exr"
MASK_PATTERN = "masks/cam{camera}/{frame:06d}.png"


@dataclass(frozen=True)
class LightRig:
    """positions [L, 3] metres (world), intensity [L, 3] radiant intensity (relative units),
    patterns: per pattern the lit light ids; frame_pattern [F] each frame's pattern index
    (pattern 0 lights every light in the synthetic world and in Goliath); pattern_intensity
    [P, L, 3]: each light's intensity in each pattern (0 when unlit)."""

    positions: np.ndarray
    intensity: np.ndarray
    patterns: list[np.ndarray]
    frame_pattern: np.ndarray
    pattern_intensity: np.ndarray

    def frame_intensity(self, frame: int) -> np.ndarray:
        """[L, 3] the intensity of every light in ``frame`` (0 for the unlit ones)."""
        return self.pattern_intensity[int(self.frame_pattern[frame])]

    @property
    def full_on(self) -> np.ndarray:
        """[F] frames whose pattern lights every light."""
        count = len(self.positions)
        return np.array([len(self.patterns[int(p)]) == count for p in self.frame_pattern])


@dataclass(frozen=True)
class StudioBundle:
    """A studio capture: ``root`` folder, camera ids, world → camera R [V, 3, 3], t [V, 3],
    intrinsics K [V, 3, 3], image size, ``frames`` count, exposure (multiplies every light),
    the light rig, landmarks points [F, V, 70, 2] and confidence [F, V, 70] (0 where a view is
    absent), present [F, V] the views that have an image and a mask."""

    root: Path
    camera_ids: list[str]
    R: np.ndarray
    t: np.ndarray
    K: np.ndarray
    width: int
    height: int
    frames: int
    exposure: float
    lights: LightRig
    points: np.ndarray
    confidence: np.ndarray
    present: np.ndarray

    @property
    def views(self) -> int:
        return len(self.camera_ids)

    def image_path(self, frame: int, view: int) -> Path:
        return self.root / IMAGE_PATTERN.format(camera=self.camera_ids[view], frame=frame)

    def mask_path(self, frame: int, view: int) -> Path:
        return self.root / MASK_PATTERN.format(camera=self.camera_ids[view], frame=frame)


def _bundle_error(stage: str, subject: str, problem: str) -> StageInputError:
    return StageInputError(
        stage,
        subject,
        problem,
        "regenerate or re-import the studio capture (delete its capture/ folder and rerun synth_studio or import_goliath_studio)",
    )


def _json(path: Path, stage: str, subject: str) -> dict:
    if not path.is_file():
        raise _bundle_error(stage, subject, f"{path} does not exist")
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise _bundle_error(stage, subject, f"{path} is not readable JSON ({exc})") from exc


def read_lights(path: Path, frames: int, stage: str, subject: str) -> LightRig:
    data = _json(path, stage, subject)
    try:
        lights = sorted(data["lights"], key=lambda light: int(light["id"]))
        positions = np.array([light["position"] for light in lights], np.float64).reshape(-1, 3)
        intensity = np.array(
            [np.broadcast_to(light["intensity"], 3) for light in lights], np.float64
        ).reshape(-1, 3)
        patterns_by_id = {int(p["id"]): p for p in data["patterns"]}
        patterns = [np.asarray(patterns_by_id[k]["lights"], np.int64) for k in range(len(patterns_by_id))]
        pattern_intensity = np.zeros((len(patterns), len(positions), 3))
        for k, lit in enumerate(patterns):
            own = patterns_by_id[k].get("intensities")
            pattern_intensity[k, lit] = (
                intensity[lit]
                if own is None
                else np.broadcast_to(np.asarray(own, np.float64).reshape(len(lit), -1), (len(lit), 3))
            )
        frame_pattern = np.full(frames, -1, np.int64)
        for entry in data["frames"]:
            if 0 <= int(entry["frame"]) < frames:
                frame_pattern[int(entry["frame"])] = int(entry["pattern"])
    except (KeyError, TypeError, ValueError) as exc:
        raise _bundle_error(
            stage, subject, f"{path} lacks a field or has a malformed one ({type(exc).__name__}: {exc})"
        ) from exc
    if (frame_pattern < 0).any() or (frame_pattern >= len(patterns)).any():
        raise _bundle_error(
            stage,
            subject,
            f"{path}: frames {np.flatnonzero((frame_pattern < 0) | (frame_pattern >= len(patterns))).tolist()} have no light pattern",
        )
    if not len(positions) or any(((p < 0) | (p >= len(positions))).any() for p in patterns):
        raise _bundle_error(stage, subject, f"{path}: a pattern names a light that does not exist")
    return LightRig(positions, intensity, patterns, frame_pattern, pattern_intensity)


def _present_views(root: Path, frames: int, views: int, stage: str, subject: str) -> np.ndarray:
    """[frames, views] bool: which views a frame has (views.npz; every one without it)."""
    present = np.ones((frames, views), bool)
    if (root / "views.npz").is_file():
        try:
            present = np.asarray(load_npz(root / "views.npz")["present"], bool)
        except (OSError, ValueError, KeyError) as exc:
            raise _bundle_error(
                stage, subject, f"{root / 'views.npz'} is unreadable or lacks 'present' ({exc})"
            ) from exc
        if present.shape != (frames, views):
            raise _bundle_error(
                stage,
                subject,
                f"{root / 'views.npz'} covers {present.shape} (frames, views), the capture has {(frames, views)}",
            )
    return present


def read_studio_bundle(root: str | Path, subject: str, stage: str) -> StudioBundle:
    """Reads and checks the bundle's tables; images and masks load on demand."""
    root = Path(root)
    meta = _json(root / "capture.json", stage, subject)
    if meta.get("kind") != "studio":
        raise _bundle_error(
            stage,
            subject,
            f"{root / 'capture.json'} describes a {meta.get('kind')!r} capture, not a studio one",
        )
    calibration = _json(root / "calibration.json", stage, subject)
    try:
        cameras = calibration["cameras"]
        ids = [str(c["id"]) for c in cameras]
        R = np.array([c["R"] for c in cameras], np.float64).reshape(-1, 3, 3)
        t = np.array([c["t"] for c in cameras], np.float64).reshape(-1, 3)
        K = np.array([c["K"] for c in cameras], np.float64).reshape(-1, 3, 3)
        sizes = {(int(c["width"]), int(c["height"])) for c in cameras}
        frames = int(meta["frames"])
    except (KeyError, TypeError, ValueError) as exc:
        raise _bundle_error(
            stage, subject, f"{root / 'calibration.json'} lacks a field or has a malformed one ({exc})"
        ) from exc
    if len(ids) < 2:
        raise _bundle_error(
            stage,
            subject,
            f"{root / 'calibration.json'} has {len(ids)} camera(s); a studio capture needs at least 2 calibrated views",
        )
    if len(sizes) != 1:
        raise _bundle_error(
            stage,
            subject,
            f"{root / 'calibration.json'}: the cameras have different image sizes {sorted(sizes)}",
        )
    width, height = sizes.pop()
    lights = read_lights(root / "lights.json", frames, stage, subject)
    marks_path = root / "landmarks.npz"
    if not marks_path.is_file():
        raise _bundle_error(stage, subject, f"{marks_path} does not exist")
    try:
        marks = load_npz(marks_path)
    except (OSError, ValueError) as exc:
        raise _bundle_error(stage, subject, f"{marks_path} is unreadable ({exc})") from exc
    points = np.asarray(marks["points"], np.float32)
    confidence = np.asarray(marks.get("confidence", np.ones(points.shape[:3])), np.float32)
    if points.shape[:2] != (frames, len(ids)):
        raise _bundle_error(
            stage,
            subject,
            f"{marks_path} holds landmarks of {points.shape[:2]} (frames, views), the capture has {(frames, len(ids))}",
        )
    present = _present_views(root, frames, len(ids), stage, subject)
    confidence = np.where(present[..., None], confidence, 0.0).astype(np.float32)
    return StudioBundle(
        root,
        ids,
        R,
        t,
        K,
        width,
        height,
        frames,
        float(meta.get("exposure", 1.0)),
        lights,
        points,
        confidence,
        present,
    )


def read_view(
    bundle: StudioBundle, frame: int, view: int, subject: str, stage: str
) -> tuple[np.ndarray, np.ndarray]:
    """One view's linear image [H, W, 3] float32 and mask [H, W] bool."""
    image_path, mask_path = bundle.image_path(frame, view), bundle.mask_path(frame, view)
    for path in (image_path, mask_path):
        if not path.is_file():
            raise _bundle_error(stage, subject, f"{path} does not exist")
    try:
        image = read_exr(image_path)[..., :3].astype(np.float32)
        mask = read_png(mask_path)
    except Exception as exc:  # noqa: BLE001 - any decoder error is a bad bundle
        raise _bundle_error(
            stage, subject, f"{image_path} or {mask_path} is unreadable ({type(exc).__name__}: {exc})"
        ) from exc
    if image.shape[:2] != (bundle.height, bundle.width) or mask.shape[:2] != (bundle.height, bundle.width):
        raise _bundle_error(
            stage,
            subject,
            f"{image_path} is {image.shape[:2]}, its mask {mask.shape[:2]}; the calibration says {(bundle.height, bundle.width)}",
        )
    if not np.isfinite(image).all():
        raise _bundle_error(stage, subject, f"{image_path} holds NaN or infinite pixels")
    return image, (mask if mask.ndim == 2 else mask[..., 0]) > 127


def read_views(
    bundle: StudioBundle, frames: np.ndarray, subject: str, stage: str
) -> tuple[np.ndarray, np.ndarray]:
    """Images [len(frames), V, H, W, 3] and masks [len(frames), V, H, W] of every view (zeros
    for the absent ones)."""
    images = np.zeros((len(frames), bundle.views, bundle.height, bundle.width, 3), np.float32)
    masks = np.zeros((len(frames), bundle.views, bundle.height, bundle.width), bool)
    for i, f in enumerate(frames):
        for v in np.flatnonzero(bundle.present[int(f)]):
            images[i, v], masks[i, v] = read_view(bundle, int(f), int(v), subject, stage)
    return images, masks
