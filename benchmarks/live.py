"""``colonmapper live`` on held-out phantom patients: latency and dropped frames of a 50 fps video localized at 1 frame
of 5, for the demo's descriptor (ResNet-18 + GeM, 160 px) and the paper's (ResNet-50 + NetVLAD, 480x640), against the
offline localize's cost per frame measured in the same run; and the map grown while localizing (loop-closure
precision and recall against the phantom's ground truth, nodes against the offline mapper, the real-time factor),
its revisit threshold chosen on the validation patients and measured on the test patients; the grown map's cost
with the describer thread (``pipeline``) against one frame at a time; and the learned loop
verifier (``loop.verifier``), fitted on training patients' runs, its threshold chosen on the validation patients.

    python benchmarks/live.py [--part latency|busy|r50|pipeline|online|precision ...] [--save-verifier FILE]
        [--runs DIR]

``--save-verifier FILE`` writes the loop verifier chosen on validation (``loop.verifier=FILE``); ``--runs DIR``
keeps the online part's live runs there and reuses those already present (same patients, same conf/live.yaml).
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
from colonmapper.linking import save_verifier  # noqa: E402
from colonmapper.localization import (  # noqa: E402
    fit_loop_verifier,
    live,
    localize_descriptors,
    loop_settings,
    node_scores,
    replay_loop_closures,
)
from colonmapper.mapping import build_matcher, keyframe_positions, load_map, map_sequence  # noqa: E402
from colonmapper.models import global_descriptors, open_describer  # noqa: E402
from colonmapper.suite import prepare_cohort  # noqa: E402
from colonmapper.thresholds import filter_params, resolve_thresholds  # noqa: E402

TRAIN, VAL, TEST = [460, 461, 462, 463, 464, 465], [450, 451, 452, 453], [500, 501, 502]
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
#: the loop verifier: its L2 strengths (fitted on the training patients' candidates, at conf/live.yaml's rule), and
#: the candidates, track radius, fill and threshold chosen with it on the validation patients
VERIFIER_C = [0.1, 1.0, 10.0]
VERIFIER_GRID = {
    "candidates": [2, 4],
    "track_radius": [1, 2],
    "fill": [0, 4],
    "threshold": [round(t, 3) for t in np.arange(0.05, 0.951, 0.025)],
}
MIN_GAP = 10
OVERLAP = load_conf("benchmark", "overlap")
FILTER = load_conf("filter/default")
SIFT = load_conf("matcher/sift")
DEFAULT_LOOP = load_conf("live", "loop")
PIPELINE = load_conf("live", "pipeline")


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


def online_run(p, tmp: Path, loop: dict | None = None, name: str = "slam", reuse: bool = False,
               pipeline: bool = PIPELINE) -> dict:  # fmt: skip
    """``colonmapper live`` growing the map of exploration 0 (every frame, as fast as it goes: its real-time factor is
    what 10 fps leaves). ``reuse``: a run already in ``tmp`` at the same settings is read, not run again."""
    e0 = p.exploration(0)
    out = tmp / f"{name}_{p.seed}"
    conf = {"checkpoint": "phantom", "filter": FILTER, "every": 1, "realtime": False, "reject": str(p.reject),
            "mapping": MAPPING, "loop": loop or {}, "device": "cpu", "overwrite": True, "pipeline": pipeline}  # fmt: skip
    settings = json.dumps({**conf, "loop": {**DEFAULT_LOOP, **(loop or {})}}, sort_keys=True)
    if reuse and (out / "settings.json").is_file() and (out / "settings.json").read_text() == settings:
        s = json.loads((out / "summary.json").read_text())
    else:
        (out / "inliers.json").unlink(missing_ok=True)  # a CheckTable's, of the map this run replaces
        s = live(str(e0), out, conf)
        (out / "settings.json").write_text(settings)
    return {"summary": s, "map": load_map(out / "map.npz"), "dir": e0}


def pipeline_rows(patients: list, tmp: Path) -> list[dict]:
    """The grown map's real-time factor with the describer thread (``pipeline=true``) against one frame at a time,
    the two runs of a patient back to back (in turn which first: the machine drifts); their answers compared."""
    rows = []
    for k, p in enumerate(patients):
        order = (False, True) if k % 2 == 0 else (True, False)
        runs = {on: online_run(p, tmp, name=f"pipeline_{on}", pipeline=on) for on in order}
        answers = {on: [[json.loads(line)[f] for f in ("frame", "node", "p_sum", "loop", "nodes")] for line in
                        (tmp / f"pipeline_{on}_{p.seed}" / "frames.jsonl").read_text().splitlines()] for on in order}  # fmt: skip
        serial, piped = (runs[on]["summary"] for on in (False, True))
        rows.append({"part": "pipeline", "patient": p.seed, "frames": piped["processed"],
                     "serial_ms_per_frame": serial["processing_ms_per_frame"],
                     "pipeline_ms_per_frame": piped["processing_ms_per_frame"],
                     "serial_realtime_factor_10fps": serial["realtime_factor"],
                     "pipeline_realtime_factor_10fps": piped["realtime_factor"],
                     "speedup": serial["processing_ms_per_frame"] / piped["processing_ms_per_frame"],
                     "same_answers": answers[True] == answers[False], "same_loop_closures": serial["loop_closures"] == piped["loop_closures"],
                     "first": "pipeline" if order[0] else "serial"})  # fmt: skip
        print(rows[-1], flush=True)
    return rows


class CheckTable:
    """What a replay needs of one grown map: each frame's descriptor scores of the nodes (the batch descriptors of
    the frames against the map's images, as the filter scores them) and the matcher's inliers of (old node, frame),
    matched on first use (SIFT as live runs it: same mask, the best of the node's three keyframes)."""

    def __init__(self, run: dict, keep: Path | None = None):
        topo, seq = run["map"], open_sequence(run["dir"])
        self.keep = keep  # a file of the inliers matched so far: read now, written by save()
        self.seq = seq
        model = open_describer("phantom", "cpu")
        _, desc = global_descriptors(model, seq)
        self.scores = node_scores(desc, topo.image_desc, topo.node_ptr)
        frames = [topo.image_frames[topo.node_ptr[j] : topo.node_ptr[j + 1]] for j in range(topo.num_nodes)]
        self.keyframes = [[int(f[k]) for k in keyframe_positions(len(f))] for f in frames]
        self.matcher = build_matcher(SIFT, resolve_mask("auto", seq))
        self.images: dict[int, np.ndarray] = {}
        self.inl: dict[tuple[int, int], int] = {}
        if keep is not None and keep.is_file():
            self.inl = {(int(a), int(f)): int(n) for a, f, n in json.loads(keep.read_text())}
        for f, a, n, *_ in run["summary"]["loop_candidates"]:  # what the run matched (a replay of it reproduces it)
            self.inl.setdefault((int(a), int(f)), int(n))

    def save(self) -> None:
        if self.keep is not None:
            self.keep.write_text(json.dumps([[a, f, n] for (a, f), n in sorted(self.inl.items())]))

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


def replay(run: dict, table: CheckTable, rule: dict, verifier: dict | None = None, evidence: bool = False):
    """The edges ``rule`` (and ``verifier``) closes on the run's map; ``evidence``: its candidates' evidence too."""
    settings = {**rule, "min_gap": MIN_GAP, "track_slope": DEFAULT_LOOP["track_slope"]}
    edges, _, ev = replay_loop_closures(settings, run["summary"]["loop_steps"], table.node_scores, table.inliers,
                                        verifier)  # fmt: skip
    return (edges, ev) if evidence else edges


def fit_verifiers(runs: dict, tables: dict, train: list[int], rule: dict) -> tuple[dict, dict]:
    """The loop verifier at each of VERIFIER_C, fitted on the training patients' candidates as ``rule`` meets them
    (truth: the node overlaps that old node in the ground truth), and what it was fitted on."""
    evidence, truth = [], []
    for s in train:
        _, ev = replay(runs[s], tables[s], rule, evidence=True)
        ov = runs[s]["node_ov"]
        evidence += ev
        truth += [bool(ov[a, b] >= OVERLAP) for b, a, *_ in ev]
    fits = {c: fit_loop_verifier(evidence, truth, c=c) for c in VERIFIER_C}
    fingerprint = open_describer("phantom", "cpu").fingerprint  # live warns when a verifier meets another model
    for v in fits.values():
        v["fitted_on"].update({"patients": train, "rule": rule, "mapping_min_matches": MAPPING["min_matches"],
                               "checkpoint": "phantom", "checkpoint_fingerprint": fingerprint})  # fmt: skip
    return fits, {"candidates": len(truth), "revisits": int(sum(truth)), "patients": train}


def choose_verifier(runs: dict, tables: dict, val: list[int], fits: dict, default: dict) -> tuple[dict, list[dict]]:
    """The verifier fit and the candidates, track radius, fill and threshold of the highest pooled recall at
    precision >= 0.95 on ``val`` (a tie: the stronger regularisation, fewer checks, the higher threshold)."""
    tried = []
    for c, v in fits.items():
        for cand, radius, fill, thr in itertools.product(*VERIFIER_GRID.values()):
            rule = {**default, "candidates": cand, "track_radius": radius, "fill": fill}
            verifier = {**v, "threshold": thr}
            sc = scores_of(runs, val, {s: replay(runs[s], tables[s], rule, verifier) for s in val})
            tried.append({"c": c, **rule, "threshold": thr, "edges": sc["edges"], "precision": sc["precision"],
                          "recall": sc["recall"]})  # fmt: skip
    ok = [t for t in tried if t["precision"] is not None and t["precision"] >= 0.95]
    best = max(ok, key=lambda t: (t["recall"], -t["c"], -t["candidates"], -t["track_radius"], t["threshold"]))
    return best, tried


def scores_of(runs: dict, patients: list[int], edges: dict) -> dict:
    """Pooled loop-closure scores of ``edges[patient]`` over ``patients``."""
    sc = [loop_closure_scores(runs[s]["map"], edges[s], runs[s]["dir"], MIN_GAP, node_ov=runs[s]["node_ov"])
          for s in patients]  # fmt: skip
    e, c = sum(x["edges"] for x in sc), sum(x["correct"] for x in sc)
    f, r = sum(x["revisits_found"] for x in sc), sum(x["revisit_nodes"] for x in sc)
    return {"edges": e, "correct": c, "found": f, "revisits": r, "precision": c / e if e else None,
            "recall": f / r if r else None, "per_patient": {s: (x["revisits_found"], x["revisit_nodes"]) for s, x in
                                                           zip(patients, sc)},
            "per_patient_edges": {s: (x["correct"], x["edges"]) for s, x in zip(patients, sc)}}  # fmt: skip


def pooled_share(counts: dict, pick) -> float:
    """Pooled share over the patients ``pick`` (``counts``: patient -> (hits, of)): recall or precision."""
    of = sum(counts[s][1] for s in pick)
    return sum(counts[s][0] for s in pick) / of if of else 0.0


def recall_interval(found: dict, samples: int = 1000) -> list[float]:
    """95 % percentile interval of the pooled recall, patients resampled (``found``: patient -> (found, revisits))."""
    vals = patient_resamples(list(found), lambda pick: pooled_share(found, pick), samples)
    return [round(float(v), 3) for v in np.percentile(vals, [2.5, 97.5])]


def paired_share(a: dict, b: dict, samples: int = 1000) -> dict:
    """Pooled recall (or precision) of a minus b on the same patients' maps, with a 95 % interval (patients
    resampled; ``a``, ``b``: patient -> (hits, of))."""
    return patient_difference(list(a), lambda pick: pooled_share(a, pick) - pooled_share(b, pick), samples)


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


def online_rows(train, val, test, tmp: Path, reuse: bool = False, save: Path | None = None) -> tuple[list[dict], dict]:
    runs = {p.seed: online_run(p, tmp, reuse=reuse) for p in train + val + test}  # at conf/live.yaml's loop settings
    trseeds, vseeds, tseeds = [p.seed for p in train], [p.seed for p in val], [p.seed for p in test]
    for p in train + val + test:
        r = runs[p.seed]
        r["node_ov"] = node_overlap(r["map"], r["dir"])
        if p.seed in trseeds:  # a training patient's run only gives the verifier's candidates
            continue
        kept = tmp / f"offline_{p.seed}" / "map.npz"
        offline = load_map(kept if reuse and kept.is_file() else map_sequence(str(r["dir"]), kept.parent, {
            "checkpoint": "phantom", "matcher": SIFT, "mapping": MAPPING, "device": "cpu", "overwrite": True})["map"])  # fmt: skip
        r["offline_nodes"] = offline.num_nodes
        r["same_nodes"] = bool(np.array_equal(r["map"].node_ptr, offline.node_ptr)
                               and np.array_equal(r["map"].image_frames, offline.image_frames))  # fmt: skip
    # with --runs, the inliers matched are kept beside the runs (a run reused keeps its map, so its inliers hold)
    tables = {s: CheckTable(r, tmp / f"slam_{s}" / "inliers.json" if reuse else None) for s, r in runs.items()}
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
                          "found": t["per_patient"], "edges": t["per_patient_edges"]}  # fmt: skip
    fits, fitted_on = fit_verifiers(runs, tables, trseeds, default)
    pick, tried = choose_verifier(runs, tables, vseeds, fits, default)
    verifier = {**fits[pick["c"]], "threshold": pick["threshold"]}
    v_rule = {k: pick[k] for k in GRID}
    if save is not None:
        save_verifier(verifier, save)
    t = scores_of(runs, tseeds, {s: replay(runs[s], tables[s], v_rule, verifier) for s in tseeds})
    for table in tables.values():
        table.save()
    measured["learned verifier (fitted on train)"] = {
        "rule": {**v_rule, "c": pick["c"], "threshold": pick["threshold"]}, "val_precision": pick["precision"],
        "val_recall": pick["recall"], "test_edges": t["edges"], "test_precision": t["precision"],
        "test_precision_lower_95": wilson_lower(t["correct"], t["edges"]), "test_recall": t["recall"],
        "test_recall_interval_95": recall_interval(t["per_patient"]), "found": t["per_patient"],
        "edges": t["per_patient_edges"], "coef": dict(zip(verifier["features"], [round(c, 3) for c in verifier["coef"]])),
    }  # fmt: skip
    base, base_edges = measured["conf/live.yaml"]["found"], measured["conf/live.yaml"]["edges"]
    for name, m in measured.items():
        if name != "conf/live.yaml":
            m["default_minus_this_recall"] = paired_share(base, m["found"])
            m["default_minus_this_precision"] = paired_share(base_edges, m["edges"])
    pooled = {
        "rules": measured,
        "chosen_on": vseeds,
        "chosen_is_default": chosen == default,
        "grid": GRID,
        "settings_tried": len(grid),
        "choice": choice,
        "verifier": {
            "fitted_on": fitted_on,
            "c": VERIFIER_C,
            "grid": VERIFIER_GRID,
            "settings_tried": len(tried),
            "chosen": pick,
            "choice": tried,
        },  # fmt: skip
        "previous_rule": {
            "found": PREVIOUS_FOUND,
            "test_recall": pooled_share(PREVIOUS_FOUND, tseeds),
            "default_minus_this_recall": paired_share(base, PREVIOUS_FOUND),
        },  # fmt: skip
    }
    return rows, pooled


