"""``colonmapper live`` on held-out phantom patients: latency and dropped frames of a 50 fps video localized at 1 frame
of 5, for the demo's descriptor (ResNet-18 + GeM, 160 px) and the paper's (ResNet-50 + NetVLAD, 480x640), against the
offline localize's cost per frame measured in the same run; and the map grown while localizing (loop-closure
precision and recall against the phantom's ground truth, nodes against the offline mapper, the real-time factor),
its revisit threshold chosen on the validation patients and measured on the test patients.

    python benchmarks/live.py [--part latency|r50|online ...]
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RESULTS, patient_difference, patient_resamples, report  # noqa: E402

from colonmapper.conf import load_conf  # noqa: E402
from colonmapper.data import open_sequence  # noqa: E402
from colonmapper.evaluation import loop_closure_scores, node_overlap  # noqa: E402
from colonmapper.localization import live, localize_descriptors, loop_edges  # noqa: E402
from colonmapper.mapping import load_map, map_sequence  # noqa: E402
from colonmapper.models import global_descriptors, open_describer  # noqa: E402
from colonmapper.suite import prepare_cohort  # noqa: E402
from colonmapper.thresholds import filter_params, resolve_thresholds  # noqa: E402

VAL, TEST = [450, 451], [500, 501, 502]
MAPPING = {"n_skip": 0, "min_matches": 10}  # the suite's canonical maps: every frame matched, SIFT at 256 px
THRESHOLDS = [6, 8, 10, 12, 15, 20, 25, 30]  # loop.min_matches tried on the validation patients
CANDIDATES = [0, 1, 2, 4]  # loop.candidates tried (one run checks the most; fewer are its checks of lower rank)
RUNS = [(1, 1, 0), (2, 3, 1), (2, 3, 2), (2, 5, 2), (3, 5, 2), (3, 8, 3)]  # (loop.run, window, radius)
RULE_KEYS = ("candidates", "min_matches", "run", "window", "radius")
BASELINE = {"candidates": 0, "run": 1, "window": 1, "radius": 0}  # the filter's answer, one check confirms
MIN_GAP = 10
FILTER = load_conf("filter/default")
SIFT = load_conf("matcher/sift")


def write_video(
    seq_dir: Path, frames: range, path: Path, fps: float = 50.0, size: tuple[int, int] | None = None
) -> Path:
    """An mp4 of phantom frames at ``fps`` (``size`` = (W, H) resizes them)."""
    seq = open_sequence(seq_dir)
    first = seq.read(frames[0])
    w, h = size or (first.shape[1], first.shape[0])
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for k in frames:
        img = cv2.cvtColor(seq.read(k), cv2.COLOR_RGB2BGR)
        out.write(cv2.resize(img, (w, h), interpolation=cv2.INTER_CUBIC) if size else img)
    out.release()
    return path


def offline_ms_per_frame(checkpoint: str, map_path: Path, video: Path, reject: Path, every: int) -> float:
    """The offline path on the same frames: batched description, then the four methods; ms per frame."""
    model = open_describer(checkpoint, "cpu")
    topo = load_map(map_path, model.fingerprint)
    seq = open_sequence(video).subset(f"::{every}")
    rej = global_descriptors(model, np.stack([img for _, img in open_sequence(reject)]))
    th = resolve_thresholds(model.thresholds, model.config["aggregation"])
    t0 = time.perf_counter()
    _, q = global_descriptors(model, seq)
    localize_descriptors(topo, q, rej, filter_params(th, FILTER), th["si_threshold"])
    return (time.perf_counter() - t0) / len(seq) * 1000


def stream_row(part: str, model: str, patient: int, video: str, s: dict) -> dict:
    """A table row of one live run's summary (1 frame of 5)."""
    return {
        "part": part,
        "model": model,
        "patient": patient,
        "video": video,
        "every": s["every"],
        "due": s["due"],
        "dropped": s["dropped"],
        "drop_rate": s["drop_rate"],
        "latency_p50_ms": s["latency_ms"]["p50"],
        "latency_p95_ms": s["latency_ms"]["p95"],
        "latency_max_ms": s["latency_ms"]["max"],
        "live_ms_per_frame": s["processing_ms_per_frame"],
    }


