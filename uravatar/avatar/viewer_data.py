"""The data of the browser viewer (10_export/viewer/, docs/export.md "The viewer"): per-Gaussian
relighting coefficients for a set of driving frames, the environments as distant lights, and the
export camera, as plain JavaScript files a page can load from ``file://`` (browsers refuse
``fetch`` there, but not ``<script src>``).

What the page computes is RGCA's shading (URAvatar Eqs. (2)–(3)) with two documented
approximations:

- diffuse: c_d = max(0, ρ ⊙ (Σ_{i<C} d^c_i L_i + Σ_{C≤i<S} d^m_i L_i)) with the lighting's SH
  L = Σ_k I_k Y(ω_k) over all K lights of the environment, at the transfer's full degree: exact
  but for the coefficients' float16 rounding (cutting the degree from 8 to 4 or 3 cost 10-25 dB:
  docs/export.md);
- specular: c_s = v Σ_k I_k exp(λ (a·ω_k − 1)), a the view reflected about the specular normal,
  over the ``specular_lights`` brightest lights (by default all 512 of an environment, skipping
  lobe weights under e^-20), with the visibility v decoded for the export camera (the renderer
  decodes it for every view).

Geometry (centres, covariances, opacities) is the decoder's output for each frame, so driving
is a choice among precomputed frames, not the network.
"""

from __future__ import annotations

import base64
import json
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from uravatar.avatar.avatar import Avatar
from uravatar.avatar.sequences import DrivingState
from uravatar.geometry.camera import PinholeCamera
from uravatar.io.images import encode_png
from uravatar.model.assembly import PriorGaussians
from uravatar.render.gaussians import covariance_3d
from uravatar.render.lighting import DistantLights, sg_sharpness_from_roughness
from uravatar.render.radiance_transfer import specular_normals
from uravatar.render.sh import recurrence_coefficients, sh_basis, sh_degree_of
from uravatar.render.splatting import SplatSettings

VIEWER_FORMAT = "uravatar-viewer"
VIEWER_VERSION = 1
PAGE_DIR = Path(__file__).with_name("viewer_page")
PAGE_FILES = ("index.html", "viewer.js")
DATA_GLOBAL = "URAVATAR_VIEWER"  # window.URAVATAR_VIEWER: the metadata; .blobs[i]: frame i's base64


@dataclass(frozen=True)
class ViewerSettings:
    """Fields:
    frames: 6 driving frames spread over the export's driving sequence (each 4.8 MB of
        coefficients at 17k Gaussians, 6.4 MB as base64).
    specular_lights: 512. The brightest lights of an environment that the page's specular term
        sums over: all of the fitted lights and of the library environments' block lights. The
        64 brightest matched the renderer to 42.7 dB on a trained avatar but 28.4 dB on the
        end-to-end run's barely trained one, whose wide lobes gather many lights
        (docs/export.md).
    interactive_specular_lights: 64. The specular set while the view, light or frame moves;
        the page redraws with ``specular_lights`` once the scene has been still for 250 ms
        (all 512 lights cost about 3× the frame time of 64 on a 2-core machine in software GL).
    """

    frames: int = 6
    specular_lights: int = 512
    interactive_specular_lights: int = 64


# Per-Gaussian fields of a frame blob, in order: (name, components, dtype). float16 where the
# values are O(1) and an 8-bit display cannot show the rounding; float32 for positions,
# covariances (metres², ~1e-6) and SG sharpness (up to ~1e4).
def frame_layout(color_coefficients: int, mono_coefficients: int) -> list[tuple[str, int, str]]:
    mono = mono_coefficients
    return [
        ("means", 3, "float32"),
        ("covariances", 6, "float32"),
        ("sharpness", 1, "float32"),
        ("opacities", 1, "float16"),
        ("albedo", 3, "float16"),
        ("transfer_color", 3 * color_coefficients, "float16"),
        ("transfer_mono", mono, "float16"),
        ("specular_normals", 3, "float16"),
        ("visibility", 1, "float16"),
    ]


