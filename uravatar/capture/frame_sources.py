"""Frame sources of a phone capture: a video file or a folder of PNG/JPEG, DNG or EXR/HDR stills.

Every source yields :class:`Frame`s in time order, each with an sRGB uint8 image (what
COLMAP and the sharpness measure see) and a scene-linear float image (what fitting uses):

- ``video``: OpenCV decode (:mod:`uravatar.capture.video`); the decoded 8-bit frame is taken as
  sRGB-encoded (phone SDR video uses the BT.709 transfer, close to sRGB) and decoded to linear
  with colour-science.
- ``frames``: PNG/JPEG sorted by file name, sRGB; JPEG EXIF orientation is applied by the
  decoder. 16-bit PNGs keep their precision in the linear image.
- ``dng``: raw stills demosaiced by LibRaw (rawpy) with gamma 1, no auto-brightening and the
  camera's as-shot white balance, 16 bit: linear already; the sRGB PNG is derived from it.
- ``exr``: EXR/HDR stills, linear already; the sRGB PNG is the clipped sRGB encoding
  (exposure 1).

Sources are read twice: once to measure every frame, once to write the selected ones, so a
long capture never has to sit in memory.
"""

from __future__ import annotations

import copy
import logging
import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from uravatar.capture.video import (
    STAGE,
    VideoInfo,
    VideoSettings,
    decode_video,
    decode_video_frames,
    probe_video,
)
from uravatar.io.color import linear_to_srgb_uint8, srgb_to_linear, srgb_uint8_to_linear, to_uint8
from uravatar.io.errors import StageInputError
from uravatar.io.images import read_linear_image

LOG = logging.getLogger(__name__)

VIDEO = "video"
FRAMES = "frames"
DNG = "dng"
EXR = "exr"
FRAME_SOURCE_KINDS = (VIDEO, FRAMES, DNG, EXR)
FOLDER_SUFFIXES: dict[str, tuple[str, ...]] = {
    FRAMES: (".png", ".jpg", ".jpeg"),
    DNG: (".dng",),
    EXR: (".exr", ".hdr"),
}
UINT8_MAX = 255
UINT16_MAX = 65535
RGB_CHANNELS = 3
# ANYDEPTH keeps 16-bit PNGs; COLOR gives 3 channels and, unlike IMREAD_UNCHANGED, applies
# the EXIF orientation of phone JPEGs.
IMAGE_READ_FLAGS = cv2.IMREAD_ANYDEPTH | cv2.IMREAD_COLOR


@dataclass(frozen=True)
class RawSettings:
    """LibRaw (rawpy) development of DNG stills into linear RGB.

    Fields:
        gamma: (1, 1): no tone curve, the output stays proportional to scene radiance.
        no_auto_bright: True: LibRaw's histogram stretch would change exposure per frame.
        use_camera_wb: True: the camera's as-shot white balance (AsShotNeutral), as the phone
            recorded it, rather than LibRaw's grey-world guess.
        output_bps: 16 bits per sample, so dark linear values keep their precision.
    """

    gamma: tuple[float, float] = (1.0, 1.0)
    no_auto_bright: bool = True
    use_camera_wb: bool = True
    output_bps: int = 16


@dataclass
class Frame:
    """One source frame.

    Fields:
        index: source frame index (decode order / sorted file order), 0-based.
        timestamp_s: seconds from the capture's start; NaN when the source has no times.
        srgb: uint8 [H, W, 3] RGB, sRGB-encoded; None when the frame could not be read.
        linear: float32 [H, W, 3] scene-linear RGB when the source is linear; derived from
            ``srgb`` on demand otherwise (see :meth:`linear_rgb`).
        problem: why the frame could not be read ("" when it could).
        name: file name for folder sources ("" for video).
    """

    index: int
    timestamp_s: float
    srgb: np.ndarray | None
    linear: np.ndarray | None = None
    problem: str = ""
    name: str = ""

    def linear_rgb(self) -> np.ndarray:
        """float32 [H, W, 3] scene-linear RGB (decoded from sRGB with colour-science if needed)."""
        if self.linear is not None:
            return self.linear
        if self.srgb is None:
            raise ValueError(f"frame {self.index} could not be read: {self.problem}")
        return srgb_uint8_to_linear(self.srgb)