def latency_rows(patients, tmp: Path) -> list[dict]:
    rows = []
    for p in patients:
        e0, e1 = p.exploration(0), p.exploration(1)
        mp = map_sequence(str(e0), tmp / f"map_{p.seed}", {"checkpoint": "phantom", "matcher": SIFT,
                          "mapping": MAPPING, "frames": "400:800", "device": "cpu", "overwrite": True})["map"]  # fmt: skip
        video = write_video(e1, range(0, 800), tmp / f"e1_{p.seed}.mp4")
        s = live(str(video), tmp / f"live_{p.seed}", {"checkpoint": "phantom", "filter": FILTER, "map": str(mp),
                 "every": 5, "realtime": True, "reject": str(p.reject), "device": "cpu", "overwrite": True})  # fmt: skip
        base = offline_ms_per_frame("phantom", mp, video, p.reject, 5)
        rows.append(
            {
                **stream_row("latency", "phantom r18+GeM 160 px", p.seed, "800 frames, 50 fps", s),
                "offline_ms_per_frame": base,
                "live_over_offline": s["processing_ms_per_frame"] / base,
            }
        )
        print(rows[-1], flush=True)
    return rows


def busy_rows(patient, tmp: Path) -> list[dict]:
    """The demo-sized model live beside one busy core (a pure-Python loop, as a capture program or viewer is), at
    torch's default threads and at 1, against the same run on a quiet machine."""
    import subprocess

    e0, e1 = patient.exploration(0), patient.exploration(1)
    mp = map_sequence(str(e0), tmp / "map_busy", {"checkpoint": "phantom", "matcher": SIFT, "mapping": MAPPING,
                      "frames": "400:800", "device": "cpu", "overwrite": True})["map"]  # fmt: skip
    video = write_video(e1, range(0, 800), tmp / "e1_busy.mp4")
    rows = []
    for beside, threads in (("quiet", None), ("quiet", 1), ("one busy core", None), ("one busy core", 1)):
        hog = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if beside != "quiet" else None
        try:
            s = live(str(video), tmp / "live_busy", {"checkpoint": "phantom", "filter": FILTER, "map": str(mp),
                     "every": 5, "realtime": True, "reject": str(patient.reject), "device": "cpu", "overwrite": True,
                     "threads": threads})  # fmt: skip
        finally:
            if hog is not None:
                hog.kill()
                hog.wait()
        rows.append({**stream_row("busy", "phantom r18+GeM 160 px", patient.seed, "800 frames, 50 fps", s),
                     "beside": beside, "threads": threads or "default"})  # fmt: skip
        print(rows[-1], flush=True)
    return rows


def r50_rows(patient, tmp: Path) -> list[dict]:
    """The paper's descriptor at its input, with random weights (no ImageNet here: the cost is the same)."""
    import torch

    from colonmapper.models import build_model, save_checkpoint
    from colonmapper.thresholds import paper_thresholds

    torch.manual_seed(0)
    conf = {**load_conf("model/r50_netvlad"), "pretrained": "none"}
    ckpt = save_checkpoint(build_model(conf), tmp / "r50_netvlad.pt", {"benchmark": "live"},
                           thresholds=paper_thresholds("netvlad"))  # fmt: skip
    e0, e1 = patient.exploration(0), patient.exploration(1)
    folder = tmp / "r50_map_frames"
    folder.mkdir(exist_ok=True)
    seq = open_sequence(e0)
    for k in range(400, 424):  # a small map: describing its images at 0.8 frames/s is the cost, not the map's size
        cv2.imwrite(str(folder / f"{k:04d}.png"), cv2.resize(cv2.cvtColor(seq.read(k), cv2.COLOR_RGB2BGR), (640, 480)))
    mp = map_sequence(str(folder), tmp / "r50_map", {"checkpoint": str(ckpt), "matcher": SIFT,
                      "mapping": {**MAPPING, "min_images": 2}, "mask": "none", "device": "cpu",
                      "overwrite": True})["map"]  # fmt: skip
    video = write_video(e1, range(0, 250), tmp / "e1_640.mp4", size=(640, 480))
    s = live(str(video), tmp / "live_r50", {"checkpoint": str(ckpt), "filter": FILTER, "map": str(mp), "every": 5,
             "realtime": True, "reject": str(patient.reject), "device": "cpu", "overwrite": True})  # fmt: skip
    row = stream_row("r50", "r50+NetVLAD 480x640 (CPU)", patient.seed, "250 frames, 50 fps", s)
    print(row, flush=True)
    return [row]


