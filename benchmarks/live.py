"""``colonmapper live`` on held-out phantom patients: latency and dropped frames of a 50 fps video localized at 1 frame
of 5, for the demo's descriptor (ResNet-18 + GeM, 160 px) and the paper's (ResNet-50 + NetVLAD, 480x640), against the
offline localize's cost per frame measured in the same run; and the map grown while localizing (loop-closure
precision and recall against the phantom's ground truth, nodes against the offline mapper, the real-time factor),
its revisit threshold chosen on the validation patients and measured on the test patients.

    python benchmarks/live.py [--part latency|r50|online ...]
"""

from __future__ import annotations

import argparse
import itertools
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
from colonmapper.data import open_sequence, resolve_mask  # noqa: E402
from colonmapper.evaluation import loop_closure_scores, node_overlap  # noqa: E402
from colonmapper.localization import live, localize_descriptors, loop_settings, node_scores, replay_loop_closures  # noqa: E402
from colonmapper.mapping import build_matcher, keyframe_positions, load_map, map_sequence  # noqa: E402
from colonmapper.models import global_descriptors, open_describer  # noqa: E402
from colonmapper.suite import prepare_cohort  # noqa: E402
from colonmapper.thresholds import filter_params, resolve_thresholds  # noqa: E402

VAL, TEST = [450, 451, 452, 453], [500, 501, 502]
MAPPING = {"n_skip": 0, "min_matches": 10}  # the suite's canonical maps: every frame matched, SIFT at 256 px
# the loop settings tried on the validation patients (replayed from one run's inliers: the node rules do not depend
# on them); min_matches and track_matches in inliers at 256 px
GRID = {
    "candidates": [1, 2, 4],
    "min_matches": [10, 12, 14],
    "frames": [2, 3],
    "track_nodes": [0, 4, 6, 8],
    "track_radius": [1, 2, 3],
    "track_matches": [8, 9, 10],
    "track_frames": [1, 2],
    "fill": [0, 2, 3, 4],
}
#: the previous rule on the same maps (the filter's answer and the 2 best-scoring old nodes checked per frame, a
#: revisit where checks of 2 of 3 frames passed within 1 node of each other at 12 inliers): revisit nodes found per
#: test patient, as benchmarks/results/live.json had them (the maps are the same: same nodes, same revisits)
PREVIOUS_FOUND = {500: (12, 35), 501: (12, 28), 502: (23, 34)}
MIN_GAP = 10
FILTER = load_conf("filter/default")
SIFT = load_conf("matcher/sift")
DEFAULT_LOOP = load_conf("live", "loop")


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


def online_run(p, tmp: Path, loop: dict | None = None, name: str = "slam") -> dict:
    """``colonmapper live`` growing the map of exploration 0 (every frame, as fast as it goes: its real-time factor is
    what 10 fps leaves), and the offline mapper on the same frames."""
    e0 = p.exploration(0)
    out = tmp / f"{name}_{p.seed}"
    s = live(str(e0), out, {"checkpoint": "phantom", "filter": FILTER, "every": 1, "realtime": False,
             "reject": str(p.reject), "mapping": MAPPING, "loop": loop or {}, "device": "cpu",
             "overwrite": True})  # fmt: skip
    return {"summary": s, "map": load_map(out / "map.npz"), "dir": e0}


