"""How close COLMAP's OPENCV_FISHEYE comes to a Scaramuzza calibration, and what the camera does to COLMAP.

1. Fit error (worst pixel, inside the field of view) of the OPENCV_FISHEYE camera fitted to C3VD's published
   colonoscope calibration (the values in C3VD's ``exampleDataLoader.py``) and to the phantom's equidistant
   fisheye written as a C3VD calibration file.
2. COLMAP on a phantom snippet with the exact camera (``intrinsics.json``), with that C3VD-format file
   (``calibration=FILE``, the fitted camera) and with no calibration (COLMAP estimates SIMPLE_RADIAL).

    python benchmarks/camera_models.py [--frames 700:760]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import numpy as np  # noqa: E402
from _common import report  # noqa: E402

from colonmapper.colmap_covis import default_conf, reconstruct_sequence  # noqa: E402
from colonmapper.data import (
    project_opencv_fisheye,
    read_calibration,  # noqa: E402
    scaramuzza_from_equidistant,
    scaramuzza_intrinsics,
    write_c3vd_calibration,
)
from colonmapper.phantom import generate  # noqa: E402

#: C3VD's colonoscope (Olympus CF-HQ190L) as its example loader lists it: width height cx cy a0 a2 a3 a4 c d e.
C3VD_CFHQ190L = [
    1350,
    1080,
    678.544839263292,
    542.975887548343,
    769.243600037458,
    -0.000812770624150226,
    6.25674244578925e-07,
    -1.19662182144280e-09,
    0.999986882249990,
    0.00288273829525059,
    -0.00296316513429569,
]


def phantom_error(fitted: list[float], true: dict) -> float:
    """Worst pixel distance between the phantom's true camera and a fitted OPENCV_FISHEYE over its FOV."""
    from colonmapper.phantom import pixel_rays, project

    rays, valid = pixel_rays(true)
    r = rays[valid].astype(np.float64)
    return float(np.max(np.linalg.norm(project_opencv_fisheye(fitted, r) - project(true, r), axis=1)))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", default="700:760")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp())
    generate(
        {
            "explorations": 1,
            "image_size": 256,
            "frames_per_phase": 600,
            "frames": args.frames,
            "reject": {"count": 0, "seed_offset": 1000},
        },
        tmp / "p",
        overwrite=True,
    )
    seq_dir = tmp / "p" / "exploration_00"
    true = read_calibration(seq_dir / "intrinsics.json")
    c3vd = scaramuzza_intrinsics(C3VD_CFHQ190L, source="C3VD cfhq190l")
    as_c3vd = scaramuzza_from_equidistant(
        true["fx"], true["width"], true["height"], true["cx"], true["cy"], true["fov_deg"]
    )
    (tmp / "calib").mkdir()  # not beside the sequence, where it would be found without being asked for
    calib = write_c3vd_calibration(tmp / "calib" / "phantom_omnidirectional_values.txt", as_c3vd)
    fitted = read_calibration(calib)
    fits = [
        {
            "camera": "C3VD CF-HQ190L (1350x1080)",
            "fit_error_px": c3vd["colmap_fit_error_px"],
            "focal_px": c3vd["colmap_params"][1],
            "k1": c3vd["colmap_params"][4],
        },
        {
            "camera": "phantom fisheye as a C3VD file (256x256)",
            "fit_error_px": fitted["colmap_fit_error_px"],
            "focal_px": fitted["colmap_params"][1],
            "k1": fitted["colmap_params"][4],
            "error_vs_true_camera_px": phantom_error(fitted["colmap_params"], true),
            "true_focal_px": true["fx"],
        },
    ]
    rows = []
    bare = tmp / "bare"  # the same frames without intrinsics.json: what a C3VD download looks like
    shutil.copytree(seq_dir, bare)
    (bare / "intrinsics.json").unlink()
    for name, path, calibration in (
        ("exact (intrinsics.json)", seq_dir, None),
        ("C3VD-format file, fitted OPENCV_FISHEYE", bare, str(calib)),
        ("none: COLMAP estimates SIMPLE_RADIAL", bare, None),
    ):
        conf = {**default_conf, "calibration": calibration, "deterministic": True}
        r = reconstruct_sequence(str(path), str(tmp / "covis" / name.split()[0]), conf)
        rows.append(
            {
                "camera": name,
                "registered_fraction": r.get("registered_fraction"),
                "clusters": r.get("clusters"),
                "pairs": r.get("pairs"),
                "pair_precision": r.get("pair_precision"),
                "pair_recall": r.get("pair_recall"),
                "seconds": r["seconds"],
                "error": r.get("error"),
            }
        )
    report("camera_models", rows, {"fits": fits, "frames": args.frames})
    for f in fits:
        print(f)


if __name__ == "__main__":
    main()
