"""Writes a studio sheet of N synthetic subjects (the corpus size of the paper: 342, 3 held out).

    python scripts/make_studio_sheet.py --subjects 342 --heldout 3 > config/studio_342.tsv

Rows are `studio_0000 ... studio_{N-1}`, seeds 1000 + i, the last `--heldout` rows held out.
Their captures are made lazily by the synth_studio rule when a run needs them, so the sheet
alone is enough to plan (and dry-run) the whole corpus.
"""

from __future__ import annotations

import argparse
import sys


def studio_sheet(subjects: int, heldout: int) -> str:
    if not 0 <= heldout < subjects:
        raise ValueError(f"need 0 <= heldout < subjects, got {heldout} of {subjects}")
    rows = ["subject_id\tsource\tpath\tseed\tsplit"]
    for i in range(subjects):
        rows.append(
            f"studio_{i:04d}\tsynthetic\t\t{1000 + i}\t{'heldout' if i >= subjects - heldout else 'train'}"
        )
    return "\n".join(rows) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--subjects", type=int, default=342)
    parser.add_argument("--heldout", type=int, default=3)
    args = parser.parse_args()
    sys.stdout.write(studio_sheet(args.subjects, args.heldout))


if __name__ == "__main__":
    main()
