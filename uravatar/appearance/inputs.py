"""What the appearance stages read: 04_mesh_track's tracking, 00_ingest's linear frames, 01_landmarks'
masks, 05_albedo's arrays, the cached UV atlas. Every problem is a ``StageInputError`` naming
the subject, the stage that reads and the stage to rerun (docs/appearance_stages.md).

Readers only check and load; they choose nothing. Which frames a stage uses (the valid ones)
and how their illumination is tied (``tie_weights``) are small pure functions here too, so the
steps stay wiring.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np

from uravatar.appearance.uv_atlas import UVAtlas, UVAtlasSettings, atlas_key, load_uv_atlas
from uravatar.capture.ingest_frames import FRAMES_CSV, read_ingested_frames
from uravatar.io.arrays import load_npz
from uravatar.io.errors import StageInputError, rerun_fix, upstream_error
from uravatar.io.images import read_exr, read_linear_image, read_png

TRACKING_KEYS = (
    "vertices",
    "head_R",
    "head_t",
    "K",
    "valid",
    "static",
    "faces",
    "uv",
    "face_material",
    "num_head_vertices",
    "weld",
)
LIGHTING_KEYS = ("sh", "shared_sh", "degree", "frame")
GROUND_TRUTH_FOLDER = "ground_truth"  # the synthetic world's hidden answers: no step reads below it


@dataclass(frozen=True)
class Tracking:
    """The 04_mesh_track contract (docs/phone_stages.md), K frames of V vertices, F faces.

    Fields:
        frame: [K] int output index k of each frame (00_ingest numbering).
        vertices: [K, V, 3] float64 tracked vertices, head frame of each frame.
        head_R: [K, 3, 3], head_t: [K, 3] head → camera (x_cam = R x + t, metres).
        K: [K, 3, 3] intrinsics.
        valid: [K] bool, tracked frames.
        static: [K] bool, neutral-segment frames (the head is still in the world).
        faces: [F, 3] int64; uv: [V, 2]; face_material: [F] (0 skin, 1 eye);
        num_head_vertices: vertices before the eyeballs; weld: [V] canonical vertex ids.
    """

    frame: np.ndarray
    vertices: np.ndarray
    head_R: np.ndarray
    head_t: np.ndarray
    K: np.ndarray
    valid: np.ndarray
    static: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    face_material: np.ndarray
    num_head_vertices: int
    weld: np.ndarray

    @property
    def count(self) -> int:
        return int(self.vertices.shape[0])

    def select(self, frames: np.ndarray) -> "Tracking":
        """The tracking of the given output indices (in that order)."""
        where = {int(k): i for i, k in enumerate(self.frame)}
        rows = np.array([where[int(k)] for k in frames], np.int64)
        per_frame = {"frame", "vertices", "head_R", "head_t", "K", "valid", "static"}
        return replace(
            self, **{f.name: getattr(self, f.name)[rows] for f in fields(self) if f.name in per_frame}
        )


def _load(path: Path, stage: str, subject: str, folder: str, keys: tuple[str, ...]) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise upstream_error(stage, subject, f"{path} does not exist", folder)
    try:
        data = load_npz(path)
    except Exception as exc:  # noqa: BLE001  (a corrupt archive raises BadZipFile, ValueError, OSError, EOFError...)
        raise upstream_error(
            stage, subject, f"{path} is unreadable ({type(exc).__name__}: {exc})", folder
        ) from exc
    missing = [k for k in keys if k not in data]
    if missing:
        raise upstream_error(stage, subject, f"{path} lacks {', '.join(missing)}", folder)
    return data


def read_tracking(mesh_track_dir: str | Path, subject: str, stage: str) -> Tracking:
    """Loads and checks ``tracking.npz`` of a 04_mesh_track folder (shapes agree, finite)."""
    path = Path(mesh_track_dir) / "tracking.npz"
    z = _load(path, stage, subject, "04_mesh_track", TRACKING_KEYS)
    vertices = np.asarray(z["vertices"], np.float64)
    if vertices.ndim != 3 or vertices.shape[2] != 3:
        raise upstream_error(
            stage, subject, f"{path}: vertices have shape {vertices.shape}, not [K, V, 3]", "04_mesh_track"
        )
    count, num_vertices = vertices.shape[:2]
    shapes = {
        "head_R": (count, 3, 3),
        "head_t": (count, 3),
        "K": (count, 3, 3),
        "valid": (count,),
        "static": (count,),
        "weld": (num_vertices,),
        "uv": (num_vertices, 2),
    }
    for key, shape in shapes.items():
        if z[key].shape != shape:
            raise upstream_error(
                stage, subject, f"{path}: {key} has shape {z[key].shape}, expected {shape}", "04_mesh_track"
            )
    faces = np.asarray(z["faces"], np.int64)
    if (
        faces.ndim != 2
        or faces.shape[1] != 3
        or faces.min() < 0
        or faces.max() >= num_vertices
        or z["face_material"].shape != (faces.shape[0],)
    ):
        raise upstream_error(
            stage,
            subject,
            f"{path}: faces {faces.shape} / face_material {z['face_material'].shape} do not fit {num_vertices} vertices",
            "04_mesh_track",
        )
    valid = np.asarray(z["valid"], bool)
    for key in ("vertices", "head_R", "head_t", "K"):
        if not np.isfinite(z[key][valid]).all():
            raise upstream_error(
                stage, subject, f"{path}: {key} holds NaN or infinite values on valid frames", "04_mesh_track"
            )
    return Tracking(
        frame=np.arange(count),
        vertices=vertices,
        head_R=np.asarray(z["head_R"], np.float64),
        head_t=np.asarray(z["head_t"], np.float64),
        K=np.asarray(z["K"], np.float64),
        valid=valid,
        static=np.asarray(z["static"], bool),
        faces=faces,
        uv=np.asarray(z["uv"], np.float64),
        face_material=np.asarray(z["face_material"], np.int64),
        num_head_vertices=int(z["num_head_vertices"]),
        weld=np.asarray(z["weld"], np.int64),
    )


def check_template(tracking: Tracking, template, subject: str, stage: str) -> None:
    """The tracking must use the template the stage was given (the preset's sizes)."""
    if tracking.vertices.shape[1] != template.vertices.shape[0] or not np.array_equal(
        tracking.faces, np.asarray(template.faces, np.int64)
    ):
        raise StageInputError(
            stage,
            subject,
            f"04_mesh_track tracked a mesh of {tracking.vertices.shape[1]} vertices / {len(tracking.faces)} faces, "
            f"but the template of this run has {template.vertices.shape[0]} / {len(template.faces)}",
            "pass the template sizes mesh_track ran with (the scale preset's template_columns, template_rows, eye_segments), or rerun mesh_track",
        )


def check_ingest_frames(ingest_dir: str | Path, tracking: Tracking, subject: str, stage: str) -> None:
    """00_ingest's ``frames.csv`` must list as many selected frames as 04_mesh_track tracked."""
    ingested = read_ingested_frames(ingest_dir, subject, stage)
    if ingested is None:
        raise upstream_error(stage, subject, f"{Path(ingest_dir) / FRAMES_CSV} does not exist", "00_ingest")
    selected = ingested.count
    if selected != tracking.count:
        raise StageInputError(
            stage,
            subject,
            f"00_ingest selected {selected} frames but 04_mesh_track has {tracking.count}",
            rerun_fix(subject, "04_mesh_track"),
        )


def usable_frames(tracking: Tracking, min_frames: int, subject: str, stage: str) -> np.ndarray:
    """[K'] output indices of the valid (tracked) frames; fewer than ``min_frames`` is an error."""
    frames = tracking.frame[tracking.valid]
    if frames.size < min_frames:
        raise StageInputError(
            stage,
            subject,
            f"only {frames.size} of {tracking.count} frames are tracked (need {min_frames})",
            "capture a longer scan with the face visible, or lower ingest/min_frames in config.yaml",
        )
    return frames


def read_masks(
    landmarks_dir: str | Path,
    frames: np.ndarray,
    subject: str,
    stage: str,
    shape: tuple[int, int] | None = None,
) -> np.ndarray:
    """[K, H, W] float32 0/1 person masks ``masks/{k:05d}.png`` of the given output indices."""
    out = []
    for k in frames:
        path = Path(landmarks_dir) / "masks" / f"{int(k):05d}.png"
        if not path.is_file():
            raise upstream_error(stage, subject, f"{path} does not exist", "01_landmarks")
        try:
            mask = read_png(path)
        except (OSError, ValueError) as exc:
            raise upstream_error(stage, subject, f"{path} is unreadable ({exc})", "01_landmarks") from exc
        mask = mask if mask.ndim == 2 else mask[..., 0]
        if shape is not None and mask.shape != tuple(shape):
            raise upstream_error(
                stage,
                subject,
                f"{path} is {mask.shape[1]}x{mask.shape[0]}, the frames are {shape[1]}x{shape[0]}",
                "01_landmarks",
            )
        out.append((mask > 127).astype(np.float32))
    return np.stack(out)


def read_linear_frames(ingest_dir: str | Path, frames: np.ndarray, subject: str, stage: str) -> np.ndarray:
    """[K, H, W, 3] float32 scene-linear frames ``linear/{k:05d}.exr`` of the given output indices."""
    out = []
    for k in frames:
        path = Path(ingest_dir) / "linear" / f"{int(k):05d}.exr"
        if not path.is_file():
            raise upstream_error(stage, subject, f"{path} does not exist", "00_ingest")
        try:
            image = read_exr(path)
        except Exception as exc:  # noqa: BLE001  (OpenEXR raises plain Exceptions on corrupt files)
            raise upstream_error(
                stage, subject, f"{path} is unreadable ({type(exc).__name__}: {exc})", "00_ingest"
            ) from exc
        if image.ndim != 3 or image.shape[2] < 3 or (out and image.shape[:2] != out[0].shape[:2]):
            raise upstream_error(
                stage,
                subject,
                f"{path} has shape {image.shape}, not [H, W, 3] like the other frames",
                "00_ingest",
            )
        out.append(image[..., :3].astype(np.float32))
    stack = np.stack(out)
    if not np.isfinite(stack).all():
        raise upstream_error(stage, subject, "the linear frames hold NaN or infinite values", "00_ingest")
    return stack


def tie_weights(static: np.ndarray, expression_weight: float) -> np.ndarray:
    """[K] SH tie weights of ``estimate_albedo``: ``inf`` on neutral-orbit frames (the head is
    still in the world, so its head-frame light is one shared SH), ``expression_weight`` elsewhere
    (the neck turns the head under the light; a finite pull toward the shared SH)."""
    return np.where(np.asarray(static, bool), np.inf, float(expression_weight))


def read_albedo(
    albedo_dir: str | Path, subject: str, stage: str, with_images: bool = True
) -> dict[str, np.ndarray]:
    """05_albedo's ``lighting.npz`` (``sh``, ``shared_sh``, ``degree``, ``frame``) and, with
    ``with_images``, ``albedo [K, H, W, 3]`` and ``confidence [K, H, W]`` from ``albedo/{k:05d}.exr``."""
    folder = Path(albedo_dir)
    light = _load(folder / "lighting.npz", stage, subject, "05_albedo", LIGHTING_KEYS)
    shared = np.asarray(light["shared_sh"], np.float64)
    degree = int(light["degree"])
    if shared.shape != ((degree + 1) ** 2, 3) or not np.isfinite(shared).all():
        raise upstream_error(
            stage,
            subject,
            f"{folder / 'lighting.npz'}: shared_sh has shape {shared.shape} (degree {degree}) or is not finite",
            "05_albedo",
        )
    out = {
        "sh": np.asarray(light["sh"], np.float64),
        "shared_sh": shared,
        "degree": degree,
        "frame": np.asarray(light["frame"], np.int64),
    }
    if with_images:
        rgba = []
        for k in out["frame"]:
            path = folder / "albedo" / f"{int(k):05d}.exr"
            if not path.is_file():
                raise upstream_error(stage, subject, f"{path} does not exist", "05_albedo")
            try:
                image = read_exr(path)
            except Exception as exc:  # noqa: BLE001
                raise upstream_error(
                    stage, subject, f"{path} is unreadable ({type(exc).__name__}: {exc})", "05_albedo"
                ) from exc
            if image.ndim != 3 or image.shape[2] != 4:
                raise upstream_error(stage, subject, f"{path} has shape {image.shape}, not RGBA", "05_albedo")
            rgba.append(image)
        stack = np.stack(rgba)
        out["albedo"], out["confidence"] = stack[..., :3], stack[..., 3]
    return out


def read_uv_atlas(path: str | Path, template, size: int, subject: str, stage: str) -> UVAtlas:
    """The cached atlas of ``template`` at ``size`` (the uv_atlas rule's file); a missing, corrupt
    or stale file (built from another template or settings) is an error."""
    path = Path(path)
    fix = f"rerun the uv_atlas rule (delete {path} and run snakemake again)"
    if not path.is_file():
        raise StageInputError(stage, subject, f"the UV atlas {path} does not exist", fix)
    try:
        atlas = load_uv_atlas(path)
    except Exception as exc:  # noqa: BLE001  (corrupt archive of any kind)
        raise StageInputError(
            stage, subject, f"the UV atlas {path} is unreadable ({type(exc).__name__}: {exc})", fix
        ) from exc
    expected = atlas_key(
        template.vertices,
        template.faces,
        template.rig.weld,
        template.face_material,
        UVAtlasSettings(size=size),
    )
    if atlas.key != expected:
        raise StageInputError(
            stage,
            subject,
            f"the UV atlas {path} ({atlas.size}² texels) was built for another template or UV size than {size}²",
            fix,
        )
    return atlas


def read_reference_environment(path: str | Path, subject: str, stage: str) -> np.ndarray:
    """[H, 2H, 3] float32 lat-long environment the operator knows the scan was lit by (for the
    synthetic world: the environment file it was rendered with), for comparison previews only.

    A path inside a ``ground_truth/`` folder is refused: pipeline steps never read ground truth.
    """
    path = Path(path)
    if GROUND_TRUTH_FOLDER in path.resolve().parts:
        raise StageInputError(
            stage,
            subject,
            f"{path} lies inside a {GROUND_TRUTH_FOLDER}/ folder, which pipeline steps never read",
            "pass the capture environment itself (the subject sheet's environment column), not the synthetic world's ground truth",
        )
    if not path.is_file():
        raise StageInputError(
            stage,
            subject,
            f"the reference environment {path} does not exist",
            "fix the subject sheet's environment column, or run without a reference",
        )
    try:
        env = read_linear_image(path)
    except Exception as exc:  # noqa: BLE001
        raise StageInputError(
            stage,
            subject,
            f"the reference environment {path} is unreadable ({type(exc).__name__}: {exc})",
            "point the subject sheet's environment column at a lat-long EXR or HDR file",
        ) from exc
    if env.shape[1] != 2 * env.shape[0] or not np.isfinite(env).all():
        raise StageInputError(
            stage,
            subject,
            f"the reference environment {path} is {env.shape[1]}x{env.shape[0]} (or not finite), not a 2:1 lat-long map",
            "supply an equirectangular (lat-long) EXR/HDR",
        )
    return env