class CheckTable:
    """What a replay needs of one grown map: each frame's descriptor scores of the nodes (the batch descriptors of
    the frames against the map's images, as the filter scores them) and the matcher's inliers of (old node, frame),
    matched on first use (SIFT as live runs it: same mask, the best of the node's three keyframes)."""

    def __init__(self, run: dict):
        topo, seq = run["map"], open_sequence(run["dir"])
        self.seq = seq
        model = open_describer("phantom", "cpu")
        _, desc = global_descriptors(model, seq)
        self.scores = node_scores(desc, topo.image_desc, topo.node_ptr)
        frames = [topo.image_frames[topo.node_ptr[j] : topo.node_ptr[j + 1]] for j in range(topo.num_nodes)]
        self.keyframes = [[int(f[k]) for k in keyframe_positions(len(f))] for f in frames]
        self.matcher = build_matcher(SIFT, resolve_mask("auto", seq))
        self.images: dict[int, np.ndarray] = {}
        self.inl: dict[tuple[int, int], int] = {}

    def image(self, frame: int) -> np.ndarray:
        if frame not in self.images:
            self.images[frame] = self.seq.read(frame)
            self.matcher.keep(self.images[frame])
        return self.images[frame]

    def node_scores(self, frame: int, closed: int) -> np.ndarray:
        return self.scores[frame, :closed]

    def inliers(self, node: int, frame: int) -> int:
        key = (node, frame)
        if key not in self.inl:
            self.inl[key] = max(self.matcher(self.image(k), self.image(frame)) for k in self.keyframes[node])
        return self.inl[key]


def replay(run: dict, table: CheckTable, rule: dict) -> list[tuple[int, int]]:
    settings = {**rule, "min_gap": MIN_GAP, "track_slope": DEFAULT_LOOP["track_slope"]}
    return replay_loop_closures(settings, run["summary"]["loop_steps"], table.node_scores, table.inliers)[0]


def scores_of(runs: dict, patients: list[int], edges: dict) -> dict:
    """Pooled loop-closure scores of ``edges[patient]`` over ``patients``."""
    sc = [loop_closure_scores(runs[s]["map"], edges[s], runs[s]["dir"], MIN_GAP, node_ov=runs[s]["node_ov"])
          for s in patients]  # fmt: skip
    e, c = sum(x["edges"] for x in sc), sum(x["correct"] for x in sc)
    f, r = sum(x["revisits_found"] for x in sc), sum(x["revisit_nodes"] for x in sc)
    return {"edges": e, "correct": c, "found": f, "revisits": r, "precision": c / e if e else None,
            "recall": f / r if r else None, "per_patient": {s: (x["revisits_found"], x["revisit_nodes"]) for s, x in
                                                           zip(patients, sc)}}  # fmt: skip


def pooled_recall(found: dict, pick) -> float:
    rev = sum(found[s][1] for s in pick)
    return sum(found[s][0] for s in pick) / rev if rev else 0.0


def recall_interval(found: dict, samples: int = 1000) -> list[float]:
    """95 % percentile interval of the pooled recall, patients resampled (``found``: patient -> (found, revisits))."""
    vals = patient_resamples(list(found), lambda pick: pooled_recall(found, pick), samples)
    return [round(float(v), 3) for v in np.percentile(vals, [2.5, 97.5])]


def paired_recall(a: dict, b: dict, samples: int = 1000) -> dict:
    """Pooled recall of a minus b on the same patients' maps, with a 95 % interval (patients resampled)."""
    return patient_difference(list(a), lambda pick: pooled_recall(a, pick) - pooled_recall(b, pick), samples)


def score_grid(runs: dict, tables: dict, patients: list[int], grid: list[dict]) -> list[dict]:
    """Each rule's pooled edges, precision and recall on ``patients``."""
    choice = []
    for rule in grid:
        sc = scores_of(runs, patients, {s: replay(runs[s], tables[s], rule) for s in patients})
        choice.append({**rule, "edges": sc["edges"], "precision": sc["precision"], "recall": sc["recall"]})
    return choice


def best_rule(choice: list[dict], keep=lambda c: True) -> dict | None:
    """The rule of the highest pooled recall at precision >= 0.95 among those ``keep`` takes; a tie: fewer checks a
    frame (candidates, track radius), then the stricter."""
    ok = [c for c in choice if keep(c) and c["precision"] is not None and c["precision"] >= 0.95]
    key = lambda c: (c["recall"], -c["candidates"], -c["track_radius"], c["frames"], c["min_matches"],  # noqa: E731
                     c["track_frames"], c["track_matches"], -c["fill"])  # fmt: skip
    return {k: max(ok, key=key)[k] for k in GRID} if ok else None


