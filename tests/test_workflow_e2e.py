"""One full run of the main job (default config, tiny preset) through Snakemake.

The studio corpus is cut to two subjects (one to train on, one held out), the prior to a few
steps in one process with the preset's 64² Gaussian maps (the shipped 128² / two-worker setting
is planned by tests/test_workflow_config.py and measured end to end in benchmarks/RESULTS.md), the trackers to a quarter of their steps and the synthetic renders to no supersampling,
with one thread per job so that the studio and phone branches run side by side on the suite's
two cores: the run stays a wiring test inside the suite's time; the full corpus and training are
measured by the main job itself (benchmarks/RESULTS.md) and their quality by
tests/test_studio_prior.py.

A real selfie video (../shared/data/real/selfie_turns.mp4: a still camera, a woman turning her
head and making expressions in front of a plain wall) goes in the subject sheet beside the demo
as `source: video`, and the same run takes it through every stage a video subject goes through,
to 10_export and eval_real; its tests assert the ground-truth-free figures against their
thresholds (they skip where the clip is absent)."""

from __future__ import annotations

import json

import pandas as pd
import pytest
import yaml

from conftest import REPO, make_workdir, run_snakemake
from uravatar.io.manifest import read_manifest

pytestmark = pytest.mark.workflow
REAL_SUBJECT = "selfie"
REAL_CLIP = REPO.parent / "shared" / "data" / "real" / "selfie_turns.mp4"


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    studio = "subject_id\tsource\tpath\tseed\tsplit\nstudio_000\tsynthetic\t\t1000\ttrain\nstudio_006\tsynthetic\t\t1006\theldout\n"
    changes = {
        "prior_train": {
            "steps": 6,
            "batch_size": 2,
            "lr": 5e-4,
            "checkpoint_every": 3,
            "lr_final_fraction": 0.05,
            "ssim_weight": 0.2,
            "processes": 1,
            "gpus": 0,
            "gaussian_map_size": None,
        },
        "studio_track": {"iterations_scale": 0.25},
        "mesh_track": {"iterations_scale": 0.25},
        "threads": 1,
        "light_fit": {"iterations": 40, "frames": 4},
        "finetune": {
            "steps": 6,
            "batch_size": 2,
            "lr": 3e-4,
            "checkpoint_every": 3,
            "frames": 4,
            "image_scale": 0.5,
            "ssim_weight": 0.2,
            "freeze": [],
            "vgg_weights": "",
            "texture_lr_scale": 20,
        },
        "baseline_fit": {"iterations": 40, "frames": 4},
        "export": {"environments": ["sky_sun"], "size": 64, "turntable_frames": 4, "sweep_frames": 2},
    }
    presets = yaml.safe_load((REPO / "config" / "config.yaml").read_text())["presets"]
    presets["tiny"]["supersample"] = 1
    changes["presets"] = presets
    subjects = (REPO / "config" / "subjects.tsv").read_text()
    if REAL_CLIP.is_file():  # a real selfie video beside the synthetic demo, as an operator adds one
        subjects = subjects.rstrip("\n") + f"\n{REAL_SUBJECT}\tvideo\t{REAL_CLIP}\t0\tsky_sun\t\n"
    work = make_workdir(tmp_path_factory.mktemp("e2e"), changes, subjects=subjects, studio=studio)
    result = run_snakemake(work, "--cores", "2")
    assert result.returncode == 0, result.stderr[-4000:]
    return work


