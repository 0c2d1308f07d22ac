"""COLMAP covisibility on the phantom: pair precision against ground truth, registered fraction, clusters,
seconds per 100 frames at 256 px on this machine.

    python benchmarks/covis_quality.py [--frames 700:800]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import report  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--snippets", default="700:800,950:1050,100:200")
    args = ap.parse_args()
    from colonmapper.colmap_covis import default_conf, reconstruct_sequence
    from colonmapper.phantom import generate

    rows = []
    for snip in args.snippets.split(","):
        tmp = Path(tempfile.mkdtemp())
        generate(
            {
                "explorations": 1,
                "image_size": 256,
                "frames_per_phase": 600,
                "frames": snip,
                "reject": {"count": 0, "seed_offset": 1000},
            },
            tmp / "p",
            overwrite=True,
        )
        r = reconstruct_sequence(str(tmp / "p" / "exploration_00"), str(tmp / "covis"), dict(default_conf))
        a, b = map(int, snip.split(":"))
        rows.append(
            {
                "frames": snip,
                "phase": "entry" if b <= 600 else "withdrawal",
                "registered_fraction": r["registered_fraction"],
                "clusters": r["clusters"],
                "pairs": r["pairs"],
                "pair_precision": r["pair_precision"],
                "pair_recall": r["pair_recall"],
                "seconds_per_100_frames": r["seconds"] * 100 / (b - a),
                "meets_precision_0.98": r["pair_precision"] >= 0.98,
                "meets_60s_per_100": r["seconds"] * 100 / (b - a) <= 60,
            }
        )
    report("covis_quality", rows)


if __name__ == "__main__":
    main()
