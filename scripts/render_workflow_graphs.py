#!/usr/bin/env python
"""Regenerate the workflow graphs in docs/workflow/ from the Snakefile.

Writes, for the default config (config/config.yaml and its sheets):

- ``rulegraph.mmd``  the rule graph in Mermaid (``snakemake --rulegraph mermaid-js``)
- ``rulegraph.dot``  the rule graph in Graphviz dot (``snakemake --rulegraph dot``)
- ``rulegraph.svg``  the rule graph drawn
- ``dag_demo.dot``   the job DAG of the default config (``snakemake --dag dot``)
- ``dag_demo.svg``   the job DAG drawn

Snakemake runs in a scratch working directory holding a copy of ``config/``, so the graphs
show the full plan whatever ``results/`` already holds in this checkout. SVGs come from
Graphviz ``dot -Tsvg`` where ``dot`` is on PATH, otherwise from the small layered layout
below (Sugiyama style: longest-path layers, dummy nodes on long edges, barycentre ordering,
ordered least-squares x placement), which needs nothing beyond the standard library.

    python scripts/render_workflow_graphs.py            # rewrite docs/workflow/
    python scripts/render_workflow_graphs.py --check    # exit 1 if docs/workflow/ is stale
    python scripts/render_workflow_graphs.py --renderer python   # force the fallback
"""

from __future__ import annotations

import argparse
import colorsys
import os
import re
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from xml.sax.saxutils import escape

REPO = Path(__file__).resolve().parents[1]
OUT_DIR = REPO / "docs" / "workflow"


# --- running Snakemake -------------------------------------------------------------------


def snakemake_graph(workdir: Path, *args: str) -> str:
    """stdout of ``snakemake <args>`` on the repository's Snakefile in ``workdir``."""
    cmd = [
        sys.executable,
        "-m",
        "snakemake",
        "-s",
        str(REPO / "Snakefile"),
        "-d",
        str(workdir),
        "--profile",
        "none",
        "--workflow-profile",
        "none",
        *args,
    ]
    # Snakemake lists the rule graph's edges in set order: fix the hash seed so that the
    # same workflow always gives the same file (and --check can compare byte for byte).
    env = {**os.environ, "PYTHONHASHSEED": "0"}
    result = subprocess.run(cmd, capture_output=True, text=True, cwd=workdir, env=env)
    if result.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{result.stderr}{result.stdout}")
    return result.stdout


# --- reading Snakemake's dot output ------------------------------------------------------

_NODE = re.compile(r"^\s*(\w+)\s*\[(.*)\];?\s*$")
_EDGE = re.compile(r"^\s*(\w+)\s*->\s*(\w+)\s*;?\s*$")
_ATTR = re.compile(r'(\w+)\s*=\s*"((?:[^"\\]|\\.)*)"')


@dataclass
class Graph:
    """A directed graph as Snakemake's dot writer emits it: labelled nodes, plain edges."""

    labels: dict[str, list[str]] = field(default_factory=dict)  # node id -> label lines
    colors: dict[str, str] = field(default_factory=dict)  # node id -> "#rrggbb"
    dashed: dict[str, bool] = field(default_factory=dict)  # node id -> job still to run
    edges: list[tuple[str, str]] = field(default_factory=list)


def _hsv_to_hex(text: str) -> str:
    """Graphviz "h s v" colour (each in [0, 1]) as #rrggbb; anything else passes through."""
    parts = text.split()
    if len(parts) != 3:
        return text
    r, g, b = colorsys.hsv_to_rgb(*(float(p) for p in parts))
    return "#{:02x}{:02x}{:02x}".format(round(r * 255), round(g * 255), round(b * 255))


def parse_dot(text: str) -> Graph:
    """Parse the subset of dot that ``snakemake --dag/--rulegraph dot`` writes."""
    graph = Graph()
    for line in text.splitlines():
        if line.strip().startswith(("graph[", "node[", "edge[", "digraph", "}")):
            continue
        if m := _EDGE.match(line):
            graph.edges.append((m.group(1), m.group(2)))
        elif m := _NODE.match(line):
            attrs = dict(_ATTR.findall(m.group(2)))
            node = m.group(1)
            graph.labels[node] = attrs.get("label", node).replace("\\n", "\n").split("\n")
            graph.colors[node] = _hsv_to_hex(attrs.get("color", "0 0 0.5"))
            graph.dashed[node] = "dashed" in attrs.get("style", "")
    for a, b in graph.edges:
        for n in (a, b):
            graph.labels.setdefault(n, [n])
            graph.colors.setdefault(n, "#808080")
            graph.dashed.setdefault(n, False)
    return graph