def test_main_job_writes_every_target_with_manifests(finished_run):
    phone = finished_run / "results" / "synthetic" / "phone" / "demo"
    for name in (
        "capture/video.mp4",
        "capture/capture.json",
        "ground_truth/meshes.npz",
        "heldout/indoor_window/calibration.json",
        "heldout/studio_colored/calibration.json",
        "contact_sheet.png",
    ):
        assert (phone / name).is_file(), name
    manifest = read_manifest(phone / "manifest.json")
    assert manifest["params"]["preset"]["name"] == "tiny" and manifest["figures"]["frames"] == 90
    capture = json.loads((phone / "capture" / "capture.json").read_text())
    assert capture["frame_count"] == 90 and (capture["width"], capture["height"]) == (180, 320)
    studio = sorted((finished_run / "results" / "synthetic" / "studio").iterdir())
    assert [p.name for p in studio] == ["studio_000", "studio_006"]
    for folder in studio:
        assert read_manifest(folder / "manifest.json")["figures"]["views"] == 6
        assert (folder / "contact_sheet.png").is_file()
    ingest = finished_run / "results" / "subjects" / "demo" / "00_ingest"
    capture_ingest = json.loads((ingest / "capture.json").read_text())
    assert 8 <= capture_ingest["selected_count"] <= 60
    assert len(list((ingest / "frames").glob("*.png"))) == capture_ingest["selected_count"]
    landmarks = finished_run / "results" / "subjects" / "demo" / "01_landmarks"
    assert (landmarks / "landmarks.npz").is_file() and (landmarks / "overlay.png").is_file()
    subject = finished_run / "results" / "subjects" / "demo"
    for stage, name in (
        ("02_colmap", "cameras.json"),
        ("03_head_pose", "poses.npz"),
        ("04_mesh_track", "tracking.npz"),
        ("04_mesh_track", "overlay.png"),
    ):
        assert (subject / stage / name).is_file(), f"{stage}/{name}"
    assert read_manifest(subject / "04_mesh_track" / "manifest.json")["figures"]["tracked"] >= 8
    for stage, name in (
        ("05_albedo", "lighting.npz"),
        ("05_albedo", "vertex_albedo.npz"),
        ("05_albedo", "albedo_sheet.png"),
        ("06_uv", "t_mean.exr"),
        ("06_uv", "coverage.png"),
        ("06_uv", "g_mean.exr"),
        ("06_uv", "delta_g.npz"),
        ("07_light_init", "lights_init.npz"),
        ("07_light_init", "lights.exr"),
        ("07_light_init", "comparison.png"),
    ):
        assert (subject / stage / name).is_file(), f"{stage}/{name}"
    assert (finished_run / "results" / "resources" / "uv_atlas_96x72x16_512.npz").is_file()
    tracked = read_manifest(subject / "04_mesh_track" / "manifest.json")["figures"]["tracked"]
    assert read_manifest(subject / "05_albedo")["figures"]["frames"] == tracked
    assert read_manifest(subject / "06_uv")["figures"]["coverage_face"] >= 0.95
    light = read_manifest(subject / "07_light_init")["figures"]
    assert light["lights"] == 512 and light["reference_shown"] is True
    for studio_subject in ("studio_000", "studio_006"):
        for stage, name in (
            ("s01_track", "tracking.npz"),
            ("s01_track", "overlay.png"),
            ("s02_uv", "t_mean.exr"),
            ("s02_uv", "samples.npz"),
        ):
            assert (finished_run / "results" / "studio" / studio_subject / stage / name).is_file(), (
                f"{studio_subject}/{stage}/{name}"
            )
    prior = finished_run / "results" / "prior"
    assert read_manifest(prior / "train" / "manifest.json")["figures"]["steps"] == 6
    assert (prior / "train" / "model.pt").is_file() and (prior / "train" / "loss.png").is_file()
    assert (finished_run / "results" / "cache" / "prior_train" / "checkpoint.pt").is_file()
    assert "| all | prior |" in (prior / "evaluation" / "summary.md").read_text()
    # Quality, not only presence: on the held-out studio subject the identity conditioning must
    # carry the identity. Measured on this run: prior MAE 0.074 / SSIM 0.555 against 0.110 / 0.309
    # with the identity zeroed. (The Lambertian mesh, 0.046, still leads a prior trained this
    # briefly; the main job's prior beats it: benchmarks/RESULTS.md.)
    overall = pd.read_csv(prior / "evaluation" / "summary.csv").query("lighting == 'all'").set_index("method")
    assert overall.loc["prior", "mae"] < 0.85 * overall.loc["prior_no_identity", "mae"], overall
    assert overall.loc["prior", "ssim"] > overall.loc["prior_no_identity", "ssim"] + 0.1, overall
    for name in ("lights.npz", "lights.exr", "comparison.png", "renders.png", "loss.png"):
        assert (subject / "08_light_fit" / name).is_file(), f"08_light_fit/{name}"
    finetune = read_manifest(subject / "09_finetune" / "manifest.json")["figures"]
    assert finetune["steps"] == 6 and finetune["perceptual"].startswith("gradient L1")
    assert (subject / "09_finetune" / "model.pt").is_file() and (
        subject / "09_finetune" / "preview.png"
    ).is_file()
    assert (
        finetune["t_mean_change"] > 0.0 and (subject / "09_finetune" / "t_mean.exr").is_file()
    )  # the personal texture trained
    assert (finished_run / "results" / "cache" / "finetune" / "demo" / "checkpoint.pt").is_file()
    # the default finetune places the guide mesh's head by the driving ΔG, and says so
    assert json.loads((subject / "09_finetune" / "model.json").read_text())["guide_geometry"] == "tracked"
    assert (
        json.loads((subject / "10_export" / "bundle" / "model.json").read_text())["guide_geometry"]
        == "tracked"
    )
    for name in (
        "bundle/bundle.json",
        "avatar.ply",
        "guide_mesh.glb",
        "environment.exr",
        "relit.png",
        "turntable.mp4",
        "driving.mp4",
        "driving.png",
        "viewer/index.html",
        "viewer/data/avatar.js",
    ):
        assert (subject / "10_export" / name).is_file(), f"10_export/{name}"
    assert read_manifest(subject / "10_export" / "manifest.json")["figures"]["ply_max_abs_error"] < 1e-4
    for name in ("albedo.exr", "renders.png", "loss.png"):
        assert (subject / "11_baseline_flare" / name).is_file(), f"11_baseline_flare/{name}"
    table = (subject / "12_eval" / "table.md").read_text()
    for row in (
        "| FLARE-style baseline |",
        "| Ours (zero-shot prior, no finetune) |",
        "| Ours |",
        "| Ours − FLARE-style baseline | MAE |",
        "MAE ratio ours / baseline",
        "| FLARE-style baseline, oracle geometry |",
        "| Ours, oracle geometry |",
        "| Ours − Ours, oracle geometry | MAE |",
    ):
        assert row in table, row
    # the full-pipeline rows come from the pipeline's own tracking of the held-out captures,
    # which must be close to the truth for them to measure relighting
    for name, figures in read_manifest(subject / "12_eval" / "manifest.json")["figures"][
        "heldout_tracking"
    ].items():
        assert figures["landmark_source"] == "provided", name
        assert figures["face_error_mm_median"] < 5.0 and figures["silhouette_iou_median"] > 0.8, (
            name,
            figures,
        )
    differences = pd.read_csv(subject / "12_eval" / "differences.csv")
    assert (
        len(differences) == 15
        and (differences["ci_low"] <= differences["mean_difference"]).all()
        and (differences["mean_difference"] <= differences["ci_high"]).all()
    )
    for rule in (
        "synth_phone",
        "synth_studio",
        "synth_environment",
        "ingest",
        "landmarks",
        "colmap",
        "head_pose",
        "mesh_track",
        "albedo",
        "uv_atlas",
        "uv_unwrap",
        "light_init",
        "studio_track",
        "studio_uv",
        "prior_train",
        "prior_evaluate",
        "light_fit",
        "finetune",
        "export",
        "baseline_fit",
        "evaluate",
        "eval_pooled",
    ):
        assert any((finished_run / "logs" / rule).iterdir()), f"{rule} wrote no log"
    pooled = (finished_run / "results" / "evaluation" / "test" / "table.md").read_text()
    assert "1 synthetic subject (demo)" in pooled and "MAE ratio ours / baseline" in pooled


