"""The anatomical phantom's realism report: what phantom version 2 draws and renders, beside its sources.

Measures on the version-2 suite cohort (conf/suite.yaml cohort.v2, geometry only) the fold heights per segment
as the rendered wall has them, the colon's length and acute flexures, the Boston scores, distension, mobility and
patient positions the examinations drew; renders one patient in both versions (both explorations) for a contact
sheet of the same places and SIFT keypoints per frame; and reconstructs a version-2 withdrawal with COLMAP (its
registered share). Writes benchmarks/results/phantom_realism.json, docs/phantom.md and its images.

    python benchmarks/phantom_realism.py [--no-colmap]
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, report  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "phantom.md"
IMAGES = ROOT / "docs" / "phantom"
RESULT = Path(__file__).resolve().parent / "results" / "phantom_realism.json"


def measured_fold_heights(seed: int, exam: int) -> tuple[dict[str, list[float]], dict]:
    """Per segment, each fold's height as the examined wall has it: the radius beside the fold minus the radius at
    its crest, at its middle."""
    from colonmapper.phantom import SEGMENTS, examination_of

    colon, _, _, _, _, record = examination_of(seed, exam)
    out: dict[str, list[float]] = {}
    for f in colon.folds:
        if f.half_span > 1.5:  # a rectal valve, reported apart
            continue
        s = np.array([f.s - 6 * f.half_thickness, f.s + 6 * f.half_thickness])
        theta = np.full(2, f.theta)
        outside = float(np.max(colon.wall_radius(s, theta)))
        crest_s = f.s + np.linspace(-f.half_thickness, f.half_thickness, 9)
        crest = float(np.min(colon.wall_radius(crest_s, np.full(9, f.theta))))
        out.setdefault(SEGMENTS[int(colon.region_of(f.s))], []).append(outside - crest)
    return out, record


def acute_flexures(centre: np.ndarray, ds: float, half_window_mm: float, min_gap_mm: float = 90.0) -> int:
    """Bends where the centreline turns by more than 90 degrees between ``half_window_mm`` before and after (the
    limbs of an acute-angle flexure), counted once per ``min_gap_mm``."""
    k = int(half_window_mm / ds)
    t = np.gradient(centre, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    acute = np.flatnonzero(np.sum(t[: -2 * k] * t[2 * k :], axis=1) < 0) + k
    return int(np.sum(np.diff(np.r_[-1e9, acute * ds]) >= min_gap_mm))


def anatomy_rows(seeds: list[int]) -> tuple[list[dict], list[dict], dict]:
    from colonmapper.phantom import FOLD_HEIGHT, KHASHAB_FLEXURES, TOTAL_LENGTH, make_anatomical_patient

    per_patient, exams = [], []
    heights: dict[str, list[float]] = {}
    for seed in seeds:
        for e in (0, 1):
            h, rec = measured_fold_heights(seed, e)
            for k, v in h.items():
                heights.setdefault(k, []).extend(v)
            ex = rec["examination"]
            exams.append({"patient": seed, "exploration": e, "position": ex["position"], **ex["boston"],
                          "boston_total": ex["boston_total"],
                          "distension_mean": round(float(np.mean(list(ex["distension"].values()))), 3),
                          "transverse_sag_mm": ex["transverse_sag_mm"], "sigmoid_shift_mm": ex["sigmoid_shift_mm"],
                          "fluid_pools": len(ex["fluid_pools_mm"])})  # fmt: skip
        an = rec["anatomy"]
        p = make_anatomical_patient(seed)
        per_patient.append({"patient": seed, "length_mm": an["length_mm"], **an["segment_lengths_mm"],
                            "acute_flexures": len(an["acute_flexures_mm"]),
                            "acute_flexures_75mm": acute_flexures(p.centre, p.ds, 75.0),
                            "folds": sum(len(v) for v in an["fold_heights_mm"].values()),
                            "landmarks": ", ".join(sorted({m["kind"] for m in an["landmarks"]}))})  # fmt: skip
    fold_rows = []
    for seg in ("cecum", "ascending", "transverse", "descending", "sigmoid"):
        v = np.array(heights.get(seg, []))
        src = FOLD_HEIGHT[seg]
        fold_rows.append({"segment": seg, "folds": int(len(v)), "measured_mean_mm": float(v.mean()) if len(v) else None,
                          "measured_sd_mm": float(v.std()) if len(v) else None, "source_mean_mm": src[0],
                          "source_sd_mm": src[1],
                          "source": "Thompson 2016" if seg in ("ascending", "transverse", "descending") else
                          "nearest measured segment"})  # fmt: skip
    lengths = np.array([r["length_mm"] for r in per_patient])
    flex = np.array([r["acute_flexures"] for r in per_patient])
    flex75 = np.array([r["acute_flexures_75mm"] for r in per_patient])
    totals = np.array([r["boston_total"] for r in exams])
    summary = {
        "length_mm": [float(lengths.mean()), float(lengths.std())], "length_source_mm": list(TOTAL_LENGTH[:2]),
        "acute_flexures": [float(flex.mean()), float(flex.std())],
        "acute_flexures_source_per_m": KHASHAB_FLEXURES,
        "acute_flexures_per_m": float((flex / (lengths / 1000)).mean()),
        "acute_flexures_75mm": [float(flex75.mean()), float(flex75.std())],
        "acute_flexures_75mm_per_m": float((flex75 / (lengths / 1000)).mean()),
        "boston_total": [float(totals.mean()), float(totals.std())], "boston_source": [6.0, 1.6],
        "distension_range": [float(min(r["distension_mean"] for r in exams)),
                             float(max(r["distension_mean"] for r in exams))],
        "positions": {str(p): sum(r["position"] == p for r in exams) for p in sorted({r["position"] for r in exams})},
    }  # fmt: skip
    return fold_rows, per_patient, {"exams": exams, **summary}


def render_pair(version: int, out: Path, frames_per_phase: int) -> Path:
    from colonmapper.phantom import generate

    generate({"version": version, "patient": {"seed": 7}, "image_size": 256, "frames_per_phase": frames_per_phase,
              "explorations": 2, "reject": {"count": 0, "seed_offset": 1000}, "workers": 2}, out, overwrite=True)  # fmt: skip
    return out


def _withdrawal(folder: Path) -> list[tuple[int, float]]:
    rows = csv.DictReader((folder / "nuisances.csv").open())
    return [(int(r["frame"]), float(r["s_mm"])) for r in rows if r["phase"] == "withdrawal"]


def contact_sheet(v1: Path, v2: Path, out_png: Path, places: int = 6) -> list[float]:
    """Rows: version 1 exploration 0 / 1, version 2 exploration 0 / 1; columns: the same arc length (a withdrawal
    frame of exploration 0 and the nearest one of exploration 1), labelled by segment."""
    thumb = 160
    columns, where = [], []
    w1 = _withdrawal(v1 / "exploration_00")
    picks = [w1[i] for i in np.linspace(3, len(w1) - len(w1) // 8, places).astype(int)]
    for _, s_mm in picks:
        tiles = []
        for root in (v1, v2):
            for e in (0, 1):
                seq = root / f"exploration_{e:02d}"
                frame, s_found = min(_withdrawal(seq), key=lambda r: abs(r[1] - s_mm * _scale(root, v1)))
                img = cv2.resize(cv2.imread(str(seq / f"{frame:04d}_color.png")), (thumb, thumb), cv2.INTER_AREA)
                cv2.putText(img, f"v{1 if root == v1 else 2} e{e} {s_found:.0f}mm", (4, 14), cv2.FONT_HERSHEY_SIMPLEX,
                            0.4, (255, 255, 255), 1, cv2.LINE_AA)  # fmt: skip
                tiles.append(img)
        columns.append(np.concatenate(tiles, 0))
        where.append(round(s_mm, 1))
    out_png.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out_png), np.concatenate(columns, 1), [cv2.IMWRITE_JPEG_QUALITY, 90])
    return where


def _scale(root: Path, v1: Path) -> float:
    """Version 2's colon has its own length: the same place is the same fraction of it."""
    if root == v1:
        return 1.0
    l1 = json.loads((v1 / "exploration_00" / "phantom.json").read_text())["length_mm"]
    l2 = json.loads((root / "exploration_00" / "phantom.json").read_text())["length_mm"]
    return l2 / l1


