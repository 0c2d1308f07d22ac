"""What tells one place of the phantom's colon from another, and what a descriptor picks up of it.

The issue's question: does the phantom lack what real colons give a descriptor (distinct vessel patterns or folds
per place)? Two measurements on the validation patients (``--split test``: the test patients):

1. Content, no network. Along each patient's colon, 20 mm windows of the texture atlas (what a frame sees of the
   wall) and of the geometry: mean albedo, fine contrast, vessel and spot coverage, radius, fold depth. Each
   statistic's spread between windows of one segment (coefficient of variation), and how regular the haustral
   folds are (spread of their spacing over its mean). A statistic that varies little inside a segment cannot tell
   that segment's places apart; only the arrangement of the texture (which the descriptor must learn to key on)
   can.
2. Descriptor. For each model, cross-exploration retrieval (every 2nd withdrawal frame of exploration 1 against
   every 2nd frame of exploration 0, the suite's cross benchmark): how often the top-1 frame is a true positive
   (overlap >= 0.5), how often it lies in the query's segment, the place rate given the segment right, and the rate
   a random frame of the right segment would give. The mean similarity to positives, to other frames of the same
   segment and to other segments.

    python experiments/phantom_content/place_content.py [--checkpoints phantom,untrained] [--input-size 160] [--split test]
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import report  # noqa: E402
from nuisance import model_arguments, open_model  # noqa: E402

from colonmapper.data import open_sequence, read_labels  # noqa: E402
from colonmapper.models import global_descriptors  # noqa: E402
from colonmapper.phantom import (  # noqa: E402  # noqa: E402
    SEGMENTS,
    bake_atlas,  # noqa: E402
    covisibility,
    load_coverage,
    make_patient,
)
from colonmapper.suite import default_conf, prepare_cohort  # noqa: E402

WINDOW_MM = 20.0  # about the stretch of wall one frame sees at the phantom's 256 px, 110 degree camera
OVERLAP = 0.5  # the suite's retrieval positive


def content_rows(seed: int) -> list[dict]:
    """Per segment: the coefficient of variation, between 20 mm windows, of what the wall shows there."""
    patient = make_patient(seed)
    atlas = bake_atlas(np.random.default_rng([seed, 1]), patient.length)
    rows_per_window = int(WINDOW_MM / atlas.ds)
    n_win = atlas.shape[0] // rows_per_window
    cut = n_win * rows_per_window

    def per_window(layer: np.ndarray, fn) -> np.ndarray:
        return np.array([fn(w) for w in layer[:cut].reshape(n_win, rows_per_window, -1)])

    fine = atlas.fbm - np.roll(atlas.fbm, 1, axis=1)  # horizontal differences: the SIFT-scale contrast
    stats = {
        "albedo mean": per_window(atlas.fbm, np.mean) + 1.0,  # fbm in [-1, 1]: the albedo is affine in it
        "fine contrast": per_window(fine, np.std),
        "vessel cover": per_window(atlas.vessels, lambda w: float((w > 0.5).mean())),
        "spot cover": per_window(atlas.spots, lambda w: float((w > 0.2).mean())),
    }
    centre_s = (np.arange(n_win) + 0.5) * WINDOW_MM
    stats["radius"] = np.interp(centre_s, patient.s, patient.radius)
    stats["fold depth"] = np.interp(centre_s, patient.s, patient.fold_depth)
    region = np.clip(np.searchsorted(patient.boundaries, centre_s, side="right") - 1, 0, len(SEGMENTS) - 1)
    rows = []
    for r, name in enumerate(SEGMENTS):
        sel = region == r
        if sel.sum() < 3:
            continue
        row = {"patient": seed, "segment": name, "windows": int(sel.sum())}
        for key, v in stats.items():
            row[f"CV {key}"] = float(np.std(v[sel]) / max(abs(np.mean(v[sel])), 1e-9))
        rows.append(row)
    return rows


def fold_regularity(seed: int) -> float:
    """Spread of the spacing between haustral fold ridges over its mean (0: perfectly periodic)."""
    p = make_patient(seed)
    f = p.fold_phase
    ridge = np.flatnonzero((f[1:-1] > f[:-2]) & (f[1:-1] >= f[2:]) & (f[1:-1] > 0.5)) + 1
    gaps = np.diff(p.s[ridge])
    return float(np.std(gaps) / np.mean(gaps))


def cross_arrays(patient, frames_per_phase: int, step: int = 2) -> dict:
    """Queries (exploration 1 withdrawal), database (exploration 0), their images, labels and overlaps."""
    out = {}
    for e, frames in ((1, np.arange(frames_per_phase, 2 * frames_per_phase, step)),
                      (0, np.arange(0, 2 * frames_per_phase, step))):  # fmt: skip
        root = patient.exploration(e)
        seq = open_sequence(root)
        ids, occ = load_coverage(root, min_fraction=0.001)
        pos = {int(f): i for i, f in enumerate(ids)}
        labels = read_labels(root / "labels.csv")
        out[e] = {
            "images": np.stack([seq.read(int(f)) for f in frames]).astype(np.float32) / 255.0,
            "labels": np.array([labels.get(int(f), "none") for f in frames]),
            "occ": occ[[pos[int(f)] for f in frames]],
        }
    out["overlap"] = covisibility(out[1]["occ"], out[0]["occ"])
    return out


def descriptor_row(model, data: list[dict]) -> dict:
    """Cross top-1 place and segment rates, pooled over the patients' queries with a positive."""
    place, segment, chance, s_pos, s_seg, s_other = [], [], [], [], [], []
    for d in data:
        q, db = global_descriptors(model, d[1]["images"]), global_descriptors(model, d[0]["images"])
        sim = q @ db.T
        positive = d["overlap"] >= OVERLAP
        same_seg = d[1]["labels"][:, None] == d[0]["labels"][None, :]
        has = positive.any(1) & (d[1]["labels"] != "none")
        top = sim.argmax(1)
        rows = np.flatnonzero(has)
        place += positive[rows, top[rows]].tolist()
        segment += same_seg[rows, top[rows]].tolist()
        chance += ((positive[rows] & same_seg[rows]).sum(1) / np.maximum(same_seg[rows].sum(1), 1)).tolist()
        other_place = same_seg & (d["overlap"] == 0)
        for i in rows:
            s_pos.append(sim[i, positive[i]].mean())
            if other_place[i].any():
                s_seg.append(sim[i, other_place[i]].mean())
            if (~same_seg[i]).any():
                s_other.append(sim[i, ~same_seg[i]].mean())
    place_rate, segment_rate = float(np.mean(place)), float(np.mean(segment))
    return {
        "queries": len(place),
        "top-1 place": place_rate,
        "top-1 segment": segment_rate,
        "place given segment": float(np.mean(np.array(place)[np.array(segment)])) if any(segment) else 0.0,
        "random frame of the segment": float(np.mean(chance)),
        "sim positive": float(np.mean(s_pos)),
        "sim same segment, no overlap": float(np.mean(s_seg)),
        "sim other segment": float(np.mean(s_other)),
    }


