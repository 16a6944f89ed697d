"""calib.txt → intrinsics: the layouts parsed, the image sizes it lists, and the rescaling to the frames' size."""

from __future__ import annotations

import re

import numpy as np

from uravatar.capture.goliath_phone.assumptions import GOLIATH_PHONE, GoliathPhoneAssumptions

_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"


_KEYS = {
    "fx": "fx",
    "fy": "fy",
    "cx": "cx",
    "cy": "cy",
    "width": "width",
    "w": "width",
    "image_width": "width",
    "height": "height",
    "h": "height",
    "image_height": "height",
}


_COLMAP_MODELS = {
    "SIMPLE_PINHOLE": (0, 0, 1, 2),
    "PINHOLE": (0, 1, 2, 3),
    "SIMPLE_RADIAL": (0, 0, 1, 2),
    "RADIAL": (0, 0, 1, 2),
    "OPENCV": (0, 1, 2, 3),
    "FULL_OPENCV": (0, 1, 2, 3),
}


_SIZE_KEYS = {"width": "width", "w": "width", "height": "height", "h": "height"}


_MIN_SIZE = 8  # a line of two integers under this is not taken for an image size


# words that make a line of two integers something other than an image size
_NOT_SIZE_WORDS = {
    "f",
    "fx",
    "fy",
    "focal",
    "c",
    "cx",
    "cy",
    "pp",
    "principal",
    "center",
    "centre",
    "offset",
    "k",
    "dist",
    "distortion",
    "k1",
    "k2",
    "p1",
    "p2",
}


def numbers_in(text: str) -> list[float]:
    return [float(x) for x in re.findall(_NUMBER, text)]


def _is_int(value: float) -> bool:
    return float(value).is_integer() and value > 0


def _calib_key_value(text: str) -> dict | None:
    found = {}
    for key, value in re.findall(rf"\b([A-Za-z_]+)\s*[:=]\s*({_NUMBER})", text):
        if key.lower() in _KEYS:
            found.setdefault(_KEYS[key.lower()], float(value))
    if not {"fx", "cx", "cy"} <= found.keys():
        return None
    found.setdefault("fy", found["fx"])
    return found


def _calib_matrix(text: str) -> dict | None:
    values = numbers_in(text)
    for start in range(len(values) - 8):
        k = np.array(values[start : start + 9]).reshape(3, 3)
        if np.allclose(k[2], [0, 0, 1]) and abs(k[1, 0]) < 1e-6 and k[0, 0] > 0 and k[1, 1] > 0:
            rest = [v for i, v in enumerate(values) if not start <= i < start + 9 and _is_int(v)]
            out = {"fx": k[0, 0], "fy": k[1, 1], "cx": k[0, 2], "cy": k[1, 2]}
            if len(rest) == 2:
                out["width"], out["height"] = rest
            return out
    return None


def _calib_colmap(text: str) -> dict | None:
    for line in text.splitlines():
        tokens = line.split()
        models = [i for i, t in enumerate(tokens) if t.upper() in _COLMAP_MODELS]
        if not models:
            continue
        at = models[0]
        try:
            width, height, *params = (float(t) for t in tokens[at + 1 :])
        except ValueError:
            continue
        fx, fy, cx, cy = _COLMAP_MODELS[tokens[at].upper()]
        if len(params) <= max(fx, fy, cx, cy):
            continue
        return {
            "fx": params[fx],
            "fy": params[fy],
            "cx": params[cx],
            "cy": params[cy],
            "width": width,
            "height": height,
        }
    return None


def _calib_four_numbers(text: str) -> dict | None:
    rows = [numbers_in(line) for line in text.splitlines()]
    fours = [r for r in rows if len(r) == 4 and r[0] > 0 and r[1] > 0]
    if not fours:
        return None
    out = dict(zip(("fx", "fy", "cx", "cy"), fours[0]))
    sizes = [r for r in rows if len(r) == 2 and all(_is_int(v) for v in r)]
    if sizes:
        out["width"], out["height"] = sizes[0]
    return out


_CALIB_PARSERS = {
    "key_value": _calib_key_value,
    "matrix": _calib_matrix,
    "colmap": _calib_colmap,
    "four_numbers": _calib_four_numbers,
}