def test_light_fit_lowers_the_face_l1_and_its_sh_matches_the_environment(finished_run):
    """URAvatar Sec. 3.3.1 through the prior of this run, trained for 6 steps only: the fit lowers
    the face-region L1 below light_init's, and its lights' SH (bands 0-2) still correlates with
    the environment the scan was rendered in (the synthetic world frame is the neutral head
    frame). With this barely trained prior the correlation measured 0.869, so the bound here is
    0.8; the issue's 0.9 is checked on the main job's trained prior by
    benchmarks/light_fit_check.py (0.95 measured, benchmarks/RESULTS.md)."""
    import numpy as np

    from uravatar.appearance.light_init import lights_sh
    from uravatar.io.images import read_exr
    from uravatar.render.lighting import DistantLights, project_envmap_to_sh

    figures = read_manifest(
        finished_run / "results" / "subjects" / "demo" / "08_light_fit" / "manifest.json"
    )["figures"]
    print(f"face-region L1: light_init {figures['l1_initial']:.5f}, light_fit {figures['l1_final']:.5f}")
    assert figures["l1_final"] < figures["l1_initial"]
    lights = np.load(finished_run / "results" / "subjects" / "demo" / "08_light_fit" / "lights.npz")
    truth = project_envmap_to_sh(
        read_exr(
            finished_run / "results" / "synthetic" / "phone" / "demo" / "ground_truth" / "environment.exr"
        )[..., :3].astype(np.float64),
        2,
    )
    fitted = lights_sh(DistantLights(lights["directions"], lights["intensities"]), 2)
    correlation = float(np.corrcoef(fitted.ravel(), np.asarray(truth).ravel())[0, 1])
    print(f"SH correlation of the fitted lights with the environment: {correlation:.3f}")
    assert correlation >= 0.8


