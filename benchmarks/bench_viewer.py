"""The browser viewer (10_export/viewer) in headless Chromium: its frame rate when orbiting (depth
sort, per-Gaussian specular, splatting), when the light changes (diffuse and specular) and when
the frame changes, per canvas size, beside the Python renderer's time for the same image, and
the page's image against the Python renderer's (PSNR on the face region).

    .venv/bin/python benchmarks/bench_viewer.py --export results/subjects/demo/10_export
        [--scales 1 2] [--renders 20]

Chromium is Debian's (tests/browser.py installs it where missing, as root); WebGL2 runs on
SwiftShader (software GL) unless the machine has a GPU Chromium can use.
"""

from __future__ import annotations

import argparse
import base64
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

from browser import BrowserUnavailable, canvas_pixels, start_browser, wait_for  # noqa: E402
from uravatar.avatar.bundle import load_bundle  # noqa: E402
from uravatar.avatar.viewer_data import DATA_GLOBAL  # noqa: E402
from uravatar.geometry.camera import PinholeCamera  # noqa: E402
from uravatar.io.color import linear_to_srgb  # noqa: E402
from uravatar.model import render_prior  # noqa: E402
from uravatar.render.lighting import DistantLights  # noqa: E402

# Each action as a person does it (the page's interactive specular set), and orbiting once more
# with every light (the still frame the page refines to).
ACTIONS = {
    "orbit": "viewer.orbitBy(0.02, 0.0); viewer.renderNow(true);",
    "light": "viewer.setRotation((viewerState.rotation + 5) % 360); viewer.renderNow(true);",
    "frame": "viewer.setFrame((viewerState.frame + 1) % arguments[0]); viewer.renderNow(true);",
    "still": "viewer.orbitBy(0.02, 0.0); viewer.renderNow(false);",
}


def _meta(viewer: Path) -> dict:
    text = (viewer / "data" / "avatar.js").read_text()
    return json.loads(text[len(f"window.{DATA_GLOBAL} = ") : text.index(";\n")])


def _exported(field: str) -> torch.Tensor:
    return torch.from_numpy(np.frombuffer(base64.b64decode(field), "<f4").reshape(-1, 3).copy())


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--export", type=Path, default=REPO / "results" / "subjects" / "demo" / "10_export")
    parser.add_argument("--scales", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--renders", type=int, default=20)
    args = parser.parse_args()
    viewer = args.export / "viewer"
    if not (viewer / "index.html").is_file():
        sys.exit(f"no viewer under {args.export}: run the workflow to 10_export first")
    meta = _meta(viewer)
    try:
        driver = start_browser()
    except BrowserUnavailable as why:
        sys.exit(f"skipped: {why}")
    avatar = load_bundle(args.export / "bundle", "bench")
    record, first = meta["camera"], meta["frames"][0]
    print(f"{meta['subject']}: {meta['gaussians']} Gaussians, {len(meta['frames'])} frames")
    print(
        "| canvas | orbit (frames/s) | light change (frames/s) | frame change (frames/s) | still, every light (frames/s) | Python render (s) | PSNR fitted (dB) | PSNR "
        + meta["environments"][-1]["name"]
        + " (dB) |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    try:
        for scale in args.scales:
            driver.get((viewer / "index.html").as_uri() + f"?scale={scale}")
            state = wait_for(
                driver,
                "return window.viewerState && (viewerState.error || viewerState.renders > 0) && viewerState",
                120,
            )
            if state["error"]:
                sys.exit(f"the page failed: {state['error']}")
            rates = {}
            for name, script in ACTIONS.items():
                driver.execute_script(
                    "viewer.resetView(); viewer.setFrame(0); viewer.setRotation(0); viewer.renderNow();"
                )
                times = []
                for _ in range(args.renders):
                    start = time.perf_counter()
                    driver.execute_script(script, len(meta["frames"]))
                    times.append(time.perf_counter() - start)
                rates[name] = 1.0 / statistics.median(times)
            camera = PinholeCamera(
                torch.tensor(record["K"]), torch.tensor(record["R"]), torch.tensor(record["t"]),
                record["width"], record["height"],
            ).scaled(scale)  # fmt: skip
            gaussians = avatar.decode(
                torch.tensor(first["z"]), torch.tensor(first["gaze"]), torch.tensor(first["neck"]), camera
            )
            environments = [
                avatar.lights,
                DistantLights(
                    _exported(meta["environments"][-1]["directions"]),
                    _exported(meta["environments"][-1]["intensities"]),
                ),
            ]
            psnrs, python_s = [], 0.0
            for index, lights in zip((0, len(meta["environments"]) - 1), environments):
                driver.execute_script(
                    f"viewer.resetView(); viewer.setFrame(0); viewer.setRotation(0); viewer.setEnvironment({index}); viewer.renderNow();"
                )
                shot = canvas_pixels(driver)
                start = time.perf_counter()
                reference = render_prior(gaussians, [camera], [lights])
                python_s = time.perf_counter() - start
                mask = reference.alpha[0].numpy() > 0.5
                srgb = linear_to_srgb(np.clip(reference.image[0].numpy(), 0.0, 1.0))
                psnrs.append(10 * np.log10(1.0 / float(((shot / 255.0 - srgb) ** 2)[mask].mean())))
            size = f"{camera.width}×{camera.height}"
            print(
                f"| {size} | {rates['orbit']:.1f} | {rates['light']:.1f} | {rates['frame']:.1f} | {rates['still']:.1f} | {python_s:.2f} | {psnrs[0]:.2f} | {psnrs[1]:.2f} |"
            )
    finally:
        driver.quit()


if __name__ == "__main__":
    main()