@dataclass(frozen=True)
class SourceInfo:
    """Where frames come from and what the container says about them.

    Fields:
        kind: video, frames, dng or exr.
        path: the video file or folder.
        codec: video FourCC; for folders the file format (png/jpeg, dng, exr/hdr).
        fps: frame rate (the video's, or the one given for a folder); None if unknown.
        rotation_deg: clockwise quarter turn applied to make frames upright (video only).
        container_frame_count: the container's count (video) or number of files (folders).
        files: folder sources: the file names in frame order.
        video: the video's metadata (video sources only).
    """

    kind: str
    path: Path
    codec: str
    fps: float | None
    rotation_deg: int
    container_frame_count: int
    files: tuple[str, ...] = ()
    video: VideoInfo | None = None

    def to_record(self) -> dict:
        """JSON-ready summary (file list left out; frames.csv has one row per frame)."""
        record = {
            "kind": self.kind,
            "path": str(self.path),
            "codec": self.codec,
            "fps": self.fps,
            "rotation_deg": self.rotation_deg,
            "container_frame_count": self.container_frame_count,
        }
        if self.video is not None:
            record["backend"] = self.video.backend
            record["coded_width"] = self.video.coded_width
            record["coded_height"] = self.video.coded_height
        return record


class FrameSource(ABC):
    """A capture's frames in time order; see the module docstring for the kinds."""

    info: SourceInfo

    @abstractmethod
    def frames(self) -> Iterator[Frame]:
        """Every frame, in time order."""

    @abstractmethod
    def frames_at(self, indices: Sequence[int]) -> Iterator[Frame]:
        """The frames with the given source indices, in increasing index order."""


class VideoSource(FrameSource):
    """A video file decoded by OpenCV."""

    def __init__(self, path: Path, subject: str, settings: VideoSettings = VideoSettings()) -> None:
        self.subject = subject
        self.settings = settings
        video = probe_video(path, subject)
        self.info = SourceInfo(
            kind=VIDEO,
            path=Path(path),
            codec=video.codec,
            fps=video.fps if video.fps > 0 else None,
            rotation_deg=video.rotation_deg,
            container_frame_count=video.container_frame_count,
            video=video,
        )

    def turned(self, turn_deg: int) -> VideoSource:
        """This video with ``turn_deg`` more clockwise rotation applied at decode (a clip whose
        rotation flag was lost: uravatar.capture.ingest.upright_capture)."""
        assert self.info.video is not None
        rotation = (self.info.rotation_deg + int(turn_deg)) % 360
        source = copy.copy(self)
        source.info = replace(
            self.info, rotation_deg=rotation, video=replace(self.info.video, rotation_deg=rotation)
        )
        return source

    def _frame(self, index: int, timestamp_s: float, rgb: np.ndarray) -> Frame:
        return Frame(index=index, timestamp_s=timestamp_s, srgb=rgb)

    def frames(self) -> Iterator[Frame]:
        assert self.info.video is not None
        for decoded in decode_video(self.info.video, self.subject, self.settings):
            yield self._frame(decoded.index, decoded.timestamp_s, decoded.rgb)

    def frames_at(self, indices: Sequence[int]) -> Iterator[Frame]:
        assert self.info.video is not None
        for decoded in decode_video_frames(self.info.video, self.subject, indices):
            yield self._frame(decoded.index, decoded.timestamp_s, decoded.rgb)


# --------------------------------------------------------------------- folder readers