def precision_rows(patient, tmp: Path) -> list[dict]:
    """The shipped model live at ``precision=float32`` against ``auto`` (bfloat16 where the processor has it), on a
    quiet machine and beside one busy core: each run's latency in the same process, same map and video."""
    import subprocess

    from colonmapper import runtime

    e0, e1 = patient.exploration(0), patient.exploration(1)
    mp = map_sequence(str(e0), tmp / "map_precision", {"checkpoint": "phantom", "matcher": SIFT, "mapping": MAPPING,
                      "frames": "400:800", "device": "cpu", "overwrite": True})["map"]  # fmt: skip
    video = write_video(e1, range(0, 800), tmp / "e1_precision.mp4")
    rows = []
    for beside in ("quiet", "one busy core"):
        for precision in ("float32", "auto"):
            runtime.set_precision(precision)
            hog = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if beside != "quiet" else None
            try:
                s = live(str(video), tmp / "live_precision", {"checkpoint": "phantom", "filter": FILTER, "map": str(mp),
                         "every": 5, "realtime": True, "reject": str(patient.reject), "device": "cpu",
                         "overwrite": True})  # fmt: skip
            finally:
                runtime.set_precision("auto")
                if hog is not None:
                    hog.kill()
                    hog.wait()
            rows.append({**stream_row("precision", "phantom r18+GeM 160 px", patient.seed, "800 frames, 50 fps", s),
                         "beside": beside, "precision": precision})  # fmt: skip
            print(rows[-1], flush=True)
        f32, auto = rows[-2], rows[-1]
        auto["p95_vs_float32"] = auto["latency_p95_ms"] / f32["latency_p95_ms"]
        auto["meets_a_third_lower"] = auto["p95_vs_float32"] <= 2 / 3
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--part", nargs="*", default=["latency", "busy", "r50", "pipeline", "online", "precision"],
                    choices=["latency", "busy", "r50", "pipeline", "online", "precision"])  # fmt: skip
    ap.add_argument("--save-verifier", type=Path, default=None, help="write the loop verifier chosen on validation")
    ap.add_argument("--runs", type=Path, default=None, help="keep the online runs here and reuse those present")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    conf = load_conf("suite")
    val = prepare_cohort(conf, VAL)
    test = prepare_cohort(conf, TEST) if set(args.part) - {"precision"} else []
    train = prepare_cohort(conf, TRAIN) if "online" in args.part else []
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
        if "pipeline" in args.part:
            rows += pipeline_rows(val + test, tmp)
        if "precision" in args.part:
            rows += precision_rows(val[0], tmp)
        if "online" in args.part:
            runs_dir = args.runs or tmp
            runs_dir.mkdir(parents=True, exist_ok=True)
            r, extra["online"] = online_rows(train, val, test, runs_dir, args.runs is not None, args.save_verifier)
            rows += r
    order = {"latency": 0, "busy": 1, "r50": 2, "pipeline": 3, "online": 4, "precision": 5}
    rows.sort(key=lambda r: order[r["part"]])
    report("live", rows, extra)


if __name__ == "__main__":
    main()