# --- layered layout ----------------------------------------------------------------------


@dataclass(frozen=True)
class LayoutStyle:
    """Sizes of the fallback drawing, in SVG user units (px).

    font_size: label size, as Snakemake's dot output asks (10).
    char_width: assumed advance of one character of the sans label font; sizes boxes.
    line_height: distance between label lines.
    pad_x, pad_y: space between a label and its box.
    node_gap: horizontal space between neighbouring boxes (and edge bends) in a layer.
    dummy_width: width reserved for an edge passing through a layer.
    layer_gap: vertical space between layers.
    margin: space around the drawing.
    sweeps: barycentre ordering passes (down and up count as one each).
    """

    font_size: float = 10.0
    char_width: float = 6.2
    line_height: float = 13.0
    pad_x: float = 10.0
    pad_y: float = 7.0
    node_gap: float = 18.0
    dummy_width: float = 6.0
    layer_gap: float = 42.0
    margin: float = 12.0
    sweeps: int = 12


def _assign_layers(nodes: list[str], edges: list[tuple[str, str]]) -> dict[str, int]:
    """Longest-path layering from the sources, then sources moved down next to their
    first successor (so independent branches such as the studio corpus sit beside the
    target instead of spanning the whole height)."""
    preds = {n: [a for a, b in edges if b == n] for n in nodes}
    succs = {n: [b for a, b in edges if a == n] for n in nodes}
    layer: dict[str, int] = {}

    def depth(n: str, seen: tuple[str, ...] = ()) -> int:
        if n in layer:
            return layer[n]
        if n in seen:  # a cycle (rule graphs can have them): break it here
            return 0
        layer[n] = 1 + max((depth(p, seen + (n,)) for p in preds[n]), default=-1)
        return layer[n]

    for n in nodes:
        depth(n)
    for n in nodes:
        if not preds[n] and succs[n]:
            layer[n] = max(layer[n], min(layer[s] for s in succs[n]) - 1)
    return layer


def _isotonic(values: list[float]) -> list[float]:
    """Least-squares non-decreasing fit (pool adjacent violators)."""
    blocks: list[list[float]] = []  # [mean, count]
    for v in values:
        blocks.append([v, 1.0])
        while len(blocks) > 1 and blocks[-2][0] > blocks[-1][0]:
            m2, c2 = blocks.pop()
            m1, c1 = blocks.pop()
            blocks.append([(m1 * c1 + m2 * c2) / (c1 + c2), c1 + c2])
    out: list[float] = []
    for mean, count in blocks:
        out.extend([mean] * int(count))
    return out


@dataclass
class Layout:
    """Positions of a drawn graph: box centres and sizes, edge polylines, canvas size."""

    x: dict[str, float]
    y: dict[str, float]
    width: dict[str, float]
    height: dict[str, float]
    routes: list[tuple[str, str, list[tuple[float, float]]]]  # (from, to, bend points)
    canvas: tuple[float, float]