def frame_fields(gaussians: PriorGaussians) -> dict[str, np.ndarray]:
    """The layout's arrays [N, components] of one decoded frame (batch of one)."""
    g = gaussians
    covariance = covariance_3d(g.quats[0].double(), g.scales[0].double())
    upper = torch.stack(
        [covariance[:, 0, 0], covariance[:, 0, 1], covariance[:, 0, 2],
         covariance[:, 1, 1], covariance[:, 1, 2], covariance[:, 2, 2]], dim=1,
    )  # fmt: skip
    appearance = g.appearance(0)
    normals = specular_normals(g.mesh_normals[0], appearance.normal_offset)
    return {
        "means": g.means[0].numpy(),
        "covariances": upper.numpy(),
        "sharpness": sg_sharpness_from_roughness(appearance.roughness.reshape(-1, 1)).numpy(),
        "opacities": g.opacities[0].reshape(-1, 1).numpy(),
        "albedo": appearance.albedo.numpy(),
        "transfer_color": appearance.transfer_color.reshape(len(normals), -1).numpy(),
        "transfer_mono": appearance.transfer_mono.numpy(),
        "specular_normals": normals.numpy(),
        "visibility": appearance.visibility.reshape(-1, 1).numpy(),
    }


def brightest_lights(lights: DistantLights, count: int) -> DistantLights:
    """The ``count`` lights of largest mean intensity (the page's specular set)."""
    intensities = torch.as_tensor(lights.intensities, dtype=torch.float64)
    order = torch.argsort(intensities.mean(-1), descending=True)[:count]
    return DistantLights(torch.as_tensor(lights.directions, dtype=torch.float64)[order], intensities[order])


def viewer_colours(
    fields: dict[str, np.ndarray],
    camera_center: np.ndarray,
    lights: DistantLights,
    settings: ViewerSettings = ViewerSettings(),
) -> np.ndarray:
    """[N, 3] linear colours of one frame as the page computes them (module docstring), in
    float64: the reference the browser test compares the page's image with."""
    f = {name: np.asarray(value, np.float64) for name, value in fields.items()}
    count = len(f["means"])
    color_coefficients = f["transfer_color"].shape[1] // 3
    degree = sh_degree_of(color_coefficients + f["transfer_mono"].shape[1])
    directions = torch.as_tensor(lights.directions, dtype=torch.float64)
    intensities = torch.as_tensor(lights.intensities, dtype=torch.float64)
    light_sh = (sh_basis(directions, degree).T @ intensities).numpy()  # [S, 3]
    colour = np.einsum(
        "nci,ci->ni", f["transfer_color"].reshape(count, color_coefficients, 3), light_sh[:color_coefficients]
    )
    colour += f["transfer_mono"] @ light_sh[color_coefficients:]
    diffuse = np.maximum(f["albedo"] * colour, 0.0)
    top = brightest_lights(lights, settings.specular_lights)
    view = np.asarray(camera_center, np.float64)[None] - f["means"]
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    normals = f["specular_normals"] / np.linalg.norm(f["specular_normals"], axis=1, keepdims=True)
    axes = 2.0 * (view * normals).sum(1, keepdims=True) * normals - view
    lobes = np.exp(f["sharpness"] * (axes @ top.directions.numpy().T - 1.0))
    return diffuse + f["visibility"] * (lobes @ top.intensities.numpy())


def pack_frame(fields: dict[str, np.ndarray], layout: Sequence[tuple[str, int, str]]) -> bytes:
    """The fields as one little-endian blob, field after field (each [N, components] row-major)."""
    parts = []
    for name, components, dtype in layout:
        array = np.asarray(fields[name], dtype=np.dtype(dtype).newbyteorder("<"))
        if array.ndim != 2 or array.shape[1] != components:
            raise ValueError(
                f"viewer field {name} has shape {array.shape}, the layout needs [N, {components}]"
            )
        parts.append(np.ascontiguousarray(array).tobytes())
    return b"".join(parts)


def unpack_frame(blob: bytes, layout: Sequence[tuple[str, int, str]], count: int) -> dict[str, np.ndarray]:
    """Inverse of ``pack_frame`` (what the page does in JavaScript)."""
    out, offset = {}, 0
    for name, components, dtype in layout:
        dt = np.dtype(dtype).newbyteorder("<")
        size = count * components * dt.itemsize
        out[name] = np.frombuffer(blob, dt, count * components, offset).reshape(count, components)
        offset += size
    if offset != len(blob):
        raise ValueError(f"viewer frame blob has {len(blob)} bytes, the layout {offset}")
    return out


def camera_record(camera: PinholeCamera, target: Sequence[float]) -> dict:
    """The export camera: OpenCV intrinsics, world-to-camera R, t (body frame, metres) and the
    point it looks at, which the page orbits."""
    camera = camera.to(dtype=torch.float64)
    return {
        "target": [float(v) for v in target],
        "width": int(camera.width),
        "height": int(camera.height),
        "K": camera.K.tolist(),
        "R": camera.R.tolist(),
        "t": camera.t.tolist(),
    }


