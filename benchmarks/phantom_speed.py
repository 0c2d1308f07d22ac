"""Phantom rendering speed, files included, on both cores, for both phantom versions in one run (the anatomical
phantom's frames against the texture phantom's, same sizes): per frame with the scene's set-up, and per frame after
it (the slope between a short and a long exploration: the set-up is paid once per exploration).

python benchmarks/phantom_speed.py
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import report  # noqa: E402


def _render(version: int, size: int, frames: int) -> float:
    """Seconds to render one exploration of ``frames`` frames (its scene's set-up in every worker included)."""
    from colonmapper.phantom import generate

    tmp = Path(tempfile.mkdtemp())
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
    return float(s["sequences"][0]["seconds"])


def main() -> None:
    rows = []
    for version, size, frames, target in (
        (1, 256, 200, 10.0),
        (2, 256, 200, 5.0),
        (1, 128, 300, 30.0),
        (2, 128, 300, 15.0),
    ):
        secs = _render(version, size, frames)
        short = _render(version, size, frames // 4)
        # per frame once the scene is set up: the slope between a short and a long exploration
        marginal = (secs - short) / (frames - frames // 4)
        rows.append(
            {
                "version": version,
                "image_size": size,
                "frames": frames,
                "seconds": secs,
                "frames_per_s": frames / secs,
                "target_frames_per_s": target,
                "meets_target": frames / secs >= target,
                "setup_s": secs - marginal * frames,
                "ms_per_frame_after_setup": 1000 * marginal,
            }
        )
    for r in rows:  # version 2 against version 1 at the same size: the bar is within 2x per frame
        v1 = next(x for x in rows if x["version"] == 1 and x["image_size"] == r["image_size"])
        r["seconds_per_frame_vs_v1"] = v1["frames_per_s"] / r["frames_per_s"]
        r["after_setup_vs_v1"] = r["ms_per_frame_after_setup"] / v1["ms_per_frame_after_setup"]
    report("phantom_speed", rows)


if __name__ == "__main__":
    main()