def test_rerun_has_nothing_to_do(finished_run):
    result = run_snakemake(finished_run, "-n", "--cores", "2")
    assert result.returncode == 0
    assert "Nothing to be done" in result.stdout + result.stderr


def test_exported_ply_has_the_standard_3dgs_attributes(finished_run):
    """The PLY a 3DGS viewer reads (plyfile, the reference implementation's names, degree 0)."""
    from plyfile import PlyData

    vertex = PlyData.read(str(finished_run / "results" / "subjects" / "demo" / "10_export" / "avatar.ply"))[
        "vertex"
    ]
    names = [p.name for p in vertex.properties]
    assert names == [
        "x",
        "y",
        "z",
        "nx",
        "ny",
        "nz",
        "f_dc_0",
        "f_dc_1",
        "f_dc_2",
        "opacity",
        "scale_0",
        "scale_1",
        "scale_2",
        "rot_0",
        "rot_1",
        "rot_2",
        "rot_3",
    ]
    assert (
        vertex.count
        == read_manifest(finished_run / "results" / "subjects" / "demo" / "10_export" / "manifest.json")[
            "figures"
        ]["gaussians"]
    )


# A lat-long image made in the page and dropped on it as a user drops a file: `fill` paints it.
_DROP_IMAGE = """
const [name, fill] = arguments;
const canvas = document.createElement("canvas"); canvas.width = 64; canvas.height = 32;
const ctx = canvas.getContext("2d"); new Function("ctx", fill)(ctx);
const before = viewerState.environment;
canvas.toBlob((blob) => {
  const data = new DataTransfer(); data.items.add(new File([blob], name, {type: "image/png"}));
  window.dispatchEvent(new DragEvent("drop", {dataTransfer: data, cancelable: true}));
});
"""


def _face_box(mask):
    import numpy as np

    rows, cols = np.nonzero(mask)
    return rows.min(), rows.max(), cols.min(), cols.max()


