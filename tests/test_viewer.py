"""The browser viewer of 10_export (uravatar.avatar.viewer_data and viewer_page/): its data format,
its shading against the rendering core's, the page in a real headless Chromium against the Python
renderer, and `uravatar view`. The end-to-end run's viewer is tested in tests/test_workflow_e2e.py."""

from __future__ import annotations

import json
import subprocess
import sys
import urllib.request

import numpy as np
import pytest
import torch
from tiny_avatar import frontal_camera, random_lights, tiny_avatar

from browser import BrowserUnavailable, canvas_pixels, start_browser, wait_for
from uravatar.avatar.sequences import DrivingState
from uravatar.avatar.viewer_data import (
    DATA_GLOBAL,
    ViewerSettings,
    frame_fields,
    frame_layout,
    pack_frame,
    unpack_frame,
    viewer_colours,
    write_viewer,
)
from uravatar.io.color import linear_to_srgb
from uravatar.model import render_prior
from uravatar.render.radiance_transfer import shade_gaussians

SIZE = 64


@pytest.fixture(scope="module")
def avatar():
    return tiny_avatar()


def _states(avatar) -> list[DrivingState]:
    generator = torch.Generator().manual_seed(5)
    ahead, straight = avatar.forward_gaze(), torch.zeros(3)
    return [
        DrivingState(avatar.neutral_code(), ahead, straight, "neutral"),
        DrivingState(3.0 * torch.randn(avatar.latent_dim, generator=generator), ahead, straight, "talking"),
        DrivingState(avatar.neutral_code(), ahead, torch.tensor([0.0, 0.3, 0.0]), "neck"),
    ]


def _environments(avatar):
    thumbnail = np.zeros((8, 16, 3), np.uint8)
    return [("fitted", avatar.lights, thumbnail), ("other", random_lights(40, 9), thumbnail)]


def _read_data(folder) -> dict:
    text = (folder / "data" / "avatar.js").read_text()
    head = f"window.{DATA_GLOBAL} = "
    return json.loads(text[len(head) : text.index(";\n")])


def test_frame_blobs_round_trip_and_refuse_a_wrong_shape(avatar):
    camera = frontal_camera(SIZE)
    fields = frame_fields(avatar.decode(avatar.neutral_code(), avatar.forward_gaze(), torch.zeros(3), camera))
    transfer = avatar.model.config.transfer
    layout = frame_layout(transfer.num_color, transfer.num_mono)
    count = len(fields["means"])
    back = unpack_frame(pack_frame(fields, layout), layout, count)
    for name, components, dtype in layout:
        assert back[name].shape == (count, components)
        tolerance = 0.0 if dtype == "float32" else 1e-3 * max(1.0, float(np.abs(fields[name]).max()))
        np.testing.assert_allclose(back[name], fields[name].astype(np.float32), atol=tolerance, rtol=1e-3)
    with pytest.raises(ValueError, match="means"):
        pack_frame({**fields, "means": fields["means"][:, :2]}, layout)


def test_viewer_shading_with_every_light_is_the_rendering_cores(avatar):
    camera = frontal_camera(SIZE)
    g = avatar.decode(avatar.neutral_code(), avatar.forward_gaze(), torch.zeros(3), camera)
    lights = random_lights(40, 9)
    core = shade_gaussians(g.appearance(0), g.means[0], g.mesh_normals[0], camera.center, lights)
    expected = (core.diffuse.clamp_min(0.0) + core.specular).numpy()
    ours = viewer_colours(frame_fields(g), camera.center.numpy(), lights, ViewerSettings(specular_lights=40))
    assert float(np.abs(expected).max()) > 0.05
    np.testing.assert_allclose(ours, expected, rtol=1e-4, atol=1e-5)  # float32 core, float64 ours
    fewer = viewer_colours(frame_fields(g), camera.center.numpy(), lights, ViewerSettings(specular_lights=4))
    assert not np.allclose(fewer, expected)  # the specular set is cut to the brightest lights


