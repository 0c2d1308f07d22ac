"""Phantom rendering speed, files included, on both cores; the bare Embree ray cast of one frame as reference.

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
    for size, frames, target in ((256, 200, 10.0), (128, 300, 30.0)):
        tmp = Path(tempfile.mkdtemp())
        t0 = time.perf_counter()
        s = generate(
            {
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
                "image_size": size,
                "frames": seq["frames"],
                "seconds": seq["seconds"],
                "frames_per_s": fps,
                "target_frames_per_s": target,
                "meets_target": fps >= target,
                "wall_incl_setup_s": wall,
            }
        )
    report("phantom_speed", rows)


if __name__ == "__main__":
    main()