def calib_sizes(text: str) -> list[dict]:
    """Every image size a calib.txt lists: [{width, height, label}], label being the words
    around it ("rgb", "depth", "" when none); one entry per distinct size. Sizes are
    `…width`/`…height` keys sharing a prefix (`depth_width: 640`), `W x H`, or a line of
    exactly two positive integers (`rgb 1920 1440`)."""
    found: list[dict] = []

    def add(width: float, height: float, label: str) -> None:
        for size in found:
            if (size["width"], size["height"]) == (int(width), int(height)):
                size["label"] = size["label"] or label
                return
        found.append({"width": int(width), "height": int(height), "label": label})

    keyed: dict[str, dict] = {}
    for line in text.splitlines():
        pairs = re.findall(r"(?<![\w.])([A-Za-z][A-Za-z0-9_]*)\s*[:=]\s*(\d+(?:\.0*)?)(?![\w.])", line)
        sized = False
        for key, value in pairs:
            tokens = key.lower().split("_")
            dims = [t for t in tokens if t in _SIZE_KEYS]
            if len(dims) == 1 and _is_int(float(value)):
                label = "_".join(t for t in tokens if t not in _SIZE_KEYS)
                keyed.setdefault(label, {})[_SIZE_KEYS[dims[0]]] = float(value)
                sized = True
        if sized:
            continue
        words = set(re.findall(r"[a-z][a-z0-9]*", line.lower()))
        if words & _NOT_SIZE_WORDS:
            continue
        label = " ".join(
            w
            for w in re.findall(r"[a-z]+", line.lower())
            if w not in ("x", "size", "resolution", "image", "width", "height")
        )
        by_x = re.search(r"(?<![\w.])(\d+)\s*[x×X]\s*(\d+)(?![\w.])", line)
        if by_x and min(int(by_x.group(1)), int(by_x.group(2))) >= _MIN_SIZE:
            add(float(by_x.group(1)), float(by_x.group(2)), label)
            continue
        standalone = [float(v) for v in re.findall(rf"(?<![\w.]){_NUMBER}(?![\w.])", line)]
        if len(standalone) == 2 and all(_is_int(v) and v >= _MIN_SIZE for v in standalone):
            add(standalone[0], standalone[1], label)
    for label, size in keyed.items():
        if {"width", "height"} <= size.keys():
            add(size["width"], size["height"], label)
    return found


def parse_calib(
    text: str, width: int, height: int, assumptions: GoliathPhoneAssumptions = GOLIATH_PHONE
) -> dict | None:
    """Pinhole intrinsics for frames of `width`×`height` from a calib.txt, or None.

    Returns {fx, fy, cx, cy, width, height, parsed_as, calib_size ([w, h] or None), scaled,
    plausible, calib_sizes, calib_size_from, problem}; `scaled` when the intrinsics are for
    another image size and were rescaled, `plausible` when the principal point lies inside
    the frame and nothing is in doubt. When calib.txt lists several sizes (RGB and depth),
    the intrinsics are taken as for the one whose centre their principal point is near
    (GoliathPhoneAssumptions.calib_centre_tolerance); when none or several are, nothing is
    rescaled, `problem` says why and `plausible` is false.
    """
    for fmt in assumptions.calib_formats:
        found = _CALIB_PARSERS[fmt](text)
        if found is None:
            continue
        sizes = calib_sizes(text)
        if (
            "width" in found
            and "height" in found
            and not any(
                (s["width"], s["height"]) == (int(found["width"]), int(found["height"])) for s in sizes
            )
        ):
            sizes.append({"width": int(found["width"]), "height": int(found["height"]), "label": ""})
        calib_size, size_from, problem = None, None, None
        if len(sizes) == 1:
            calib_size, size_from = [sizes[0]["width"], sizes[0]["height"]], "the only size listed"
        elif len(sizes) > 1:
            offsets = [
                max(abs(found["cx"] / s["width"] - 0.5), abs(found["cy"] / s["height"] - 0.5)) for s in sizes
            ]
            near = [s for s, off in zip(sizes, offsets) if off <= assumptions.calib_centre_tolerance]
            listed = ", ".join(
                f"{s['width']}x{s['height']}" + (f" ({s['label']})" if s["label"] else "") for s in sizes
            )
            if len(near) == 1:
                calib_size = [near[0]["width"], near[0]["height"]]
                size_from = f"principal point ({found['cx']:g}, {found['cy']:g}) near the centre of {calib_size[0]}x{calib_size[1]} among {listed}"
            else:
                which = "none" if not near else f"{len(near)}"
                problem = (
                    f"calib.txt lists {len(sizes)} image sizes ({listed}) and the principal point ({found['cx']:g}, {found['cy']:g}) is near the centre of {which} of them "
                    f"(offsets {', '.join(f'{o:.2f}' for o in offsets)} of the size, tolerance {assumptions.calib_centre_tolerance:g}); cannot tell which size the intrinsics are for"
                )
        sx = sy = 1.0
        if calib_size is not None and (calib_size[0], calib_size[1]) != (width, height):
            sx, sy = width / calib_size[0], height / calib_size[1]
        c = assumptions.calib_pixel_centre
        out = {
            "fx": found["fx"] * sx,
            "fy": found["fy"] * sy,
            "cx": (found["cx"] + c) * sx - c,
            "cy": (found["cy"] + c) * sy - c,
            "width": width,
            "height": height,
            "parsed_as": fmt,
            "calib_size": calib_size,
            "scaled": bool(sx != 1.0 or sy != 1.0),
            "calib_sizes": sizes,
            "calib_size_from": size_from,
            "problem": problem,
        }
        out["plausible"] = bool(
            problem is None
            and 0 < out["cx"] < width
            and 0 < out["cy"] < height
            and out["fx"] > 0
            and out["fy"] > 0
        )
        return out
    return None