def splat_record(settings: SplatSettings) -> dict:
    """The rasterizer's constants the page's splatting repeats."""
    return {
        name: float(getattr(settings, name))
        for name in ("near", "eps2d", "fov_clamp", "alpha_min", "alpha_max")
    }


def _b64(array: np.ndarray, dtype: str = "float32") -> str:
    return base64.b64encode(
        np.ascontiguousarray(array, dtype=np.dtype(dtype).newbyteorder("<")).tobytes()
    ).decode()


def environment_record(name: str, lights: DistantLights, thumbnail: np.ndarray) -> dict:
    """An environment as K distant lights (body frame) with a uint8 sRGB lat-long thumbnail."""
    directions = torch.as_tensor(lights.directions, dtype=torch.float64).numpy()
    intensities = torch.as_tensor(lights.intensities, dtype=torch.float64).numpy()
    return {
        "name": name,
        "count": int(len(directions)),
        "directions": _b64(directions),
        "intensities": _b64(intensities),
        "thumbnail": "data:image/png;base64," + base64.b64encode(encode_png(thumbnail)).decode(),
    }


def sh_recurrence(degree: int) -> list[list[float]]:
    """[[l, m, a, b], ...] of ``uravatar.render.sh``'s Legendre recurrence, so the page evaluates
    the same real SH basis (index l² + l + m) from the same numbers."""
    return [[l, m, a, b] for (l, m), (a, b) in sorted(recurrence_coefficients(degree).items())]


def write_viewer(
    folder: Path,
    subject: str,
    avatar: Avatar,
    states: Sequence[DrivingState],
    camera: PinholeCamera,
    environments: Sequence[tuple[str, DistantLights, np.ndarray]],
    target: Sequence[float],
    settings: ViewerSettings = ViewerSettings(),
) -> dict:
    """The viewer under ``folder``: the page (index.html, viewer.js), data/avatar.js and
    data/frame_NNN.js; returns the metadata.

    ``environments``: (name, lights, thumbnail) with the fitted lights first; ``target``: the
    point the camera looks at.
    """
    data = Path(folder) / "data"
    data.mkdir(parents=True, exist_ok=True)
    for name in PAGE_FILES:
        shutil.copy2(PAGE_DIR / name, Path(folder) / name)
    picks = np.unique(np.linspace(0, len(states) - 1, min(settings.frames, len(states))).round().astype(int))
    transfer = avatar.model.config.transfer
    layout = frame_layout(transfer.num_color, transfer.num_mono)
    frames, count = [], None
    for index, pick in enumerate(picks):
        state = states[int(pick)]
        gaussians = avatar.decode(state.z, state.gaze, state.neck, camera)
        fields = frame_fields(gaussians)
        count = len(fields["means"])
        file = f"frame_{index:03d}.js"
        blob = base64.b64encode(pack_frame(fields, layout)).decode()
        (data / file).write_text(f'{DATA_GLOBAL}.blobs[{index}] = "{blob}";\n')
        frames.append(
            {
                "label": state.label or f"frame {pick}",
                "file": f"data/{file}",
                "z": [float(v) for v in state.z.reshape(-1)],
                "gaze": state.gaze.reshape(2, 3).tolist(),
                "neck": [float(v) for v in state.neck.reshape(-1)],
            }
        )
    meta = {
        "format": VIEWER_FORMAT,
        "version": VIEWER_VERSION,
        "subject": subject,
        "gaussians": int(count or 0),
        "sh_degree": sh_degree_of(transfer.num_color + transfer.num_mono),
        "color_coefficients": int(transfer.num_color),
        "specular_lights": settings.specular_lights,
        "interactive_specular_lights": settings.interactive_specular_lights,
        "layout": [{"name": n, "components": c, "dtype": d} for n, c, d in layout],
        "camera": camera_record(camera, target),
        "splat": splat_record(SplatSettings()),
        "sh_recurrence": sh_recurrence(sh_degree_of(transfer.num_color + transfer.num_mono)),
        "frames": frames,
        "environments": [environment_record(*env) for env in environments],
    }
    (data / "avatar.js").write_text(
        f"window.{DATA_GLOBAL} = {json.dumps(meta)};\nwindow.{DATA_GLOBAL}.blobs = [];\n"
    )
    return meta


__all__ = [
    "PAGE_FILES",
    "write_viewer",
    "DATA_GLOBAL",
    "VIEWER_FORMAT",
    "VIEWER_VERSION",
    "ViewerSettings",
    "brightest_lights",
    "viewer_colours",
    "camera_record",
    "environment_record",
    "frame_fields",
    "frame_layout",
    "pack_frame",
    "sh_recurrence",
    "unpack_frame",
]
