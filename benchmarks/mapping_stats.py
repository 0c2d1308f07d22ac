"""Mapping on a phantom withdrawal with the offline SIFT matcher, and the calibration of its threshold:
RANSAC inliers of neighbouring frames (by gap) against frames of unrelated places.

    python benchmarks/mapping_stats.py
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import report  # noqa: E402


def main(frames_per_phase: int = 300, size: int = 256) -> None:  # the demo's phantom
    from colonmapper.data import open_sequence
    from colonmapper.mapping import MapperConfig, SiftMatcher, build_map
    from colonmapper.phantom import generate

    tmp = Path(tempfile.mkdtemp())
    generate(
        {
            "explorations": 1,
            "image_size": size,
            "frames_per_phase": frames_per_phase,
            "reject": {"count": 0, "seed_offset": 1000},
        },
        tmp / "p",
        overwrite=True,
    )
    e = tmp / "p" / "exploration_00"
    seq = open_sequence(e, frames=f"{frames_per_phase}:{2 * frames_per_phase}")
    matcher = SiftMatcher(cv2.imread(str(e / "mask.png"), 0))
    imgs = {int(f): img for f, img in seq}
    ids = sorted(imgs)
    calib = []
    for gap in (1, 2, 3, 5):
        v = [matcher(imgs[ids[i]], imgs[ids[i + gap]]) for i in range(0, len(ids) - gap, 4)]
        calib.append(
            {"pair": f"gap {gap}", "median_inliers": float(np.median(v)), "p10_inliers": float(np.percentile(v, 10))}
        )
    # unrelated = no common tissue by ground truth (phantom coverage), not merely far apart in time
    from colonmapper.phantom import covisibility, load_coverage

    cov_ids, occ = load_coverage(e, min_fraction=0.001)
    row = {int(f): i for i, f in enumerate(cov_ids)}
    rng = np.random.default_rng(0)
    far = []
    while len(far) < 200:
        a, b = (ids[i] for i in rng.choice(len(ids), 2, replace=False))
        if occ[row[a]].any() and occ[row[b]].any() and covisibility(occ[[row[a]]], occ[[row[b]]])[0, 0] == 0:
            far.append(matcher(imgs[a], imgs[b]))
    calib.append(
        {
            "pair": "unrelated (no common tissue)",
            "median_inliers": float(np.median(far)),
            "p10_inliers": float(np.percentile(far, 10)),
            "p99_inliers": float(np.percentile(far, 99)),
            "max_inliers": float(np.max(far)),
        }
    )
    desc = np.tile(np.array([1.0, 0.0], np.float32), (len(seq), 1))  # descriptor skipping at its limit (n_skip)
    # the demo's settings: every frame matched (n_skip=0), threshold 10 inliers at 256 px
    _, stats = build_map(
        seq, desc, matcher, MapperConfig(s_skip=0.92, n_skip=0, min_matches=10), "0" * 16, seq.labels()
    )
    rows = calib + [
        {
            "pair": "map",
            **{
                k: stats[k] for k in ("nodes", "images_per_node_mean", "discarded_nodes", "frames", "frames_per_second")
            },
            "regions": ",".join(stats["regions"]),
            "regions_of_images": ",".join(stats["regions_of_images"]),
        }
    ]
    report("mapping_stats", rows)


if __name__ == "__main__":
    main()
