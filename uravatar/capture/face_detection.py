"""Thin wrappers of MediaPipe Face Mesh and Selfie Segmentation (mediapipe 0.10.14 "solutions").

Both models ship inside the mediapipe wheel; nothing is downloaded. Face Mesh: Kartynnik et
al., "Real-time Facial Surface Geometry from Monocular Video on Mobile GPUs" (2019), with the
attention-mesh iris refinement (`refine_landmarks=True`, 478 points). Selfie Segmentation: the
MediaPipe "general" (256×256) person segmentation model (`model_selection=0`).

Images in and out are RGB uint8 [H, W, 3]; points are pixels (x right, y down), not
MediaPipe's normalised coordinates.
"""

from __future__ import annotations

import functools
import warnings
from dataclasses import dataclass

import numpy as np

from uravatar.capture.landmark_layouts import MEDIAPIPE_POINTS

# mediapipe 0.10.14 calls a protobuf API that newer protobuf deprecates, warning on every frame
_PROTOBUF_DEPRECATION = "SymbolDatabase.GetPrototype"


def _process(graph, rgb: np.ndarray):
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=_PROTOBUF_DEPRECATION, category=UserWarning)
        return graph.process(rgb)


@dataclass(frozen=True)
class FaceDetectionSettings:
    """MediaPipe settings.

    Fields:
        static_image_mode: True (default) detects the face afresh in every frame; selected
            frames are not consecutive, so tracking between them would not help.
        max_num_faces: 2; a phone scan shows one person, but a passer-by or a face on a
            poster may be in view: with two found, the larger is the subject
            (``FaceMeshDetector.detect``), and the capture check refuses a clip where a second
            face of similar size is in view on many frames.
        refine_landmarks: True adds the 10 iris points (478 in all); uravatar-70 needs the
            iris centres.
        min_detection_confidence: 0.5, MediaPipe's default face-detector threshold.
        min_tracking_confidence: 0.5, MediaPipe's default (unused in static mode).
        segmentation_model: 0 = the general 256×256 selfie model, 1 = landscape 144×256.
        mask_threshold: 0.5; segmentation probabilities above it are foreground.
    """

    static_image_mode: bool = True
    max_num_faces: int = 2
    refine_landmarks: bool = True
    min_detection_confidence: float = 0.5
    min_tracking_confidence: float = 0.5
    segmentation_model: int = 0
    mask_threshold: float = 0.5


@dataclass(frozen=True)
class FaceMeshResult:
    """One detected face: points [478, 2] float32 pixels and depth z [478] float32 (MediaPipe's
    relative depth, in pixels of the image width, smaller = nearer the camera)."""

    points: np.ndarray
    z: np.ndarray


def face_height(face: FaceMeshResult) -> float:
    """The height in pixels of the face mesh's bounding box."""
    return float(np.ptp(face.points[:, 1]))


def as_rgb_uint8(image: np.ndarray) -> np.ndarray:
    """[H, W], [H, W, 1|3|4] uint8 or uint16 → contiguous RGB uint8 [H, W, 3]."""
    image = np.asarray(image)
    if image.dtype == np.uint16:
        image = (image.astype(np.float32) / 257.0 + 0.5).astype(np.uint8)
    if image.dtype != np.uint8:
        raise TypeError(f"expected a uint8 or uint16 image, got {image.dtype}")
    if image.ndim == 2:
        image = image[:, :, None]
    if image.ndim != 3 or image.shape[2] not in (1, 3, 4):
        raise ValueError(f"expected an [H, W] or [H, W, 1|3|4] image, got shape {image.shape}")
    if image.shape[2] == 1:
        image = np.repeat(image, 3, axis=2)
    return np.ascontiguousarray(image[:, :, :3])


