"""Step: import a Goliath phone head capture (`…--iPhone/Heads/`) as a capture bundle.

    python -m uravatar.steps.import_goliath_phone --heads /data/m--…--iPhone/Heads \
        --subject S --out results/imports/S/capture [--segments NeutralScan,Expression]

Writes <out>/capture.json (kind phone_frames), <out>/frames/, <out>/landmarks.npz and
<out>/masks.npz when the capture has them, <out>/source_frames.csv and <out>/manifest.json;
the folder appears atomically. The layout assumptions are in
uravatar.capture.goliath_phone.GOLIATH_PHONE.
"""

from __future__ import annotations

from pathlib import Path

from uravatar.capture.goliath_phone import DEFAULT_SEGMENTS, GOLIATH_PHONE, STAGE, import_goliath_phone
from uravatar.io.manifest import StageRun
from uravatar.steps._common import base_parser, run_cli, start


def _segments(text: str) -> tuple[str, ...]:
    return tuple(s for s in text.split(",") if s)


def main(argv: list[str] | None = None) -> None:
    parser = base_parser(__doc__)
    parser.add_argument("--heads", type=Path, required=True, help="the Goliath …--iPhone/Heads folder")
    parser.add_argument("--subject", required=True)
    parser.add_argument("--out", type=Path, required=True, help="the bundle folder to write")
    parser.add_argument(
        "--segments",
        type=_segments,
        default=DEFAULT_SEGMENTS,
        help="comma-separated segment folders, in output order (default: " + ",".join(DEFAULT_SEGMENTS) + ")",
    )
    args = parser.parse_args(argv)
    log = start(args, STAGE)
    run = StageRun(
        stage=STAGE,
        subject=args.subject,
        params={"heads": args.heads, "segments": args.segments, "assumptions": GOLIATH_PHONE},
    )
    capture = import_goliath_phone(args.heads, args.out, args.subject, args.segments, run=run)
    for note in capture["goliath"]["notes"]:
        log.warning("%s", note)
    log.info(
        "wrote %s: %d frames from %s",
        args.out,
        capture["frame_count"],
        ", ".join(capture["goliath"]["segments_read"]),
    )


if __name__ == "__main__":
    run_cli(main)