def main() -> None:
    args = model_arguments(__doc__, "place_content")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    conf = {**default_conf, "split": args.split}
    patients = prepare_cohort(conf)  # the split's patients
    seeds = [p.seed for p in patients]
    content = [r for s in seeds for r in content_rows(s)]
    keys = [k for k in content[0] if k.startswith("CV")]
    content_mean = {k: float(np.mean([r[k] for r in content])) for k in keys}
    folds = {str(s): fold_regularity(s) for s in seeds}
    data = [cross_arrays(p, int(conf["cohort"]["frames_per_phase"])) for p in patients]
    ckpts = args.checkpoints.split(",")
    names = args.names.split(",") if args.names else ckpts
    rows = [{"model": n, **descriptor_row(open_model(c, args.input_size), data)} for c, n in zip(ckpts, names)]
    print("content: coefficient of variation between 20 mm windows of one segment (mean over segments, patients)")
    for k, v in content_mean.items():
        print(f"  {k}: {v:.3f}")
    print("haustral fold spacing, std / mean: " + ", ".join(f"{s}: {v:.3f}" for s, v in folds.items()))
    report(
        args.name,
        rows,
        {
            "split": args.split,
            "seeds": seeds,
            "input_size": args.input_size,
            "window_mm": WINDOW_MM,
            "content_cv_mean": content_mean,
            "content": content,
            "fold_spacing_cv": folds,
            "command": " ".join(["python experiments/phantom_content/place_content.py", *sys.argv[1:]]),
        },
    )


if __name__ == "__main__":
    main()