class FaceMeshDetector:
    """MediaPipe Face Mesh on single RGB frames. Not thread-safe; reuse one per process
    (see :func:`face_mesh_detector`), creating the graph costs more than a frame."""

    def __init__(self, settings: FaceDetectionSettings = FaceDetectionSettings()) -> None:
        import mediapipe as mp  # heavy; only detection needs it

        self.settings = settings
        self._mesh = mp.solutions.face_mesh.FaceMesh(
            static_image_mode=settings.static_image_mode,
            max_num_faces=settings.max_num_faces,
            refine_landmarks=settings.refine_landmarks,
            min_detection_confidence=settings.min_detection_confidence,
            min_tracking_confidence=settings.min_tracking_confidence,
        )

    def detect(self, image: np.ndarray) -> FaceMeshResult | None:
        """The subject's face in `image` (RGB [H, W, 3]): the tallest one found (MediaPipe's
        own order follows detector confidence, which can favour a sharp face in the background),
        or None when none is found."""
        faces = self.detect_all(image)
        return max(faces, key=face_height) if faces else None

    def detect_all(self, image: np.ndarray) -> list[FaceMeshResult]:
        """Every face MediaPipe finds in `image` (at most ``max_num_faces``), in its order."""
        rgb = as_rgb_uint8(image)
        height, width = rgb.shape[:2]
        faces = _process(self._mesh, rgb).multi_face_landmarks or []
        results = []
        for face in faces:
            marks = face.landmark
            if len(marks) != MEDIAPIPE_POINTS:
                raise RuntimeError(
                    f"MediaPipe returned {len(marks)} face points, expected {MEDIAPIPE_POINTS} "
                    "(refine_landmarks must be on)"
                )
            xyz = np.array([(m.x, m.y, m.z) for m in marks], dtype=np.float64)
            points = np.stack([xyz[:, 0] * width, xyz[:, 1] * height], axis=1).astype(np.float32)
            results.append(FaceMeshResult(points=points, z=(xyz[:, 2] * width).astype(np.float32)))
        return results

    def close(self) -> None:
        self._mesh.close()


class PersonSegmenter:
    """MediaPipe Selfie Segmentation: person-vs-background probability per pixel."""

    def __init__(self, settings: FaceDetectionSettings = FaceDetectionSettings()) -> None:
        import mediapipe as mp

        self.settings = settings
        self._segmentation = mp.solutions.selfie_segmentation.SelfieSegmentation(
            model_selection=settings.segmentation_model
        )

    def probability(self, image: np.ndarray) -> np.ndarray:
        """Foreground probability float32 [H, W] in [0, 1] for RGB `image` [H, W, 3]."""
        rgb = as_rgb_uint8(image)
        mask = _process(self._segmentation, rgb).segmentation_mask
        if mask is None:
            return np.zeros(rgb.shape[:2], np.float32)
        return np.clip(np.asarray(mask, dtype=np.float32), 0.0, 1.0)

    def mask(self, image: np.ndarray) -> np.ndarray:
        """Binary mask uint8 [H, W], 255 where the probability exceeds `mask_threshold`."""
        return np.where(self.probability(image) > self.settings.mask_threshold, 255, 0).astype(np.uint8)

    def close(self) -> None:
        self._segmentation.close()


QUARTER_TURNS = (0, 90, 180, 270)
_ROTATE_CODES = {90: 0, 180: 1, 270: 2}  # cv2.ROTATE_90_CLOCKWISE, ROTATE_180, ROTATE_90_COUNTERCLOCKWISE


class FaceOrientation:
    """Which quarter turn shows the face upright: MediaPipe's BlazeFace detector (short range,
    bundled) scores a face highest when it is upright, while Face Mesh fits an upright mesh
    onto an upside-down face without complaint (its forehead on the mouth). Not thread-safe."""

    def __init__(self, min_confidence: float = 0.2) -> None:
        import mediapipe as mp

        self._detector = mp.solutions.face_detection.FaceDetection(
            model_selection=0, min_detection_confidence=min_confidence
        )

    def scores(self, image: np.ndarray) -> dict[int, float]:
        """{clockwise turn in degrees: the best face score of ``image`` (RGB) turned so}; 0 where none."""
        import cv2

        rgb = as_rgb_uint8(image)
        found = {}
        for turn in QUARTER_TURNS:
            turned = rgb if turn == 0 else np.ascontiguousarray(cv2.rotate(rgb, _ROTATE_CODES[turn]))
            detections = _process(self._detector, turned).detections or []
            found[turn] = max((float(d.score[0]) for d in detections), default=0.0)
        return found


@functools.lru_cache(maxsize=1)
def face_orientation() -> FaceOrientation:
    """A process-wide FaceOrientation."""
    return FaceOrientation()


@functools.lru_cache(maxsize=2)
def face_mesh_detector(settings: FaceDetectionSettings = FaceDetectionSettings()) -> FaceMeshDetector:
    """A process-wide FaceMeshDetector per settings (graphs are slow to build)."""
    return FaceMeshDetector(settings)


@functools.lru_cache(maxsize=2)
def person_segmenter(settings: FaceDetectionSettings = FaceDetectionSettings()) -> PersonSegmenter:
    """A process-wide PersonSegmenter per settings."""
    return PersonSegmenter(settings)