def layout(graph: Graph, style: LayoutStyle = LayoutStyle()) -> Layout:
    """Top-to-bottom layered drawing of ``graph`` (dependencies above what uses them)."""
    nodes = list(graph.labels)
    edges = [(a, b) for a, b in graph.edges if a != b]
    layer = _assign_layers(nodes, edges)

    # Split edges that span several layers with dummy nodes, one per crossed layer.
    width = {n: style.char_width * max(len(s) for s in graph.labels[n]) + 2 * style.pad_x for n in nodes}
    height = {n: style.line_height * len(graph.labels[n]) + 2 * style.pad_y for n in nodes}
    chains: list[tuple[str, str, list[str]]] = []
    links: list[tuple[str, str]] = []
    for i, (a, b) in enumerate(edges):
        lo, hi = sorted((layer[a], layer[b]))
        chain = [a]
        for k, lyr in enumerate(range(lo + 1, hi)):
            d = f"_d{i}_{k}"
            layer[d], width[d], height[d] = lyr, style.dummy_width, 0.0
            chain.append(d)
        chain.append(b)
        if layer[a] > layer[b]:  # an upward edge (cycle): route it the same way, reversed
            chain = [a] + chain[1:-1][::-1] + [b]
        chains.append((a, b, chain[1:-1]))
        links.extend(zip(chain, chain[1:]))

    n_layers = max(layer.values()) + 1
    rows: list[list[str]] = [[] for _ in range(n_layers)]
    for n in list(width):
        rows[layer[n]].append(n)
    up: dict[str, list[str]] = {n: [] for n in width}  # neighbours one layer above
    down: dict[str, list[str]] = {n: [] for n in width}  # neighbours one layer below
    for a, b in links:
        hi, lo = (a, b) if layer[a] < layer[b] else (b, a)
        down[hi].append(lo)
        up[lo].append(hi)

    # Order each layer by the barycentre of its neighbours in the layer above, then below.
    def sweep(order: list[list[str]], downwards: bool) -> None:
        indices = range(1, n_layers) if downwards else range(n_layers - 2, -1, -1)
        for li in indices:
            ref = order[li - 1] if downwards else order[li + 1]
            pos = {n: i for i, n in enumerate(ref)}
            keyed = []
            for i, n in enumerate(order[li]):
                nb = [pos[m] for m in (up[n] if downwards else down[n]) if m in pos]
                keyed.append((sum(nb) / len(nb) if nb else i, i, n))
            order[li] = [n for _, _, n in sorted(keyed)]

    for s in range(style.sweeps):
        sweep(rows, downwards=s % 2 == 0)

    # x: each node pulled to the mean of its neighbours, subject to keeping the layer's
    # order and gaps: an isotonic regression in gap-removed coordinates.
    x: dict[str, float] = {}
    for row in rows:
        cursor = 0.0
        for n in row:
            x[n] = cursor + width[n] / 2
            cursor += width[n] + style.node_gap
    for it in range(16):
        indices = range(n_layers) if it % 2 == 0 else range(n_layers - 1, -1, -1)
        for li in indices:
            row = rows[li]
            offsets, acc = [], 0.0
            for i, n in enumerate(row):
                if i:
                    acc += width[row[i - 1]] / 2 + style.node_gap + width[n] / 2
                offsets.append(acc)
            wanted = []
            for n in row:
                nb = up[n] + down[n]
                wanted.append(sum(x[m] for m in nb) / len(nb) if nb else x[n])
            fitted = _isotonic([w - o for w, o in zip(wanted, offsets)])
            for n, f, o in zip(row, fitted, offsets):
                x[n] = f + o
    left = min(x[n] - width[n] / 2 for n in x)
    for n in x:
        x[n] += style.margin - left

    y: dict[str, float] = {}
    top = style.margin
    for row in rows:
        row_h = max((height[n] for n in row), default=0.0)
        for n in row:
            y[n] = top + row_h / 2
        top += row_h + style.layer_gap
    canvas = (
        max(x[n] + width[n] / 2 for n in x) + style.margin,
        top - style.layer_gap + style.margin,
    )
    routes = [(a, b, [(x[d], y[d]) for d in dummies]) for a, b, dummies in chains]
    return Layout(x, y, width, height, routes, canvas)


# --- drawing -----------------------------------------------------------------------------


def _edge_path(points: list[tuple[float, float]]) -> str:
    """A smooth path through ``points`` (Catmull-Rom tangents at the bends, vertical
    tangents where the edge leaves and enters a box), as cubic Bezier segments."""
    n = len(points)
    direction = 1.0 if points[-1][1] >= points[0][1] else -1.0
    tangents = []
    for i, (_, y) in enumerate(points):
        if i in (0, n - 1):
            neighbour_y = points[1][1] if i == 0 else points[-2][1]
            tangents.append((0.0, 1.5 * direction * abs(neighbour_y - y)))
        else:
            tangents.append(
                ((points[i + 1][0] - points[i - 1][0]) / 2, (points[i + 1][1] - points[i - 1][1]) / 2)
            )
    d = f"M{points[0][0]:.1f},{points[0][1]:.1f}"
    for i in range(n - 1):
        (x0, y0), (x1, y1) = points[i], points[i + 1]
        (tx0, ty0), (tx1, ty1) = tangents[i], tangents[i + 1]
        d += (
            f" C{x0 + tx0 / 3:.1f},{y0 + ty0 / 3:.1f} {x1 - tx1 / 3:.1f},{y1 - ty1 / 3:.1f} {x1:.1f},{y1:.1f}"
        )
    return d