def wilson_lower(k: int, n: int, z: float = 1.645) -> float | None:
    """One-sided 95 % lower bound of a proportion k/n (Wilson)."""
    if n == 0:
        return None
    p = k / n
    return (p + z * z / (2 * n) - z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))) / (1 + z * z / n)


def edges_at(candidates: list[list], rule: dict) -> list[tuple[int, int]]:
    """The loop-closure edges the online mapper keeps with ``rule`` (loop.candidates, min_matches, run, window,
    radius), from one run's recorded checks (a run checking more candidates holds the checks of one checking fewer)."""
    return loop_edges(candidates, int(rule["min_matches"]), int(rule["run"]), int(rule["window"]),
                      int(rule["radius"]), int(rule["candidates"]))  # fmt: skip


def online_run(p, tmp: Path, candidates: int) -> dict:
    e0 = p.exploration(0)
    out = tmp / f"slam_{p.seed}"
    loop = {"min_gap": MIN_GAP, "candidates": candidates, "run": 1, "window": 1, "radius": 0}
    s = live(str(e0), out, {"checkpoint": "phantom", "filter": FILTER, "every": 1, "realtime": False,
             "reject": str(p.reject), "mapping": MAPPING, "loop": loop, "device": "cpu",
             "overwrite": True})  # fmt: skip
    grown = load_map(out / "map.npz")
    # the offline mapper (`colonmapper map`) on the same frames with the same settings
    offline = load_map(map_sequence(str(e0), tmp / f"offline_{p.seed}", {"checkpoint": "phantom", "matcher": SIFT,
                                    "mapping": MAPPING, "device": "cpu", "overwrite": True})["map"])  # fmt: skip
    same = bool(
        np.array_equal(grown.node_ptr, offline.node_ptr) and np.array_equal(grown.image_frames, offline.image_frames)
    )
    return {"summary": s, "map": grown, "offline_nodes": offline.num_nodes, "same_nodes": same, "dir": e0,
            "node_ov": node_overlap(grown, e0)}  # fmt: skip


def pooled_scores(runs: dict, patients: list[int], rule: dict) -> dict:
    sc = [loop_closure_scores(runs[s]["map"], edges_at(runs[s]["summary"]["loop_candidates"], rule), runs[s]["dir"],
                              MIN_GAP, node_ov=runs[s]["node_ov"]) for s in patients]  # fmt: skip
    edges, correct = sum(x["edges"] for x in sc), sum(x["correct"] for x in sc)
    found, revisits = sum(x["revisits_found"] for x in sc), sum(x["revisit_nodes"] for x in sc)
    return {"edges": edges, "correct": correct, "found": found, "revisits": revisits,
            "precision": correct / edges if edges else None, "recall": found / revisits if revisits else None}  # fmt: skip


def recall_interval(runs: dict, patients: list[int], rule: dict, samples: int = 1000) -> list[float]:
    """95 % percentile interval of the pooled recall, patients resampled."""
    per = {s: pooled_scores(runs, [s], rule) for s in patients}

    def recall(pick) -> float:
        rev = sum(per[s]["revisits"] for s in pick)
        return sum(per[s]["found"] for s in pick) / rev if rev else 0.0

    return [round(float(v), 3) for v in np.percentile(patient_resamples(patients, recall, samples), [2.5, 97.5])]


def paired_recall(runs: dict, patients: list[int], a: dict, b: dict, samples: int = 1000) -> dict:
    """Pooled recall of rule a minus rule b on the same maps, with a 95 % interval (patients resampled, both rules
    on each resample)."""
    per = {s: (pooled_scores(runs, [s], a), pooled_scores(runs, [s], b)) for s in patients}

    def diff(pick) -> float:
        rev = sum(per[s][0]["revisits"] for s in pick)
        return (sum(per[s][0]["found"] for s in pick) - sum(per[s][1]["found"] for s in pick)) / rev if rev else 0.0

    return patient_difference(patients, diff, samples)


