"""The avatar bundle: one self-describing, versioned folder that holds everything a personalized
avatar needs to be driven and relit (URAvatar Sec. 3.3, Fig. 1), so it can be moved off the
pipeline's results tree and loaded anywhere with ``load_bundle``.

Layout (format ``uravatar-avatar``, schema version 1; docs/export.md)::

    bundle/
      bundle.json   format, version, subject, the model description, sha256 of every file
      model.pt      the network's state dict (09_finetune's, byte for byte)
      model.json    the model description that rebuilds the network (preset, template sizes)
      t_mean.exr    T_mean [S, S, 3] float32, prior UV layout (the identity's albedo map)
      g_mean.exr    G_mean [S, S, 3] float32, prior UV layout, head frame (metres)
      lights.npz    the fitted distant lights: directions [N, 3], intensities [N, 3] (body frame)

Every array is stored losslessly (float32 EXR, npz) so a loaded bundle decodes exactly what the
exporting process decoded; the hashes let a loader refuse a bundle whose files were changed
after export rather than render something subtly different.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import torch

from uravatar.avatar.avatar import Avatar
from uravatar.io.arrays import load_npz, save_npz
from uravatar.io.atomic import atomic_directory, atomic_write_json
from uravatar.io.errors import StageInputError
from uravatar.io.images import read_exr, write_exr
from uravatar.io.manifest import file_sha256
from uravatar.model.checkpoint import DESCRIPTION_FILE, MODEL_FILE, load_model_description, load_prior
from uravatar.render.lighting import DistantLights

BUNDLE_FORMAT = "uravatar-avatar"
BUNDLE_VERSION = 1
BUNDLE_FILE = "bundle.json"
T_MEAN_FILE = "t_mean.exr"
G_MEAN_FILE = "g_mean.exr"
LIGHTS_FILE = "lights.npz"
PAYLOAD_FILES = (MODEL_FILE, DESCRIPTION_FILE, T_MEAN_FILE, G_MEAN_FILE, LIGHTS_FILE)
LOAD_STAGE = "load_bundle"  # the stage name bundle errors carry when no step is named


class BundleError(StageInputError):
    """A folder that is not a loadable avatar bundle (unknown format or version, missing or
    altered files). A ``StageInputError``, so a step that loads a bundle exits with its one-line
    message."""


def _fix(subject: str) -> str:
    return (
        f"re-export the avatar with this uravatar (rerun export: delete results/subjects/{subject}/10_export)"
    )


def write_bundle(
    out: Path, subject: str, model_dir: Path, t_mean: np.ndarray, g_mean: np.ndarray, lights: DistantLights
) -> Path:
    """Write an avatar bundle folder at ``out``, atomically.

    Args:
        out: the bundle folder to create (replaced if it exists).
        subject: the subject id recorded in bundle.json.
        model_dir: a model folder (model.pt + model.json: 09_finetune, or prior_train's for the
            zero-shot avatar); both files are copied byte for byte, so the bundle's weights hash
            like the stage's.
        t_mean, g_mean: [S, S, 3] identity maps in the prior UV layout (``Avatar.t_mean`` /
            ``Avatar.g_mean``), stored as float32 EXR.
        lights: the fitted distant lights (body frame).

    Returns:
        ``out`` as a Path.
    """
    out, model_dir = Path(out), Path(model_dir)
    description = load_model_description(model_dir)
    with atomic_directory(out) as tmp:
        for name in (MODEL_FILE, DESCRIPTION_FILE):
            shutil.copyfile(model_dir / name, tmp / name)
        write_exr(tmp / T_MEAN_FILE, np.asarray(t_mean, np.float32), half=False)
        write_exr(tmp / G_MEAN_FILE, np.asarray(g_mean, np.float32), half=False)
        save_npz(
            tmp / LIGHTS_FILE,
            directions=np.asarray(lights.directions, np.float32),
            intensities=np.asarray(lights.intensities, np.float32),
        )
        atomic_write_json(
            tmp / BUNDLE_FILE,
            {
                "format": BUNDLE_FORMAT,
                "version": BUNDLE_VERSION,
                "subject": subject,
                "model": description,
                "provenance": {"sha256": {name: file_sha256(tmp / name) for name in PAYLOAD_FILES}},
            },
        )
    return out


def read_bundle_description(path: Path, stage: str = LOAD_STAGE) -> dict:
    """bundle.json of a bundle folder, checked: the right format and a version this code reads,
    every payload file present with the recorded sha256. Anything else is a ``BundleError``."""
    path = Path(path)
    try:
        description = json.loads((path / BUNDLE_FILE).read_text())
    except (OSError, ValueError) as exc:
        raise BundleError(
            stage,
            path.name,
            f"{path} is not an avatar bundle: {BUNDLE_FILE} is missing or unreadable ({exc})",
            "point at the bundle/ folder of an export (results/subjects/<subject>/10_export/bundle)",
        ) from exc
    subject = str(description.get("subject", path.name)) if isinstance(description, dict) else path.name
    if not isinstance(description, dict) or description.get("format") != BUNDLE_FORMAT:
        found = description.get("format") if isinstance(description, dict) else type(description).__name__
        raise BundleError(
            stage,
            subject,
            f"{path / BUNDLE_FILE} has format {found!r}, not {BUNDLE_FORMAT!r}",
            "point at the bundle/ folder of an export (results/subjects/<subject>/10_export/bundle)",
        )
    if description.get("version") != BUNDLE_VERSION:
        raise BundleError(
            stage,
            subject,
            f"{path} is a {BUNDLE_FORMAT} bundle of version {description.get('version')!r}; this uravatar reads version {BUNDLE_VERSION} only",
            _fix(subject),
        )
    recorded = description.get("provenance", {}).get("sha256", {})
    for name in PAYLOAD_FILES:
        if not (path / name).is_file():
            raise BundleError(stage, subject, f"{path} lacks {name}", _fix(subject))
        if recorded.get(name) != file_sha256(path / name):
            raise BundleError(
                stage,
                subject,
                f"{path / name} does not match the sha256 recorded in {BUNDLE_FILE} (changed after export)",
                _fix(subject),
            )
    return description


def load_bundle(path: Path, stage: str = LOAD_STAGE) -> Avatar:
    """The avatar of a bundle folder written by ``write_bundle``, ready to ``render``.

    Refuses (``BundleError``) a folder of another format or schema version, or one whose files
    do not hash as recorded. Decoding and rendering are deterministic: with the same torch thread
    count, two processes that load the same bundle render bit-identical images.
    """
    path = Path(path)
    description = read_bundle_description(path, stage)
    subject = description["subject"]
    model, template, _ = load_prior(path, subject, stage)
    lights = load_npz(path / LIGHTS_FILE)
    return Avatar(
        model,
        template,
        read_exr(path / T_MEAN_FILE)[..., :3],
        read_exr(path / G_MEAN_FILE)[..., :3],
        DistantLights(torch.as_tensor(lights["directions"]), torch.as_tensor(lights["intensities"])),
    )


__all__ = [
    "BUNDLE_FORMAT",
    "BUNDLE_VERSION",
    "BundleError",
    "load_bundle",
    "read_bundle_description",
    "write_bundle",
]
