"""Step (resource): the xatlas UV atlas of the template, computed once and shared by all subjects.

    python -m uravatar.steps.uv_atlas --template-columns 96 --template-rows 72 --eye-segments 16 \
        --size 512 --out results/resources/uv_atlas_96x72x16_512.npz \
        --manifest results/resources/uv_atlas_96x72x16_512.manifest.json

``uravatar.appearance.uv_atlas.cached_uv_atlas``: the welded template charted and packed for
S×S maps (T_mean, G_mean, ΔG of 06_uv). The file carries a key (sha256 of the template, the
settings and the xatlas version); an existing file with the right key is kept as it is, a stale
one is rebuilt. Written atomically, with a manifest beside it.
"""

from __future__ import annotations

from pathlib import Path

from uravatar.appearance.uv_atlas import UVAtlasSettings, atlas_texels, cached_uv_atlas
from uravatar.geometry.head_template import head_template
from uravatar.io.manifest import StageRun
from uravatar.steps._common import add_template_arguments, base_parser, run_cli, start_single_threaded

STAGE = "uv_atlas"


def main(argv: list[str] | None = None) -> None:
    parser = base_parser(__doc__)
    add_template_arguments(parser)
    parser.add_argument(
        "--size",
        type=int,
        required=True,
        help="texels per side of the UV maps (the scale preset's texture_size)",
    )
    parser.add_argument("--out", type=Path, required=True, help="the atlas .npz")
    parser.add_argument("--manifest", type=Path, required=True)
    args = parser.parse_args(argv)
    log = start_single_threaded(args, STAGE)

    name = f"{args.template_columns}x{args.template_rows}x{args.eye_segments}"
    settings = UVAtlasSettings(size=args.size)
    run = StageRun(
        stage=STAGE,
        subject=name,
        params={
            "template": [args.template_columns, args.template_rows, args.eye_segments],
            "settings": settings,
        },
    )
    template = head_template(args.template_columns, args.template_rows, args.eye_segments)
    atlas = cached_uv_atlas(
        args.out, template.vertices, template.faces, template.rig.weld, template.face_material, settings
    )
    covered = atlas_texels(atlas).covered
    run.figures.update(
        atlas_vertices=int(len(atlas.uv)),
        charted_faces=int(len(atlas.face_ids)),
        template_faces=int(len(template.faces)),
        chart_fraction=float(covered.mean()),
        atlas_key=atlas.key,
    )
    run.add_output("atlas", args.out)
    run.write(args.manifest)
    log.info(
        "wrote %s: %d of %d faces charted, %.1f%% of %d² texels in charts",
        args.out,
        len(atlas.face_ids),
        len(template.faces),
        100 * covered.mean(),
        args.size,
    )


if __name__ == "__main__":
    run_cli(main)