def online_rows(val, test, tmp: Path) -> tuple[list[dict], dict]:
    runs = {p.seed: online_run(p, tmp, max(CANDIDATES)) for p in val + test}
    vseeds = [p.seed for p in val]
    choice = []
    for k in CANDIDATES:  # on the validation patients only
        for run, window, radius in RUNS:
            for t in THRESHOLDS:
                rule = {"candidates": k, "min_matches": t, "run": run, "window": window, "radius": radius}
                sc = pooled_scores(runs, vseeds, rule)
                choice.append({**rule, "edges": sc["edges"], "precision": sc["precision"], "recall": sc["recall"]})
    ok = [c for c in choice if c["precision"] is not None and c["precision"] >= 0.95]
    # the highest recall; a tie: fewer candidates (less matching), then the stricter rule
    best = max(ok, key=lambda c: (c["recall"], -c["candidates"], c["run"], c["min_matches"])) if ok else None
    chosen = {k: best[k] for k in RULE_KEYS} if best else {**BASELINE, "min_matches": THRESHOLDS[-1]}
    old = [c for c in ok if all(c[k] == v for k, v in BASELINE.items())]  # the filter's answer alone, one check
    old_rule = {k: max(old, key=lambda c: (c["recall"], c["min_matches"]))[k] for k in RULE_KEYS} if old else None
    rows = []
    for split, patients in (("val", val), ("test", test)):
        for p in patients:
            r = runs[p.seed]
            edges = edges_at(r["summary"]["loop_candidates"], chosen)
            sc = loop_closure_scores(r["map"], edges, r["dir"], MIN_GAP, node_ov=r["node_ov"])
            rows.append(
                {
                    "part": "online",
                    "split": split,
                    "patient": p.seed,
                    "frames": r["summary"]["processed"],
                    "nodes": r["map"].num_nodes,
                    "offline_nodes": r["offline_nodes"],
                    "same_nodes_as_offline": r["same_nodes"],
                    "loop_rule": " ".join(f"{k}={chosen[k]}" for k in RULE_KEYS),
                    "loop_edges": sc["edges"],
                    "correct": sc["correct"],
                    "precision": sc["precision"],
                    "revisit_nodes": sc["revisit_nodes"],
                    "recall": sc["recall"],
                    "realtime_factor_10fps": r["summary"]["realtime_factor"],
                    "ms_per_frame": r["summary"]["processing_ms_per_frame"],
                }
            )
    tseeds = [p.seed for p in test]
    t = pooled_scores(runs, tseeds, chosen)
    pooled = {
        "rule": chosen,
        "chosen_on": vseeds,
        "choice": choice,
        "timed_with_candidates": max(CANDIDATES),
        "test_edges": t["edges"],
        "test_precision": t["precision"],
        "test_precision_lower_95": wilson_lower(t["correct"], t["edges"]),
        "test_recall": t["recall"],
        "test_recall_interval_95": recall_interval(runs, tseeds, chosen),
    }
    if old_rule:  # the previous rule at its own validation threshold, on the same runs
        o = pooled_scores(runs, tseeds, old_rule)
        pooled["filter_answer_only"] = {"rule": old_rule, "test_precision": o["precision"], "test_recall": o["recall"],
                                        "test_recall_interval_95": recall_interval(runs, tseeds, old_rule),
                                        "chosen_minus_this_recall": paired_recall(runs, tseeds, chosen, old_rule)}  # fmt: skip
    return rows, pooled


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--part", nargs="*", default=["latency", "busy", "r50", "online"],
                    choices=["latency", "busy", "r50", "online"])  # fmt: skip
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    conf = load_conf("suite")
    val, test = prepare_cohort(conf, VAL), prepare_cohort(conf, TEST)
    old = json.loads((RESULTS / "live.json").read_text()) if (RESULTS / "live.json").is_file() else {}
    keep = [r for r in old.get("rows", []) if r["part"] not in args.part]  # a part not rerun keeps its rows
    rows, extra = list(keep), {k: v for k, v in old.items() if k in ("online",) and "online" not in args.part}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        if "latency" in args.part:
            rows += latency_rows(test[:2], tmp)
        if "busy" in args.part:
            rows += busy_rows(test[0], tmp)
        if "r50" in args.part:
            rows += r50_rows(test[0], tmp)
        if "online" in args.part:
            r, extra["online"] = online_rows(val, test, tmp)
            rows += r
    order = {"latency": 0, "busy": 1, "r50": 2, "online": 3}
    rows.sort(key=lambda r: order[r["part"]])
    report("live", rows, extra)


if __name__ == "__main__":
    main()