def render_svg(graph: Graph, title: str, style: LayoutStyle = LayoutStyle()) -> str:
    """The graph as a standalone SVG document, drawn in the style of Snakemake's dot output
    (rounded boxes outlined in the rule's colour, dashed for jobs still to run, grey edges)."""
    lay = layout(graph, style)
    w, h = lay.canvas
    out = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{w:.0f}" height="{h:.0f}" '
        f'viewBox="0 0 {w:.1f} {h:.1f}" font-family="sans-serif" font-size="{style.font_size:g}">',
        f"<title>{escape(title)}</title>",
        '<defs><marker id="arrow" viewBox="0 0 10 10" refX="10" refY="5" markerWidth="7" '
        'markerHeight="7" orient="auto-start-reverse"><path d="M0,0 L10,5 L0,10 z" fill="#9e9e9e"/>'
        "</marker></defs>",
        f'<rect width="{w:.1f}" height="{h:.1f}" fill="white"/>',
        '<g fill="none" stroke="#9e9e9e" stroke-width="2">',
    ]
    for a, b, bends in lay.routes:
        downward = lay.y[a] <= lay.y[b]
        start = (lay.x[a], lay.y[a] + (lay.height[a] / 2 if downward else -lay.height[a] / 2))
        end = (lay.x[b], lay.y[b] - (lay.height[b] / 2 if downward else -lay.height[b] / 2))
        out.append(f'<path d="{_edge_path([start, *bends, end])}" marker-end="url(#arrow)"/>')
    out.append("</g>")
    for n, lines in graph.labels.items():
        x0, y0 = lay.x[n] - lay.width[n] / 2, lay.y[n] - lay.height[n] / 2
        dash = ' stroke-dasharray="5,3"' if graph.dashed[n] else ""
        out.append(f"<g><title>{escape(' / '.join(lines))}</title>")
        out.append(
            f'<rect x="{x0:.1f}" y="{y0:.1f}" width="{lay.width[n]:.1f}" height="{lay.height[n]:.1f}" '
            f'rx="6" fill="white" stroke="{graph.colors[n]}" stroke-width="2"{dash}/>'
        )
        first = lay.y[n] - (len(lines) - 1) * style.line_height / 2 + style.font_size * 0.35
        for i, line in enumerate(lines):
            out.append(
                f'<text x="{lay.x[n]:.1f}" y="{first + i * style.line_height:.1f}" '
                f'text-anchor="middle" fill="#333333">{escape(line)}</text>'
            )
        out.append("</g>")
    out.append("</svg>")
    return "\n".join(out) + "\n"


def dot_to_svg(dot_text: str, title: str, renderer: str) -> str:
    """SVG of a dot graph: Graphviz where available (or asked for), else the fallback."""
    dot = shutil.which("dot")
    if renderer == "graphviz" or (renderer == "auto" and dot):
        if not dot:
            raise SystemExit("--renderer graphviz: no `dot` on PATH")
        return subprocess.run(
            [dot, "-Tsvg"], input=dot_text, capture_output=True, text=True, check=True
        ).stdout
    return render_svg(parse_dot(dot_text), title)


# --- main --------------------------------------------------------------------------------


def build(renderer: str) -> dict[str, str]:
    """Every file of docs/workflow/ that this script owns, by name, freshly generated."""
    with tempfile.TemporaryDirectory(prefix="uravatar-graphs-") as tmp:
        work = Path(tmp)
        shutil.copytree(REPO / "config", work / "config")
        files = {
            "rulegraph.mmd": snakemake_graph(work, "--rulegraph", "mermaid-js"),
            "rulegraph.dot": snakemake_graph(work, "--rulegraph", "dot"),
            "dag_demo.dot": snakemake_graph(work, "--dag", "dot"),
        }
        if (work / "results").exists():
            raise SystemExit("a graph command wrote results/: refusing to trust it")
    files["rulegraph.svg"] = dot_to_svg(files["rulegraph.dot"], "uravatar rule graph", renderer)
    files["dag_demo.svg"] = dot_to_svg(files["dag_demo.dot"], "uravatar job DAG (default config)", renderer)
    return files


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=OUT_DIR, help="output folder (default: docs/workflow)")
    parser.add_argument(
        "--renderer",
        choices=("auto", "graphviz", "python"),
        default="auto",
        help="SVG renderer: Graphviz dot if on PATH (auto), or the built-in fallback",
    )
    parser.add_argument(
        "--check",
        action="store_true",
        help="write nothing; exit 1 if any file in --out differs from a fresh render",
    )
    args = parser.parse_args(argv)
    files = build(args.renderer)
    if args.check:
        stale = [
            n for n, t in files.items() if not (args.out / n).is_file() or (args.out / n).read_text() != t
        ]
        for n in stale:
            print(f"stale: {args.out / n}", file=sys.stderr)
        return 1 if stale else 0
    args.out.mkdir(parents=True, exist_ok=True)
    for name, text in files.items():
        (args.out / name).write_text(text)
        print(args.out / name)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
