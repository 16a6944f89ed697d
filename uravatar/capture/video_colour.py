"""The colour description a video container records (ISO/IEC 23091-2 code points), and the
capture check that refuses HDR video.

Phones record HDR by default (an iPhone since the 12: HEVC, 10 bits, BT.2020 primaries and the
HLG transfer, Dolby Vision on top). OpenCV's decoder hands out 8-bit BGR through a BT.601/709
conversion and says nothing about the transfer, so an HLG clip arrives as a flat, desaturated
picture that every photometric stage would take for sRGB: the albedo, the lights and the
avatar's colours would be wrong while each stage reported success. The container's ``colr``
box (``nclx`` in MP4, ``nclc`` in QuickTime: 2-byte primaries, transfer and matrix codes) says
what the pixels mean; it is read here without decoding anything.
"""

from __future__ import annotations

import mmap
import struct
from dataclasses import dataclass
from pathlib import Path

from uravatar.capture.capture_check import Check

# ISO/IEC 23091-2 transfer characteristics that are not SDR video gamma.
HDR_TRANSFERS = {16: "PQ (SMPTE ST 2084, HDR10 / Dolby Vision)", 18: "HLG (ARIB STD-B67)"}
_COLOUR_TYPES = (b"nclx", b"nclc")
_BOX_SIZES = (18, 19)  # nclc: 8 + 4 + 6 bytes; nclx adds the full-range flag byte
_MAX_CODE = 255  # code points are small numbers; a match in compressed data rarely is


@dataclass(frozen=True)
class ColourDescription:
    """primaries, transfer and matrix code points (ISO/IEC 23091-2; 1 = BT.709, 9 = BT.2020,
    16 = PQ, 18 = HLG) as the container's ``colr`` box gives them."""

    primaries: int
    transfer: int
    matrix: int

    @property
    def hdr(self) -> str | None:
        """The HDR transfer's name, or None for SDR."""
        return HDR_TRANSFERS.get(self.transfer)


def read_colour_description(path: str | Path) -> ColourDescription | None:
    """The first well-formed ``colr`` box of an MP4 / QuickTime file, or None when there is none
    (other containers, or a file that does not say)."""
    path = Path(path)
    if path.suffix.lower() not in {".mp4", ".mov", ".m4v", ".3gp"} or path.stat().st_size < 8:
        return None
    with path.open("rb") as handle, mmap.mmap(handle.fileno(), 0, access=mmap.ACCESS_READ) as data:
        start = data.find(b"colr")
        while start >= 4:
            size = struct.unpack(">I", data[start - 4 : start])[0]
            kind = data[start + 4 : start + 8]
            if size in _BOX_SIZES and kind in _COLOUR_TYPES:
                primaries, transfer, matrix = struct.unpack(">HHH", data[start + 8 : start + 14])
                if max(primaries, transfer, matrix) <= _MAX_CODE:
                    return ColourDescription(primaries, transfer, matrix)
            start = data.find(b"colr", start + 4)
    return None


def sdr_check(colour: ColourDescription | None) -> Check | None:
    """The ``sdr`` check: failed when the container names an HDR transfer, passed when it names
    another; None when it names none (such a clip is taken as sRGB, as every decoder does)."""
    if colour is None:
        return None
    hdr = colour.hdr
    return Check(
        "sdr",
        float(colour.transfer),
        0.0,
        hdr is None,
        f"the video is HDR ({hdr}): its colours would be read as SDR and come out wrong"
        if hdr
        else f"the video is SDR (transfer code {colour.transfer})",
        "record with HDR off (iPhone: Settings > Camera > Record Video > HDR Video), or convert the "
        "clip to SDR first, e.g. ffmpeg -i IN -vf zscale=t=linear:npl=100,format=gbrpf32le,"
        "zscale=p=bt709,tonemap=hable,zscale=t=bt709:m=bt709:r=tv,format=yuv420p OUT.mp4",
    )
