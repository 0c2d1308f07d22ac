"""Phantom rendering speed, files included, on both cores, for both phantom versions in one run (the anatomical
phantom's frames against the texture phantom's, same sizes).

python benchmarks/phantom_speed.py
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import report  # noqa: E402


def main() -> None:
    from colonmapper.phantom import generate

    rows = []
    for version, size, frames, target in (
        (1, 256, 200, 10.0),
        (2, 256, 200, 5.0),
        (1, 128, 300, 30.0),
        (2, 128, 300, 15.0),
    ):
        tmp = Path(tempfile.mkdtemp())
        t0 = time.perf_counter()
        s = generate(
            {
                "version": version,
                "explorations": 1,
                "image_size": size,
                "frames_per_phase": frames // 2,
                "reject": {"count": 0, "seed_offset": 1000},
                "workers": 2,
            },
            tmp / "p",
            overwrite=True,
        )
        wall = time.perf_counter() - t0
        seq = s["sequences"][0]
        fps = seq["frames"] / seq["seconds"]
        rows.append(
            {
                "version": version,
                "image_size": size,
                "frames": seq["frames"],
                "seconds": seq["seconds"],
                "frames_per_s": fps,
                "target_frames_per_s": target,
                "meets_target": fps >= target,
                "wall_incl_setup_s": wall,
            }
        )
    for r in rows:  # version 2 against version 1 at the same size: the bar is within 2x
        v1 = next(x for x in rows if x["version"] == 1 and x["image_size"] == r["image_size"])
        r["seconds_per_frame_vs_v1"] = v1["frames_per_s"] / r["frames_per_s"]
    report("phantom_speed", rows)


if __name__ == "__main__":
    main()