def sift_counts(folder: Path, step: int = 4) -> dict:
    sift = cv2.SIFT_create()
    mask = cv2.imread(str(folder / "mask.png"), cv2.IMREAD_GRAYSCALE)
    counts = [len(sift.detect(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE), mask))
              for p in sorted(folder.glob("*_color.png"))[::step]]  # fmt: skip
    return {"frames": len(counts), "median": float(np.median(counts)), "p10": float(np.percentile(counts, 10)),
            "p90": float(np.percentile(counts, 90))}  # fmt: skip


def colmap_share(tmp: Path, frames_per_phase: int = 300) -> dict:
    """COLMAP on a version-2 withdrawal as `colonmapper covis` runs it: the share of its frames registered."""
    from colonmapper.colmap_covis import default_conf as covis_default
    from colonmapper.colmap_covis import reconstruct_all
    from colonmapper.phantom import generate

    generate({"version": 2, "patient": {"seed": 7}, "image_size": 256, "frames_per_phase": frames_per_phase,
              "explorations": 1, "reject": {"count": 0, "seed_offset": 1000}, "workers": 2}, tmp / "p", overwrite=True)  # fmt: skip
    rows = reconstruct_all([str(tmp / "p" / "exploration_00")], tmp / "covis", {**covis_default, "device": "cpu"},
                           frames=f"{frames_per_phase}:{2 * frames_per_phase}", workers=1, resume=False)  # fmt: skip
    row = rows[0]
    return {"frames": frames_per_phase, "registered": int(row.get("registered", 0)),
            "share": float(row.get("registered", 0)) / frames_per_phase, "models": row.get("clusters"),
            "seconds": row.get("seconds")}  # fmt: skip