def _read_srgb_file(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """PNG/JPEG -> (sRGB uint8 [H, W, 3], linear float32 for 16-bit files else None)."""
    data = np.fromfile(str(path), dtype=np.uint8)
    bgr = cv2.imdecode(data, IMAGE_READ_FLAGS)
    if bgr is None:
        raise ValueError("OpenCV cannot decode it")
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    if rgb.dtype == np.uint16:
        encoded = rgb.astype(np.float32) / UINT16_MAX
        return to_uint8(encoded), srgb_to_linear(encoded)
    if rgb.dtype != np.uint8:
        raise ValueError(f"unsupported sample type {rgb.dtype}")
    return rgb, None  # linear derived on demand: most frames are never written


def _read_linear_file(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """EXR/HDR -> (clipped sRGB uint8, linear float32 [H, W, 3])."""
    linear = read_linear_image(path)
    return linear_to_srgb_uint8(linear), linear


def _raw_reader(settings: RawSettings) -> Callable[[Path], tuple[np.ndarray, np.ndarray]]:
    import rawpy  # only DNG sources need LibRaw

    def read(path: Path) -> tuple[np.ndarray, np.ndarray]:
        try:
            with rawpy.imread(str(path)) as raw:
                developed = raw.postprocess(**asdict(settings))
        except (rawpy.LibRawError, OSError) as exc:
            raise ValueError(f"LibRaw cannot develop it ({type(exc).__name__}: {exc})") from exc
        scale = float(2**settings.output_bps - 1)
        linear = np.ascontiguousarray(developed[:, :, :RGB_CHANNELS], dtype=np.float32) / scale
        return linear_to_srgb_uint8(linear), linear

    return read


class ImageFolderSource(FrameSource):
    """A folder of stills of one kind (frames, dng, exr), in sorted file-name order."""

    def __init__(
        self,
        kind: str,
        path: Path,
        subject: str,
        fps: float | None = None,
        raw_settings: RawSettings = RawSettings(),
    ) -> None:
        if kind not in FOLDER_SUFFIXES:
            raise ValueError(f"unknown folder kind {kind!r}; expected one of {sorted(FOLDER_SUFFIXES)}")
        path = Path(path)
        suffixes = FOLDER_SUFFIXES[kind]
        if not path.is_dir():
            raise StageInputError(
                STAGE,
                subject,
                f"{kind} source {path} is not a folder",
                f"point the sheet's path at a folder of {'/'.join(suffixes)} files",
            )
        files = sorted(
            p.name
            for p in path.iterdir()
            if p.is_file() and p.suffix.lower() in suffixes and not p.name.startswith(".")
        )
        if not files:
            raise StageInputError(
                STAGE,
                subject,
                f"folder {path} holds no {'/'.join(suffixes)} files",
                "put the capture's frames there or set the sheet's source to the right kind",
            )
        self.subject = subject
        self.fps = fps if fps and fps > 0 else None
        self._read = {FRAMES: _read_srgb_file, EXR: _read_linear_file}.get(kind) or _raw_reader(raw_settings)
        formats = sorted({Path(f).suffix.lower().lstrip(".") for f in files})
        self.info = SourceInfo(
            kind=kind,
            path=path,
            codec="/".join(formats),
            fps=self.fps,
            rotation_deg=0,
            container_frame_count=len(files),
            files=tuple(files),
        )

    def _timestamp(self, index: int) -> float:
        return index / self.fps if self.fps else math.nan

    def _load(self, index: int) -> Frame:
        name = self.info.files[index]
        try:
            srgb, linear = self._read(self.info.path / name)
        except (ValueError, OSError) as exc:
            LOG.warning("%s: cannot read %s (%s); it is skipped", self.subject, name, exc)
            return Frame(
                index=index, timestamp_s=self._timestamp(index), srgb=None, problem=str(exc), name=name
            )
        return Frame(index=index, timestamp_s=self._timestamp(index), srgb=srgb, linear=linear, name=name)

    def frames(self) -> Iterator[Frame]:
        for index in range(len(self.info.files)):
            yield self._load(index)

    def frames_at(self, indices: Sequence[int]) -> Iterator[Frame]:
        for index in sorted(set(int(i) for i in indices)):
            yield self._load(index)


def folder_kind(path: Path) -> str | None:
    """The folder kind whose suffixes the files of ``path`` carry (first match in
    exr, dng, frames order), or None when it holds none of them."""
    names = [p.suffix.lower() for p in Path(path).iterdir() if p.is_file()]
    for kind in (EXR, DNG, FRAMES):
        if any(s in FOLDER_SUFFIXES[kind] for s in names):
            return kind
    return None


def open_frame_source(
    kind: str,
    path: str | Path,
    subject: str,
    fps: float | None = None,
    video_settings: VideoSettings = VideoSettings(),
    raw_settings: RawSettings = RawSettings(),
) -> FrameSource:
    """A :class:`FrameSource` of ``kind`` (video, frames, dng, exr) reading ``path``.

    Args:
        fps: frame rate of a folder source (timestamps are ``index / fps``); ignored for
            video, which carries its own.
    """
    if kind == VIDEO:
        return VideoSource(Path(path), subject, video_settings)
    if kind in FOLDER_SUFFIXES:
        return ImageFolderSource(kind, Path(path), subject, fps, raw_settings)
    raise ValueError(f"unknown frame source kind {kind!r}; expected one of {FRAME_SOURCE_KINDS}")