def test_written_viewer_has_the_page_the_metadata_and_one_blob_per_frame(avatar, tmp_path):
    states = _states(avatar)
    meta = write_viewer(
        tmp_path, "tiny", avatar, states, frontal_camera(SIZE), _environments(avatar), (0.0, 0.0, 0.0),
        ViewerSettings(frames=2),
    )  # fmt: skip
    assert (tmp_path / "index.html").is_file() and (tmp_path / "viewer.js").is_file()
    data = _read_data(tmp_path)
    assert data["gaussians"] == meta["gaussians"] > 0
    assert [f["label"] for f in data["frames"]] == ["neutral", "neck"]  # spread: first and last
    assert [e["name"] for e in data["environments"]] == ["fitted", "other"]
    assert data["frames"][1]["neck"] == pytest.approx([0.0, 0.3, 0.0])
    per_gaussian = sum(
        c * (4 if d == "float32" else 2) for _, c, d in (tuple(x.values()) for x in data["layout"])
    )
    for record in data["frames"]:
        blob = (tmp_path / record["file"]).read_text()
        encoded = blob.split('"')[1]
        assert len(encoded) * 3 // 4 - encoded.count("=") == per_gaussian * data["gaussians"]


def _psnr_face(shot: np.ndarray, linear: np.ndarray, mask: np.ndarray) -> float:
    reference = linear_to_srgb(np.clip(linear, 0.0, 1.0))
    mse = float(((shot / 255.0 - reference) ** 2)[mask].mean())
    return 10.0 * np.log10(1.0 / max(mse, 1e-12))


def test_the_page_in_chromium_draws_what_the_python_renderer_draws(avatar, tmp_path):
    try:
        driver = start_browser()
    except BrowserUnavailable as why:
        pytest.skip(str(why))
    camera = frontal_camera(SIZE)
    states, environments = _states(avatar), _environments(avatar)
    write_viewer(
        tmp_path, "tiny", avatar, states, camera, environments, (0.0, 0.0, 0.0), ViewerSettings(frames=3)
    )
    try:
        driver.get((tmp_path / "index.html").as_uri() + "?scale=1")
        state = wait_for(
            driver,
            "return window.viewerState && (viewerState.error || viewerState.renders > 0) && viewerState",
        )
        assert state["error"] is None, state["error"]
        for frame, env in ((0, 0), (1, 1), (2, 0)):
            driver.execute_script(
                f"viewer.setFrame({frame}); viewer.setEnvironment({env}); viewer.renderNow();"
            )
            shot = canvas_pixels(driver)
            s = states[frame]
            g = avatar.decode(s.z, s.gaze, s.neck, camera)
            ref = render_prior(g, [camera], [environments[env][1]])
            mask = ref.alpha[0].numpy() > 0.5
            assert mask.sum() > 100, "the tiny head covers the frame"
            psnr = _psnr_face(shot, ref.image[0].numpy(), mask)
            print(f"frame {frame} environment {env}: page vs renderer {psnr:.2f} dB")
            assert psnr >= 30.0, f"frame {frame} environment {env}: {psnr:.2f} dB"
        # The talking frame moves the mouth: the lower middle of the face changes from neutral.
        rows, cols = np.nonzero(mask)
        top, height = rows.min(), rows.max() - rows.min()
        left, width = cols.min(), cols.max() - cols.min()
        mouth = (
            slice(top + int(0.6 * height), top + int(0.9 * height)),
            slice(left + width // 4, left + 3 * width // 4),
        )
        driver.execute_script("viewer.setEnvironment(0); viewer.setFrame(0); viewer.renderNow();")
        neutral = canvas_pixels(driver).astype(np.float64)
        driver.execute_script("viewer.setFrame(1); viewer.renderNow();")
        talking = canvas_pixels(driver).astype(np.float64)
        change = float(np.abs(talking - neutral)[mouth].mean())
        print(f"mouth region change, talking against neutral: {change:.2f} levels")
        assert change > 2.0
    finally:
        driver.quit()


def test_uravatar_view_serves_the_viewer_and_names_what_to_run_without_one(tmp_path):
    missing = subprocess.run(
        [sys.executable, "-m", "uravatar.cli", "view", "demo"], cwd=tmp_path, capture_output=True, text=True
    )
    assert missing.returncode == 2 and "uravatar run demo" in missing.stderr
    folder = tmp_path / "results" / "subjects" / "demo" / "10_export" / "viewer"
    folder.mkdir(parents=True)
    (folder / "index.html").write_text("<html>viewer</html>")
    server = subprocess.Popen(
        [sys.executable, "-m", "uravatar.cli", "view", "demo", "--port", "0"],
        cwd=tmp_path, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        line = server.stdout.readline()
        url = line.split(": ", 1)[1].split()[0]
        assert url.startswith("http://127.0.0.1:")
        with urllib.request.urlopen(url, timeout=10) as response:
            assert b"viewer" in response.read()
    finally:
        server.terminate()
        server.wait(timeout=10)
