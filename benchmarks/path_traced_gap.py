"""How far a BRDF on a mesh is from each ground truth: the FLARE-style baseline
(uravatar/evaluation/flare_baseline.py) is fitted on the ground-truth mesh to one subject's
images under environment A, relit under environment B, and compared with that subject's
images under B, once for the rasterized ground truth (render_gt.py: Lambert + GGX + shadow
maps + irradiance diffusion, nearly the baseline's own model) and once for the path-traced one
(path_traced.py: subsurface scattering, interreflection, occlusion under the whole map).

Printed side by side: the relit MAE (and after a per-image gain, so a brightness offset does
not count), the relit MSE less the path tracer's own noise variance (measured from a second
seed's render: MSE adds, so this is the error a noise-free truth would show), the same fit's
in-environment error under A, and the tracer's noise MAE. Writes a sheet: per ground truth, A | B | the
baseline relit under B | |error| × 4.

    .venv/bin/python benchmarks/path_traced_gap.py [--seed 7] [--spp 128] [--out /tmp/gap.png]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
import yaml

from uravatar.config import ScalePreset
from uravatar.evaluation.flare_baseline import FlareSettings, PixelSet, fit_flare, mesh_pixels
from uravatar.evaluation.heldout_render import relight_lights
from uravatar.evaluation.paired_differences import bootstrap_mean_interval
from uravatar.io.color import linear_to_srgb_uint8
from uravatar.io.images import contact_sheet, write_png
from uravatar.render.environments import procedural_environment
from uravatar.render.lighting import fibonacci_sphere
from uravatar.synth.light_transport import FrameRenderer, LightTransport
from uravatar.synth.phone_scan import heldout_cameras, heldout_poses
from uravatar.synth.subject import build_subject

REPO = Path(__file__).resolve().parents[1]


def _views(subject, preset, poses):
    """(mesh, camera) pairs: every pose at every held-out camera."""
    out = []
    for pose in poses:
        mesh, _ = subject.scene(pose)
        out += [(mesh, cam) for cam in heldout_cameras(preset)]
    return out


def _render_all(kind: str, subject, preset, env, views, spp: int, seed: int = 0):
    renderer = FrameRenderer(subject.maps, env, preset, LightTransport(kind, spp, seed))
    frames = {}
    out = []
    for mesh, cam in views:
        key = id(mesh)
        frames.setdefault(key, renderer.light(mesh))
        out.append(renderer.render(frames[key], cam))
    return out


def _pixels(mesh, cam, result, with_target: bool) -> PixelSet:
    skin = mesh.face_material == 0
    mask = (result.alpha > 0.99) & (result.eye_alpha < 0.01)
    return mesh_pixels(
        mesh.vertices,
        mesh.faces[skin],
        mesh.uv,
        cam,
        mask=mask,
        weld=mesh.weld,
        image=result.rgb if with_target else None,
    )


def _errors(model, views, results, lights) -> tuple[list[float], float, float, list[np.ndarray]]:
    """Per image the MAE; means over images of the MAE after a per-image least-squares gain and
    of the MSE; the renders."""
    maes, gained, mses, renders = [], [], [], []
    for (mesh, cam), result in zip(views, results):
        pix = _pixels(mesh, cam, result, with_target=False)
        image = model.render(pix, lights)
        covered = np.zeros(cam.height * cam.width, bool)
        covered[pix.index.numpy()] = True
        covered = covered.reshape(cam.height, cam.width)
        pred, truth = image[covered], result.rgb[covered]
        gain = float((pred * truth).sum() / max((pred * pred).sum(), 1e-12))
        maes.append(float(np.abs(pred - truth).mean()))
        gained.append(float(np.abs(gain * pred - truth).mean()))
        mses.append(float(((pred - truth) ** 2).mean()))
        renders.append(image)
    return maes, float(np.mean(gained)), float(np.mean(mses)), renders


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seed", type=int, default=7, help="subject seed")
    parser.add_argument("--train-env", default="sky_sun")
    parser.add_argument("--test-env", default="indoor_window")
    parser.add_argument("--spp", type=int, default=128, help="path tracer samples per pixel, training images")
    parser.add_argument(
        "--test-spp", type=int, default=512, help="path tracer samples per pixel, test images"
    )
    parser.add_argument("--iterations", type=int, default=600, help="baseline fit iterations")
    parser.add_argument("--out", type=Path, default=Path("/tmp/path_traced_gap.png"))
    args = parser.parse_args()
    torch.set_num_threads(2)
    config = yaml.safe_load((REPO / "config" / "config.yaml").read_text())
    preset = ScalePreset.from_config(config)
    subject = build_subject(args.seed, preset)
    env_a = procedural_environment(args.train_env, preset.environment_width, seed=3)
    env_b = procedural_environment(args.test_env, preset.environment_width, seed=4)
    train_views = _views(subject, preset, heldout_poses(3))
    test_views = _views(subject, preset, heldout_poses(7)[3:])
    directions = torch.as_tensor(fibonacci_sphere(128), dtype=torch.float32)
    identity = np.eye(3)
    rows, sheet, labels, per_image_mae = [], [], [], {}
    for kind in ("rasterized", "path_traced"):
        t0 = time.perf_counter()
        train = _render_all(kind, subject, preset, env_a, train_views, args.spp)
        test = _render_all(kind, subject, preset, env_b, test_views, args.test_spp)
        render_s = time.perf_counter() - t0
        noise_mae, noise_var = 0.0, 0.0
        if kind == "path_traced":
            # a second seed: the difference of two renders has twice each one's noise variance
            again = _render_all(kind, subject, preset, env_b, test_views, args.test_spp, seed=1)
            diffs = [(a.rgb - b.rgb)[a.alpha > 0.99] for a, b in zip(test, again)]
            noise_mae = float(np.mean([np.abs(d).mean() for d in diffs]) / np.sqrt(2))
            noise_var = float(np.mean([(d**2).mean() for d in diffs]) / 2)
        pixels = PixelSet.concat([_pixels(m, c, r, True) for (m, c), r in zip(train_views, train)])
        init = relight_lights(directions.numpy(), env_a, identity)
        t1 = time.perf_counter()
        fit = fit_flare(pixels, directions, init.intensities, FlareSettings(iterations=args.iterations))
        fit_s = time.perf_counter() - t1
        in_env = float(np.mean(_errors(fit.model, train_views, train, None)[0]))
        lights_b = relight_lights(directions.numpy(), env_b, identity)
        per_image, relit_gain, relit_mse, renders = _errors(fit.model, test_views, test, lights_b)
        relit = float(np.mean(per_image))
        per_image_mae[kind] = np.asarray(per_image)
        scale = float(np.mean([r.rgb[r.alpha > 0.99].mean() for r in test]))
        rows.append(
            (
                kind,
                in_env,
                relit,
                relit_gain,
                relit_mse,
                relit_mse - noise_var,
                scale,
                noise_mae,
                render_s,
                fit_s,
            )
        )
        k = 0
        exposure = 0.45 / scale
        for name, image in (
            ("A", train[k].rgb),
            ("B", test[k].rgb),
            ("baseline relit B", renders[k]),
            ("|err| x4", 4.0 * np.abs(renders[k] - test[k].rgb) * (test[k].alpha[..., None] > 0.99)),
        ):
            sheet.append(linear_to_srgb_uint8(np.clip(image * exposure, 0.0, 1.0)))
            labels.append(f"{kind}: {name}")
    write_png(args.out, contact_sheet(sheet, 4, labels))
    print(
        f"subject seed {args.seed}, fit under {args.train_env}, relit under {args.test_env}; {len(test_views)} test images"
    )
    print(
        "| ground truth | fit MAE under A | relit MAE under B | relit MAE, gain-matched | relit MSE "
        "| relit MSE less noise | mean radiance B | noise MAE | render s | fit s |"
    )
    print("|" + "---|" * 10)
    for kind, in_env, relit, gained, mse, clean, scale, noise, render_s, fit_s in rows:
        print(
            f"| {kind} | {in_env:.4f} | {relit:.4f} | {gained:.4f} | {mse:.6f} | {clean:.6f} | {scale:.4f} "
            f"| {noise:.4f} | {render_s:.0f} | {fit_s:.0f} |"
        )
    raster, traced = rows
    print(
        f"path-traced / rasterized: relit MAE ×{traced[2] / raster[2]:.2f}, gain-matched ×{traced[3] / raster[3]:.2f}, "
        f"MSE less the tracer's noise ×{traced[5] / raster[5]:.2f}; sheet {args.out}"
    )
    mean, low, high = bootstrap_mean_interval(per_image_mae["path_traced"] - per_image_mae["rasterized"])
    print(f"per-image relit MAE, path-traced − rasterized: {mean:+.4f} [95 % CI {low:+.4f}, {high:+.4f}]")


if __name__ == "__main__":
    main()