def write_doc(fold_rows, per_patient, summary, sift, colmap, sheet_places) -> None:
    from colonmapper.phantom import factor_table

    def tab(rows: list[dict]) -> list[str]:
        keys = list(dict.fromkeys(k for r in rows for k in r))
        fmt = lambda v: (
            (f"{v:.0f}" if abs(v) >= 100 else f"{v:.3g}") if isinstance(v, float) else ("" if v is None else str(v))
        )  # noqa: E731
        return ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)] + [
            "| " + " | ".join(fmt(r.get(k)) for k in keys) + " |" for r in rows
        ]

    lines = [
        "# The anatomical phantom (phantom version 2)",
        "",
        "<!-- generated by `python benchmarks/phantom_realism.py`: do not edit by hand -->",
        "",
        "`phantom.version=2` (`colonmapper phantom version=2`, `demo phantom_version=2`, `suite cohort.phantom_version=2`,",
        "`pretrain phantom.version=2`) renders a colon specified from anatomy and endoscopy: places told apart by their",
        "folds, vessels and landmarks, and two explorations of one patient that differ as two colonoscopies do. Version",
        "1 (the texture phantom) stays as it was, byte for byte (tests/test_phantom_v2.py). The generator is frozen: a",
        "test pins a small render's digest, and a change to it is a new version, with every measurement redone.",
        "",
        f"Measured {summary['date']} on {summary['machine']}.",
        "",
        "## What it draws, and from which source",
        "",
        *tab(factor_table()),
        "",
        "## Fold heights as the rendered wall has them (both examinations of the version-2 cohort)",
        "",
        *tab(fold_rows),
        "",
        "The measured heights are the wall's: after each examination's distension and each fold's own variability,",
        "and with a fold capped at 60 % of the lumen, so the ascending colon's tallest folds are lower than drawn.",
        "",
        "## Length, flexures, landmarks per patient",
        "",
        *tab(per_patient),
        "",
        f"Length {summary['length_mm'][0]:.0f} +- {summary['length_mm'][1]:.0f} mm (source: "
        f"{summary['length_source_mm'][0]:.0f} +- {summary['length_source_mm'][1]:.0f}); acute flexures "
        f"{summary['acute_flexures'][0]:.1f} +- {summary['acute_flexures'][1]:.1f} per colon turning over 90 degrees"
        f" within 40 mm each side ({summary['acute_flexures_per_m']:.1f} per metre), "
        f"{summary['acute_flexures_75mm'][0]:.1f} +- {summary['acute_flexures_75mm'][1]:.1f} within 75 mm each side "
        f"({summary['acute_flexures_75mm_per_m']:.1f} per metre); the source: "
        f"{summary['acute_flexures_source_per_m']:.1f} per metre (Khashab 2009, CT colonography, which names no",
        "window). Fewer than the source: bends tighter than 1.15 lumen radii are smoothed so the tube never folds",
        "through itself, which opens some drawn loops to less than 90 degrees; version 2 keeps this (its generator",
        "is frozen) and a later version can draw tighter flexures with a finer mesh.",
        "",
        "## Examinations: preparation, distension, mobility, position",
        "",
        *tab(summary["exams"]),
        "",
        f"Boston total {summary['boston_total'][0]:.1f} +- {summary['boston_total'][1]:.1f} (source 6.0 +- 1.6, Lai"
        f" 2009); mean distension from {summary['distension_range'][0]:.2f} to {summary['distension_range'][1]:.2f};"
        f" positions {summary['positions']}.",
        "",
        "## The same places in both explorations, version 1 beside version 2",
        "",
        "Rows: version 1 exploration 0 and 1, version 2 exploration 0 and 1 (patient seed 7); columns: withdrawal",
        f"frames at the same fraction of the colon ({', '.join(f'{p:.0f}' for p in sheet_places)} mm of version 1).",
        "",
        "![contact sheet](phantom/contact_sheet.jpg)",
        "",
        "## Features and reconstruction",
        "",
        *tab([{"version": v, **sift[v]} for v in sorted(sift)]),
        "",
        "SIFT keypoints per 256 px frame inside the endoscope mask (every fourth frame of both explorations).",
        "",
    ]
    if colmap:
        lines += [
            f"COLMAP (`colonmapper covis`, sequential matching) registered {colmap['registered']} of"
            f" {colmap['frames']} frames of a version-2 withdrawal ({100 * colmap['share']:.0f} %) in"
            f" {colmap['models']} model(s).",
            "",
        ]
    DOC.write_text("\n".join(lines))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--no-colmap",
        action="store_true",
        help="skip the COLMAP reconstruction (minutes): the last run's stays when its generator is this one",
    )
    args = parser.parse_args()
    from colonmapper.conf import load_conf

    v2 = load_conf("suite", "cohort")["v2"]
    seeds = list(v2["test_seeds"]) + list(v2["val_seeds"])
    fold_rows, per_patient, summary = anatomy_rows(seeds)
    tmp = Path(tempfile.mkdtemp())
    r1 = render_pair(1, tmp / "v1", 80)
    r2 = render_pair(2, tmp / "v2", 80)
    places = contact_sheet(r1, r2, IMAGES / "contact_sheet.jpg")
    sift = {}
    for v, root in ((1, r1), (2, r2)):
        counts = [sift_counts(root / f"exploration_{e:02d}") for e in (0, 1)]
        sift[v] = {k: float(np.mean([c[k] for c in counts])) for k in counts[0]}
    from colonmapper.phantom import generator_fingerprint

    generator = generator_fingerprint(2)
    colmap = None if args.no_colmap else {**colmap_share(tmp / "colmap"), "generator": generator}
    if colmap is None:  # the last run's reconstruction, when it was of this very generator
        old = json.loads(RESULT.read_text()) if RESULT.is_file() else {}
        colmap = old.get("colmap") if (old.get("colmap") or {}).get("generator") == generator else None
    summary.update(date=__import__("datetime").date.today().isoformat(), machine=machine())
    write_doc(fold_rows, per_patient, summary, sift, colmap, places)
    report("phantom_realism", fold_rows, {"patients": per_patient, "summary": summary, "sift": sift, "colmap": colmap})


if __name__ == "__main__":
    main()