def test_the_exported_viewer_relights_and_drives_the_avatar_in_chromium(finished_run):
    """10_export/viewer in headless Chromium (SwiftShader WebGL2), through its controls: the image
    is the Python renderer's, a red light reddens the face, turning the light moves the lit side,
    the frame slider moves the lower face, and the frame rate is reported."""
    import base64

    import numpy as np
    import torch

    from browser import BrowserUnavailable, canvas_pixels, start_browser, wait_for
    from uravatar.avatar.bundle import load_bundle
    from uravatar.avatar.viewer_data import DATA_GLOBAL
    from uravatar.geometry.camera import PinholeCamera
    from uravatar.io.color import linear_to_srgb
    from uravatar.model import render_prior
    from uravatar.render.lighting import DistantLights

    export = finished_run / "results" / "subjects" / "demo" / "10_export"
    viewer = export / "viewer"
    assert (viewer / "index.html").is_file() and (viewer / "viewer.js").is_file()
    text = (viewer / "data" / "avatar.js").read_text()
    meta = json.loads(text[len(f"window.{DATA_GLOBAL} = ") : text.index(";\n")])
    try:
        driver = start_browser()
    except BrowserUnavailable as why:
        pytest.skip(str(why))
    scale = 2
    try:
        driver.get((viewer / "index.html").as_uri() + f"?scale={scale}")
        state = wait_for(
            driver,
            "return window.viewerState && (viewerState.error || viewerState.renders > 0) && viewerState",
        )
        assert state["error"] is None, state["error"]
        assert state["gaussians"] == meta["gaussians"]

        # The Python renderer's image of frame 0 from the export camera, under each exported environment.
        avatar = load_bundle(export / "bundle", "test")
        record = meta["camera"]
        camera = PinholeCamera(
            torch.tensor(record["K"]), torch.tensor(record["R"]), torch.tensor(record["t"]),
            record["width"], record["height"],
        ).scaled(scale)  # fmt: skip
        first = meta["frames"][0]
        gaussians = avatar.decode(
            torch.tensor(first["z"]), torch.tensor(first["gaze"]), torch.tensor(first["neck"]), camera
        )

        def exported(field: str) -> torch.Tensor:
            return torch.from_numpy(np.frombuffer(base64.b64decode(field), "<f4").reshape(-1, 3).copy())

        # the fitted lights, then the library environments' exported lights as the page reads them
        environment_lights = [avatar.lights] + [
            DistantLights(exported(e["directions"]), exported(e["intensities"]))
            for e in meta["environments"][1:]
        ]
        select = "const s = document.getElementById('environment'); s.value = arguments[0]; s.dispatchEvent(new Event('change'));"
        mask = None
        for index, lights in enumerate(environment_lights):
            driver.execute_script(select + " viewer.renderNow();", str(index))
            shot = canvas_pixels(driver)
            reference = render_prior(gaussians, [camera], [lights])
            mask = reference.alpha[0].numpy() > 0.5 if mask is None else mask
            srgb = linear_to_srgb(np.clip(reference.image[0].numpy(), 0.0, 1.0))
            psnr = 10 * np.log10(1.0 / float(((shot / 255.0 - srgb) ** 2)[mask].mean()))
            print(
                f"viewer vs renderer, {meta['environments'][index]['name']}: {psnr:.2f} dB on {int(mask.sum())} face pixels"
            )
            assert psnr >= 30.0, f"{meta['environments'][index]['name']}: {psnr:.2f} dB"
        assert mask.sum() > 500
        driver.execute_script(select + " viewer.renderNow();", "0")
        fitted = canvas_pixels(driver).astype(np.float64)
        assert fitted[mask].mean() > 20 and fitted[mask].std() > 5, "the face is drawn"

        # A red-dominant environment, dropped on the page as a file, raises the red channel.
        driver.execute_script(
            _DROP_IMAGE, "red.png", "ctx.fillStyle = 'rgb(255, 40, 40)'; ctx.fillRect(0, 0, 64, 32);"
        )
        wait_for(driver, f"return viewerState.environment === {len(environment_lights)}")
        driver.execute_script("viewer.renderNow();")
        red = canvas_pixels(driver).astype(np.float64)
        redness = lambda image: image[mask][:, 0].mean() / image[mask][:, 1:].mean()  # noqa: E731
        assert redness(red) > 1.5 * redness(fitted), (redness(red), redness(fitted))

        # A light from one side only (the image's left half, azimuth -180..0°: the avatar's right,
        # -x): turning it half round with the slider moves the bright side across the face.
        driver.execute_script(
            _DROP_IMAGE,
            "side.png",
            "ctx.fillStyle = '#000'; ctx.fillRect(0, 0, 64, 32); ctx.fillStyle = '#fff'; ctx.fillRect(0, 0, 32, 32);",
        )
        wait_for(driver, f"return viewerState.environment === {len(environment_lights) + 1}")
        top, bottom, left, right = _face_box(mask)
        middle = (left + right) // 2

        def side_contrast(degrees: int) -> float:
            driver.execute_script(
                "const r = document.getElementById('rotation'); r.value = arguments[0];"
                " r.dispatchEvent(new Event('input')); viewer.renderNow();", str(degrees),
            )  # fmt: skip
            image = canvas_pixels(driver).mean(-1)
            face = np.where(mask, image, np.nan)[top : bottom + 1]
            return float(np.nanmean(face[:, left:middle]) - np.nanmean(face[:, middle : right + 1]))

        before, after = side_contrast(0), side_contrast(180)
        print(f"left - right brightness: {before:+.1f} at 0°, {after:+.1f} at 180°")
        assert before * after < 0 and min(abs(before), abs(after)) > 5

        # The frame slider drives the face: some exported frame moves the lower face. (This run's
        # 6-step prior hardly expresses: its expression frames move the vertices by under 1 µm,
        # so the neck frame is what moves here; tests/test_viewer.py checks that an expression
        # frame moves the mouth on a prior that responds to its code.)
        driver.execute_script(select + " viewer.renderNow();", "0")
        slider = "const f = document.getElementById('frame'); f.value = arguments[0]; f.dispatchEvent(new Event('input')); viewer.renderNow();"
        driver.execute_script(slider, "0")
        neutral = canvas_pixels(driver).astype(np.float64)
        height = bottom - top
        mouth = (
            slice(top + int(0.55 * height), top + int(0.85 * height)),
            slice(left + (right - left) // 4, right - (right - left) // 4),
        )
        changes = {}
        for index, frame in enumerate(meta["frames"][1:], start=1):
            driver.execute_script(slider, str(index))
            changes[frame["label"]] = float(
                np.abs(canvas_pixels(driver).astype(np.float64) - neutral)[mouth].mean()
            )
        print("mouth region change per frame:", {k: round(v, 2) for k, v in changes.items()})
        assert max(changes.values()) > 2.0
        assert driver.execute_script("return document.getElementById('frame-label').textContent").startswith(
            f"{len(meta['frames'])}/"
        )

        state = driver.execute_script("return viewerState")
        overlay = driver.execute_script("return document.getElementById('overlay').textContent")
        print(f"viewer: {state['fps']:.1f} frames/s (render) in headless Chromium, {overlay}")
        assert state["fps"] > 0 and "fps" in overlay and str(meta["gaussians"]) in overlay
    finally:
        driver.quit()


def _planned_jobs(output: str) -> dict[str, int]:
    """Rule -> count from a dry run's 'Job stats' table."""
    lines = output.split("Job stats:")[1].splitlines()[3:]
    jobs = {}
    for line in lines:
        parts = line.split()
        if len(parts) != 2 or not parts[1].isdigit() or parts[0] == "total":
            break
        jobs[parts[0]] = int(parts[1])
    return jobs


@pytest.mark.parametrize(
    ("block", "key", "value", "expected"),
    [
        ("export", "size", 48, {"export", "all"}),
        (
            "light_fit",
            "iterations",
            41,
            {"light_fit", "finetune", "export", "evaluate", "eval_pooled", "all"},
        ),
    ],
)
def test_changing_one_parameter_plans_only_that_stage_and_what_depends_on_it(
    finished_run, block, key, value, expected
):
    path = finished_run / "config" / "config.yaml"
    original = path.read_text()
    config = yaml.safe_load(original)
    config[block][key] = value
    try:
        path.write_text(yaml.safe_dump(config))
        result = run_snakemake(finished_run, "-n", "--cores", "2")
    finally:
        path.write_text(original)
    assert result.returncode == 0, result.stderr[-2000:]
    if REAL_CLIP.is_file() and "finetune" in expected:
        expected = expected | {"eval_real"}  # the real subject's avatar is evaluated too
    assert set(_planned_jobs(result.stdout + result.stderr)) == expected


def test_report_has_the_captioned_figures_and_the_metrics_table(finished_run):
    result = run_snakemake(finished_run, "--report", "report.html")
    assert result.returncode == 0, result.stderr[-2000:]
    html = (finished_run / "report.html").read_text(errors="replace")
    for fragment in (
        "Light fit (08_light_fit",
        "Finetuning (09_finetune",
        "The exported avatar (10_export)",
        "Environment relighting of the phone-captured subject",
        "T_mean (06_uv)",
        "PiCA-style",
        "relit.png",
        "table.csv",
        "results/subjects/demo/10_export/viewer/index.html",
    ):
        assert fragment in html, fragment


@pytest.mark.skipif(not REAL_CLIP.is_file(), reason=f"{REAL_CLIP} is absent")
def test_a_real_clip_reaches_export_and_eval_real_with_its_figures_in_bounds(finished_run):
    """The real selfie video through the DAG the workflow builds for any video subject: the
    capture checks and crop, the still-camera mode (no COLMAP), head poses from the face with the
    neck measured, the gated mesh tracker, the avatar, its export and self-reenactment against
    the baseline. With this run's 6-step prior the reenactment figures are a wiring check, not a
    quality claim (the trained prior's are in benchmarks/RESULTS.md)."""
    subject = finished_run / "results" / "subjects" / REAL_SUBJECT
    capture = json.loads((subject / "00_ingest" / "capture.json").read_text())
    assert capture["assessment"]["passed"] and capture["width"] * capture["height"] <= 180 * 320 * 1.02
    mode = json.loads((subject / "02_colmap" / "capture_mode.json").read_text())
    assert mode["mode"] == "still_camera" and not (subject / "02_colmap" / "model").exists()
    head = json.loads((subject / "03_head_pose" / "report.json").read_text())
    assert (
        abs(head["head_vs_camera_deg"]["yaw_median"]) < 5.0
        and abs(head["head_vs_camera_deg"]["pitch_median"]) < 5.0
    )
    assert head["neck"]["measured_frames"] == head["frames"]["count"] and head["neck"]["max_deg"] > 3.0
    assert (
        head["gaze"]["convergence"]["vergence_deg_median"] > -4.0
        and head["gaze"]["convergence"]["to_camera_deg_median"] < 30.0
    )
    track = json.loads((subject / "04_mesh_track" / "report.json").read_text())
    assert track["gates"]["passed"], track["gates"]["problems"]
    for name in ("bundle/bundle.json", "avatar.ply", "relit.png", "turntable.mp4", "driving.mp4"):
        assert (subject / "10_export" / name).is_file(), f"10_export/{name}"
    for stage in ("08_light_fit", "09_finetune", "11_baseline_flare"):
        assert read_manifest(subject / stage / "manifest.json")["params"]["hold_out_reenactment"] is True, (
            stage
        )
    figures = read_manifest(subject / "12_eval_real" / "manifest.json")["figures"]
    assert figures["frames"] >= 8
    for key in ("ours_psnr", "baseline_psnr", "zero_shot_psnr"):
        assert 5.0 < figures[key] < 60.0, (key, figures[key])
    table = (subject / "12_eval_real" / "table.md").read_text()
    assert (
        "| Ours |" in table
        and "| FLARE-style baseline |" in table
        and "| Ours − FLARE-style baseline | PSNR |" in table
    )
    assert "ci95" in figures["ours_minus_baseline_psnr"]
    assert (subject / "12_eval_real" / "comparison.png").stat().st_size > 10_000
    assert not (
        finished_run / "results" / "subjects" / "demo" / "12_eval_real"
    ).exists()  # synthetic: Table 1 instead


def _yaw_deg(head_R):
    """Yaw of the head about its own vertical axis as the camera sees it (OpenCV camera: the
    head frame's +z, out of the face, points toward the camera, -z_cam, when frontal)."""
    import numpy as np
    from scipy.spatial.transform import Rotation

    flip = np.diag([1.0, -1.0, -1.0])  # head frame (y up, z out) → camera-facing convention
    return Rotation.from_matrix(np.einsum("ij,kjl->kil", flip, head_R)).as_euler("YXZ", degrees=True)[:, 0]


@pytest.mark.skipif(not REAL_CLIP.is_file(), reason=f"{REAL_CLIP} is absent")
def test_the_real_clips_yaw_track_turns_both_ways_in_a_few_monotone_stretches(finished_run, capsys):
    """No ground truth: the yaw track turns both ways by tens of degrees, agrees in sign and
    timing with an image-only cue (the nose between the jaw ends), and is made of a few monotone
    stretches rather than jitter."""
    import numpy as np
    from scipy.ndimage import median_filter

    from uravatar.capture import landmarks as lm
    from uravatar.io.arrays import load_npz

    subject = finished_run / "results" / "subjects" / REAL_SUBJECT
    poses = load_npz(subject / "03_head_pose" / "poses.npz")
    marks = load_npz(subject / "01_landmarks" / "landmarks.npz")
    valid = poses["valid"] & marks["valid"]
    assert valid.sum() >= 0.8 * len(valid)
    yaw = _yaw_deg(poses["head_R"])[valid]
    cue = np.array([lm.yaw_proxy(p) for p in marks["points"][valid]])
    correlation = float(np.corrcoef(yaw, cue)[0, 1])
    smooth = median_filter(yaw, size=3, mode="nearest")
    steps = np.diff(smooth)
    big = steps[np.abs(steps) > 1.0]
    reversals = int(np.sum(np.diff(np.sign(big)) != 0))
    jitter = float(np.median(np.abs(yaw - smooth)))
    with capsys.disabled():
        print(f"\nreal selfie yaw track ({valid.sum()} frames): {np.round(yaw).astype(int).tolist()}")
        print(
            f"  range {yaw.min():.1f}..{yaw.max():.1f} deg, |corr| with the nose cue {abs(correlation):.3f}, direction reversals {reversals}, jitter {jitter:.2f} deg"
        )
    assert yaw.max() - yaw.min() > 15.0 and yaw.min() < -3.0 and yaw.max() > 8.0
    assert abs(correlation) > 0.85
    assert reversals <= 8 and jitter < 3.0


@pytest.mark.skipif(not REAL_CLIP.is_file(), reason=f"{REAL_CLIP} is absent")
def test_the_real_clips_stages_write_figures_for_a_person_to_check(finished_run):
    """Overlays and sheets of every stage of the real clip, and the tracked mesh's own figures:
    inside the person, over the face, expressions of millimetres, held-out landmarks close."""
    subject = finished_run / "results" / "subjects" / REAL_SUBJECT
    for path in (
        "01_landmarks/overlay.png",
        "02_colmap/preview.png",
        "03_head_pose/poses.png",
        "04_mesh_track/overlay.png",
        "04_mesh_track/loss.png",
        "05_albedo/albedo_sheet.png",
        "06_uv/t_mean.png",
        "06_uv/coverage.png",
        "07_light_init/comparison.png",
        "08_light_fit/renders.png",
        "10_export/relit.png",
        "12_eval_real/comparison.png",
    ):
        assert (subject / path).stat().st_size > 1000, path  # binary masks compress to a few kB
    width = json.loads((subject / "00_ingest" / "capture.json").read_text())["width"]
    report = json.loads((subject / "04_mesh_track" / "report.json").read_text())
    assert (
        report["landmark_reprojection_px"]["median"] < 0.02 * width
        and report["landmark_reprojection_px"]["p90"] < 0.05 * width
    )
    assert report["heldout_landmark_reprojection_px"]["median"] < 0.03 * width
    assert report["silhouette_iou"]["median"] > 0.5  # of a mask that holds her hair
    assert (
        report["mask_agreement"]["outside_median"] < 0.08
        and report["mask_agreement"]["face_coverage_median"] > 0.85
    )
    assert report["expression_offset_mm"]["median"] < 12.0
    head = json.loads((subject / "03_head_pose" / "report.json").read_text())
    assert head["found_segments"].get("neutral", 0) >= 8 and head["warnings"] == []