def online_rows(val, test, tmp: Path) -> tuple[list[dict], dict]:
    runs = {p.seed: online_run(p, tmp) for p in val + test}  # at conf/live.yaml's loop settings
    for p in val + test:
        r = runs[p.seed]
        offline = load_map(map_sequence(str(r["dir"]), tmp / f"offline_{p.seed}", {"checkpoint": "phantom",
                           "matcher": SIFT, "mapping": MAPPING, "device": "cpu", "overwrite": True})["map"])  # fmt: skip
        r["offline_nodes"] = offline.num_nodes
        r["same_nodes"] = bool(np.array_equal(r["map"].node_ptr, offline.node_ptr)
                               and np.array_equal(r["map"].image_frames, offline.image_frames))  # fmt: skip
        r["node_ov"] = node_overlap(r["map"], r["dir"])
    tables = {s: CheckTable(r) for s, r in runs.items()}
    vseeds, tseeds = [p.seed for p in val], [p.seed for p in test]
    grid = [dict(zip(GRID, v)) for v in itertools.product(*GRID.values())]
    grid = [g for g in grid if g["track_nodes"] or (g["track_radius"], g["track_matches"], g["track_frames"],
                                                    g["fill"]) == (1, 8, 1, 0)]  # fmt: skip
    choice = score_grid(runs, tables, vseeds, grid)
    chosen = best_rule(choice)
    no_track = best_rule(choice, lambda c: c["track_nodes"] == 0)
    no_fill = best_rule(choice, lambda c: c["fill"] == 0)
    resolved = loop_settings(DEFAULT_LOOP, MAPPING["min_matches"])  # conf/live.yaml's, as live resolves them
    default = {k: int(resolved[k]) for k in GRID}
    rows = []
    for split, patients in (("val", val), ("test", test)):
        for p in patients:
            r = runs[p.seed]
            edges = sorted(tuple(e) for e in r["summary"]["loop_closures"])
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
                    "loop_rule": "conf/live.yaml",
                    "loop_edges": sc["edges"],
                    "correct": sc["correct"],
                    "precision": sc["precision"],
                    "revisit_nodes": sc["revisit_nodes"],
                    "recall": sc["recall"],
                    "replay_equals_run": sorted(replay(r, tables[p.seed], default)) == edges,
                    "realtime_factor_10fps": r["summary"]["realtime_factor"],
                    "ms_per_frame": r["summary"]["processing_ms_per_frame"],
                }
            )
    measured = {}
    for name, rule in (("conf/live.yaml", default), ("chosen on val", chosen), ("no track (val-best)", no_track),
                       ("track, no fill (val-best)", no_fill)):  # fmt: skip
        if rule is None:
            continue
        t = scores_of(runs, tseeds, {s: replay(runs[s], tables[s], rule) for s in tseeds})
        v = scores_of(runs, vseeds, {s: replay(runs[s], tables[s], rule) for s in vseeds})
        measured[name] = {"rule": rule, "val_precision": v["precision"], "val_recall": v["recall"],
                          "test_edges": t["edges"], "test_precision": t["precision"],
                          "test_precision_lower_95": wilson_lower(t["correct"], t["edges"]),
                          "test_recall": t["recall"], "test_recall_interval_95": recall_interval(t["per_patient"]),
                          "found": t["per_patient"]}  # fmt: skip
    base = measured["conf/live.yaml"]["found"]
    for name, m in measured.items():
        if name != "conf/live.yaml":
            m["default_minus_this_recall"] = paired_recall(base, m["found"])
    pooled = {
        "rules": measured,
        "chosen_on": vseeds,
        "chosen_is_default": chosen == default,
        "grid": GRID,
        "settings_tried": len(grid),
        "choice": choice,
        "previous_rule": {
            "found": PREVIOUS_FOUND,
            "test_recall": pooled_recall(PREVIOUS_FOUND, tseeds),
            "default_minus_this_recall": paired_recall(base, PREVIOUS_FOUND),
        },  # fmt: skip
    }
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
