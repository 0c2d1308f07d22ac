"""``colonmapper demo``: the whole system on a phantom patient, on a CPU, with one report.

Stages (each reused on a rerun when its output exists): phantom -> COLMAP covisibility of the training
exploration -> training of a small descriptor -> retrieval mAP (intra / cross) against the untrained and
handcrafted baselines -> a map from one withdrawal -> localization of the other phase (intra) and the
other exploration (cross) with SI, SI+R, Bayes, Bayes+R -> report.md and summary.json.

It chains the steps a user runs (``covis``, ``link``, ``train``, ``eval``, ``map``, ``localize``) as hloc's pipelines
do; what it adds is the report: the other decision rules and threshold sets beside the default, and the paired
intervals.
"""

from __future__ import annotations

import json
import logging
import os
import platform
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import date
from pathlib import Path

import cv2
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from colonmapper.colmap_covis import (
    cluster_links_from_groundtruth,
    load_covis,
    read_cluster_links,
    reconstruct_all,
    write_pairs_csv,
)
from colonmapper.colmap_covis import default_conf as covis_default
from colonmapper.conf import load_conf
from colonmapper.data import open_sequence, read_labels
from colonmapper.errors import ColonMapperError
from colonmapper.evaluation import (
    build_groundtruth_benchmark,
    describe_difference,
    evaluate,
    paired_difference,
    pr_curve,
    save_benchmark,
)
from colonmapper.linking import link_sequence
from colonmapper.localization import (
    DECISIONS,
    FILTER_DEFAULTS,
    evaluate_localization,
    localization_validator,
    localize,
    localize_descriptors,
    method_rejected,
    write_viewer,
)
from colonmapper.mapping import TopoMap, canonical_nodes, load_map, map_sequence
from colonmapper.models import (
    SHIPPED_WEIGHTS,
    global_descriptors,
    load_descriptor,
    open_describer,
    read_checkpoint,
    resolve_checkpoint,
)
from colonmapper.phantom import generate, recorded_version
from colonmapper.train import RECIPE_AUGMENT, best_epoch_of, train, trained_epochs

from .conf import merge_conf
from .outputs import load_npz, save_npz_atomic, write_json_atomic, write_text_atomic
from .runtime import resolve_device
from .suite import run_suite
from .thresholds import describe as describe_thresholds
from .thresholds import filter_params, paper_thresholds, resolve_thresholds
from .thresholds import summary as threshold_summary

logger = logging.getLogger("colonmapper.demo")


def shipped_start(model_conf: dict) -> str | None:
    """The shipped phantom-trained start the demo fine-tunes (a name of ``SHIPPED_WEIGHTS``), or None. Its untuned
    row is ``phantom-pretrained`` whichever it is."""
    start = model_conf.get("pretrained")
    return str(start) if start in SHIPPED_WEIGHTS else None


def _stage(name: str, done: bool):
    logger.info("== %s%s", name, " (reusing existing output)" if done else "")


@dataclass
class DemoRun:
    """What every stage of the demo reads: where it writes, the device and the settings (conf/demo.yaml)."""

    out: Path
    quick: bool
    dev: torch.device
    seed: int
    image_size: int
    frames_per_phase: int
    tc: dict  # the training settings
    colmap_conf: dict
    links: str  # which cluster links training reads: auto (colonmapper link) | groundtruth (stands in for a person)
    reject_seed_offset: int
    bootstrap: dict  # the paired intervals' resampling (conf/bootstrap.yaml, the demo's samples)
    length_mm: float | None = None
    phantom_version: int = 1  # 1: the texture phantom; 2: the anatomical one (docs/phantom.md)
    validate_localization: bool = True  # best.pt chosen by validation mAP and localization
    timings: dict = field(default_factory=dict)

    @property
    def explorations(self) -> tuple[Path, Path]:
        ph = self.out / "phantom"
        return ph / "exploration_00", ph / "exploration_01"

    @contextmanager
    def timed(self, stage: str):
        t0 = time.time()
        yield
        self.timings[stage] = time.time() - t0


def demo_phantom(d: DemoRun) -> None:
    """A patient (two explorations and a reject set), and a second, small one that only validates (it chooses
    best.pt): never a frame the model trains on or is tested on."""
    ph, val_ph = d.out / "phantom", d.out / "phantom_val"
    for folder in (ph, val_ph):
        done = json.loads((folder / "summary.json").read_text()) if (folder / "summary.json").is_file() else None
        if done and recorded_version(done) != d.phantom_version:
            raise ColonMapperError(
                f"{folder}: holds a version-{recorded_version(done)} phantom, this demo asks for version"
                f" {d.phantom_version}: use another out"
            )
    _stage("phantom", (ph / "summary.json").is_file())
    if not (ph / "summary.json").is_file():
        generate(
            {
                "patient": {"seed": d.seed, "length_mm": d.length_mm},
                "explorations": 2,
                "image_size": d.image_size,
                "frames_per_phase": d.frames_per_phase,
                "reject": {"count": 25 if not d.quick else 6, "seed_offset": d.reject_seed_offset},
                "version": d.phantom_version,
            },
            ph,
            overwrite=True,
        )
    if not (val_ph / "summary.json").is_file():
        generate(
            {
                "patient": {"seed": d.seed + 1, "length_mm": d.length_mm},
                "explorations": 1,
                "image_size": 128,
                "frames_per_phase": d.frames_per_phase // 2,
                "reject": {"count": 0, "seed_offset": 1000},
                "version": d.phantom_version,
            },
            val_ph,
            overwrite=True,
        )


def demo_covisibility(d: DemoRun) -> dict:
    """COLMAP covisibility of the training exploration (exploration_00, both phases). Returns the covis summary
    row."""
    e0, _ = d.explorations
    cov_dir = d.out / "covis"
    _stage("COLMAP covisibility", (cov_dir / "exploration_00" / "done.json").is_file())
    rows = reconstruct_all(
        [str(e0)], cov_dir, {**covis_default, "device": str(d.dev), **d.colmap_conf}, workers=1, resume=True
    )
    if "error" in rows[0]:
        raise RuntimeError(rows[0]["error"])
    return rows[0]


def demo_links(d: DemoRun, model_conf: dict) -> dict:
    """The clusters linked automatically (`colonmapper link` with the descriptor training starts from, as a user
    before any training) and by the phantom's ground truth (the person who links them by hand); ``d.links``
    chooses which ``cluster_links.csv`` training reads. Returns the links' precision and recall."""
    folder = d.out / "covis" / "exploration_00"
    covis = load_covis(folder / "covis.npz")
    truth = cluster_links_from_groundtruth(covis, d.explorations[0])
    name = shipped_start(model_conf)
    start = str(resolve_checkpoint(name)) if name else None
    res = link_sequence(folder / "covis.npz", open_describer(start, str(d.dev)) if start else None, {}, str(d.dev))
    res.pop("_described")
    write_json_atomic(d.out / "links" / "links.json", res)
    auto = [(p["cluster_a"], p["cluster_b"]) for p in res["pairs"] if p["linked"]]
    if d.links not in ("auto", "groundtruth"):
        raise ColonMapperError(f"links='{d.links}': expected auto or groundtruth")
    chosen, csv = auto if d.links == "auto" else truth, folder / "cluster_links.csv"
    # the training stage reuses a finished model: it must have read these links, not the other set
    read = set(read_cluster_links(csv)) if csv.is_file() else set(chosen)
    if read != set(chosen) and (d.out / "train").exists():
        raise ColonMapperError(
            f"{d.out / 'train'}: trained on other cluster links than links={d.links} gives ({csv} holds "
            f"{len(read)}, links={d.links} {len(chosen)}); use another out= or remove that folder"
        )
    write_pairs_csv(csv, chosen, ("cluster_a", "cluster_b"))
    kept = {(a, b) for a, b in auto}
    return {
        "trained_on": d.links,
        "automatic": len(auto),
        "groundtruth": len(truth),
        "precision": len(kept & set(truth)) / len(kept) if kept else 1.0,
        "recall": len(kept & set(truth)) / len(truth) if truth else 1.0,
        "describer": "phantom-pretrained" if start else "tiny images",
    }


def demo_benchmarks(d: DemoRun) -> Path:
    """Retrieval benchmarks from the phantom's ground-truth coverage: intra (exploration_01's withdrawal against
    its entry), cross (against exploration_00's withdrawal) and val (the validation patient)."""
    e0, e1 = d.explorations
    n_phase = d.frames_per_phase
    bench_dir = d.out / "benchmarks"
    wd0 = np.arange(n_phase, 2 * n_phase)
    intra = build_groundtruth_benchmark(
        "intra", e1, np.arange(n_phase, 2 * n_phase, 5), e1, np.arange(0, n_phase, 2), overlap=0.5, min_frame_gap=20
    )
    cross = build_groundtruth_benchmark("cross", e1, np.arange(n_phase, 2 * n_phase, 5), e0, wd0[::2], overlap=0.5)
    vh = d.frames_per_phase // 2
    val_seq = d.out / "phantom_val" / "exploration_00"
    val = build_groundtruth_benchmark(
        "val", val_seq, np.arange(vh, 2 * vh, 4), val_seq, np.arange(0, vh, 2), overlap=0.5, min_frame_gap=20
    )
    for name, b in (("intra", intra), ("cross", cross), ("val", val)):
        save_benchmark(bench_dir / f"{name}.json", b)
    return bench_dir


def demo_model_conf(d: DemoRun) -> dict:
    """On CPU the shipped start's architecture (``train.pretrained``, its backbone, cut, head and frozen stages read
    from its checkpoint) at a small input; ResNet-18 + GeM when training from scratch; ResNet-50 + NetVLAD at
    480x640 on CUDA."""
    if d.dev.type == "cuda" and not d.quick:
        return {
            "arch": "resnet50",
            "aggregation": "netvlad",
            "input_size": [480, 640],
            "pretrained": "none",
            "freeze": "layer1",
        }
    size, start = d.tc["input_size"], d.tc["pretrained"]
    arch = {"arch": "resnet18", "aggregation": "gem", "freeze": "layer1"}
    if start in SHIPPED_WEIGHTS:
        c = read_checkpoint(resolve_checkpoint(start))["config"]
        arch = {k: c[k] for k in ("arch", "crop", "aggregation", "freeze")}
    return {**arch, "input_size": [size, size], "pretrained": start, "views": int(d.tc["views"])}


def demo_train_conf(tc: dict) -> dict:
    """The trainer's settings from the demo's ``train`` block (conf/demo.yaml)."""
    return {
        "mining": {
            "queries_per_epoch": tc["queries_per_epoch"],
            "remine_every": tc["remine_every"],
            "neg_pool": tc["neg_pool"],
            "positive": tc["positive"],
            "negatives": {"source": "same"},
        },
        "optim": {"lr": tc["lr"]},
        "train": {"epochs": tc["epochs"], "batch_size": tc["batch_size"], "patience": 5},
        "augment": RECIPE_AUGMENT if tc["augment"] else {},
    }


#: SIFT inliers that add a frame to a validation node: the validation patient renders at 128 px, and 10 inliers
#: at 256 px (benchmarks/mapping_stats.py) give proportionally fewer
VAL_MIN_MATCHES = 6


def demo_validators(d: DemoRun, model_conf: dict, bench_dir: Path) -> dict:
    """Bayes+R's PR area localizing the validation patient's entry on nodes of its withdrawal (SIFT, built once):
    best.pt is chosen by what the demo measures as well as by retrieval (conf/demo.yaml ``validate_localization``)."""
    if not d.validate_localization:
        return {}
    val = d.out / "phantom_val" / "exploration_00"
    n = d.frames_per_phase // 2
    labels = read_labels(val / "labels.csv")
    nodes_file = bench_dir / "val_nodes.npz"
    if not nodes_file.is_file():
        mask = np.asarray(cv2.imread(str(val / "mask.png"), cv2.IMREAD_GRAYSCALE))
        try:
            nodes, _ = canonical_nodes(open_sequence(val, frames=f"{n}:{2 * n}"), mask, labels, VAL_MIN_MATCHES)
        except ColonMapperError as e:  # the quick demo's 35 frames a phase at 128 px make no node of 3 images
            logger.warning("no localization validation (%s): best.pt is chosen by validation mAP", e)
            return {}
        # the nodes, not a map: no model described them (a map file holds descriptors)
        save_npz_atomic(nodes_file, node_ptr=nodes.node_ptr, image_frames=nodes.image_frames,
                        node_labels=np.asarray(nodes.node_labels, "U16"), edges=nodes.edges)  # fmt: skip
    z = load_npz(nodes_file)
    nodes = TopoMap(z["node_ptr"], z["image_frames"], np.zeros((len(z["image_frames"]), 1), np.float32),
                    z["node_labels"], z["edges"], "validation nodes", str(val))  # fmt: skip
    start = shipped_start(model_conf)
    stored = read_checkpoint(resolve_checkpoint(start)).get("thresholds") if start else None
    th = resolve_thresholds(stored, model_conf["aggregation"])  # the start's: fixed over the epochs
    validate = localization_validator(nodes, val, list(range(0, n, 5)), labels, th,
                                      reject=d.out / "phantom" / "reject")  # fmt: skip
    return {"localization": validate}


def demo_training(d: DemoRun, model_conf: dict, bench_dir: Path) -> list[dict]:
    """Train (or resume) the descriptor on exploration_00's covisibility, validated on the other patient (retrieval
    mAP and localization); returns the history."""
    tc, train_dir = d.tc, d.out / "train"
    _stage("training", (train_dir / "best.pt").is_file() and (train_dir / "history.json").is_file())
    conf = demo_train_conf(tc)
    history = json.loads((train_dir / "history.json").read_text()) if (train_dir / "history.json").is_file() else []
    if trained_epochs(history) < tc["epochs"]:
        covis = [str(d.out / "covis" / "exploration_00" / "covis.npz")]
        res = train(
            model_conf,
            covis,
            train_dir,
            conf=conf,
            data={
                "val_benchmark": str(bench_dir / "val.json"),
                "validators": demo_validators(d, model_conf, bench_dir),
            },
            device=str(d.dev),
            resume=True,
        )
        history = res["history"]
    return history


def demo_retrieval(d: DemoRun, model_conf: dict, bench_dir: Path) -> dict:
    """mAP and recall@k of the trained model, its phantom-pretrained start, the untrained and handcrafted baselines."""
    checkpoints, names = [str(d.out / "train" / "best.pt")], ["trained"]
    start = shipped_start(model_conf)
    if start:  # the start, without fine-tuning, as a row of its own
        checkpoints.append(str(resolve_checkpoint(start)))
        names.append("phantom-pretrained")
    rows = evaluate(
        [str(bench_dir / "intra.json"), str(bench_dir / "cross.json")],
        d.out / "retrieval",
        {
            "checkpoints": checkpoints,
            "baselines": ["untrained", "handcrafted"],
            "device": str(d.dev),
            "names": names,
            "overwrite": True,
            "input_size": int(model_conf["input_size"][0]),  # every network at the trained model's input
        },
    )
    retrieval: dict = {}
    for r in rows:
        retrieval.setdefault(r["model"], {})[r["benchmark"]] = {
            k: r[k] for k in ("mAP", "R@1", "R@5", "R@10", "ap_per_query")
        }
    return retrieval


def _mean_ap(per_query: dict[str, list]):
    """The statistic of a paired bootstrap over queries: mean AP of the selected queries of each benchmark."""

    def stat(sel) -> float:
        v = np.array([per_query[name][i] for _, name, idx in sel for i in idx], dtype=float)
        v = v[np.isfinite(v)]
        return float(v.mean()) if len(v) else float("nan")

    return stat


def retrieval_intervals(retrieval: dict, a: str, b: str, boot: dict) -> dict:
    """``a`` minus ``b`` in mAP per benchmark, each with its paired interval (blocks of consecutive queries)."""
    out = {}
    for bench in ("intra", "cross"):
        pa = {bench: [np.nan if v is None else v for v in retrieval[a][bench]["ap_per_query"]]}
        pb = {bench: [np.nan if v is None else v for v in retrieval[b][bench]["ap_per_query"]]}
        out[bench] = paired_difference(_mean_ap(pa), _mean_ap(pb), [{bench: len(pa[bench])}], **boot)
    return out


def localization_intervals(frames: dict[str, dict], a: str, b: str, boot: dict) -> dict:
    """PR area of method ``a`` minus ``b`` per query and over both, paired over blocks of consecutive frames;
    ``frames[query][method]`` = (predicted labels, scores, true labels, rejected)."""

    def stat(method: str, queries: tuple[str, ...]):
        def f(sel) -> float:
            parts = [(frames[name][method], idx) for _, name, idx in sel if name in queries]
            pred, score, true, rej = (np.concatenate([p[k][idx] for p, idx in parts]) for k in range(4))
            return pr_curve(pred, score, true, rej)["area"]

        return f

    lengths = [{q: len(v[a][0]) for q, v in frames.items()}]
    groups = {q: (q,) for q in frames} | {"both": tuple(frames)}
    return {g: paired_difference(stat(a, qs), stat(b, qs), lengths, **boot) for g, qs in groups.items()}


#: keys ``map`` adds to its statistics that the demo's summary leaves out (it reports the thresholds on their own)
MAP_STEP_KEYS = ("matcher", "s_skip", "thresholds")


def demo_mapping(d: DemoRun, model, th: dict):
    """A map of exploration_01's withdrawal by the ``map`` step with the SIFT matcher; returns (map, statistics)."""
    _, e1 = d.explorations
    n_phase = d.frames_per_phase
    map_dir = d.out / "map"
    _stage("mapping", (map_dir / "map.npz").is_file())
    if not (map_dir / "map.npz").is_file() or load_map(map_dir / "map.npz").fingerprint != model.fingerprint:
        # SIFT inliers calibrated on the phantom (benchmarks/mapping_stats.py): 10 separate neighbours from unrelated
        # frames at 256 px, fewer pixels give proportionally fewer. The phantom moves ~5 mm between frames (a
        # 10 frames/s video): the paper's n_skip=7 is for 25-50 frames/s, here every frame is matched (n_skip=0)
        min_matches = max(6, int(round(10 * d.image_size / 256)))
        map_sequence(
            str(e1),
            map_dir,
            {"checkpoint": str(d.out / "train" / "best.pt"), "frames": f"{n_phase}:{2 * n_phase}",
             "labels": str(e1 / "labels.csv"), "device": str(d.dev), "overwrite": True,
             "mapping": {"s_skip": th["s_skip"], "n_skip": 0, "min_matches": min_matches}},
        )  # fmt: skip
    topo = load_map(map_dir / "map.npz", model.fingerprint)
    stats = json.loads((map_dir / "map_stats.json").read_text())
    return topo, {k: v for k, v in stats.items() if k not in MAP_STEP_KEYS}


def demo_localization(d: DemoRun, model, th: dict, topo) -> tuple[dict, dict, dict]:
    """The other phase (intra) and the other exploration (cross), frames 1 of 5, under every decision rule and
    threshold set; the p_sum decision's outputs and a viewer per query. Returns (p_sum summaries, decision
    rules, threshold sets)."""
    e0, e1 = d.explorations
    n_phase = d.frames_per_phase
    reject_dir = d.out / "phantom" / "reject"
    reject = global_descriptors(model, np.stack([img for _, img in open_sequence(reject_dir)]))
    params = filter_params(th)
    loc, decisions, threshold_sets, frames_of = {}, {}, {}, {}
    map_path = d.out / "map" / "map.npz"
    for name, seq_path, frames in (("intra", e1, f"0:{n_phase}:5"), ("cross", e0, f"{n_phase}:{2 * n_phase}:5")):
        loc_dir = d.out / "localization" / name
        # the default rule as a user runs it: the localize step's files, then a replay a person can step through
        loc[name] = localize(map_path, str(seq_path), loc_dir,
                             {"checkpoint": str(d.out / "train" / "best.pt"), "frames": frames, "reject": str(reject_dir),
                              "labels": str(Path(seq_path) / "labels.csv"), "pr_public_grid": True, "device": str(d.dev),
                              "overwrite": True})  # fmt: skip
        write_viewer(loc_dir, overwrite=True)
        # the other rules and threshold sets beside it, on the descriptors the step cached
        ids, q = global_descriptors(
            model, open_sequence(seq_path, frames=frames), store=loc_dir / "query_descriptors.npz"
        )
        labels = read_labels(Path(seq_path) / "labels.csv")
        decisions[name] = {}
        for decision in DECISIONS:  # the paper's rule (the default) first, the others beside it
            result = localize_descriptors(topo, q, reject, {**params, "decision": decision}, th["si_threshold"])
            summ = evaluate_localization(topo, result, ids, labels, public_grid=True)
            decisions[name][decision] = {
                m: {k: summ[m][k] for k in ("pr_auc", "pr_auc_public_grid", "precision", "recall")}
                for m in ("Bayes", "Bayes+R")
            }
            if decision == FILTER_DEFAULTS["decision"]:  # the default rule's per-frame answers: its intervals
                frames_of[name] = {
                    m: (
                        np.asarray(topo.node_labels)[result["methods"][m]["node"]],
                        result["methods"][m]["score"],
                        np.array([labels.get(int(f), "none") for f in ids]),
                        np.zeros(len(ids), bool) if method_rejected(result, m) is None else method_rejected(result, m),
                    )
                    for m in ("SI+R", "Bayes+R")
                }
        threshold_sets[name] = compare_threshold_sets(topo, q, reject, ids, labels, model)
    loc["intervals"] = localization_intervals(frames_of, "Bayes+R", "SI+R", d.bootstrap)
    return loc, decisions, threshold_sets


def training_record(model_conf: dict, history: list[dict]) -> dict:
    """The summary's training part: the model, and per epoch its loss, validation mAP and time."""
    best_epoch = best_epoch_of(history)
    best = next(h for h in history if h["epoch"] == best_epoch)
    return {
        "model": model_conf,
        "epochs": trained_epochs(history),
        "best_val_map": best["val_map"],
        "best_epoch": best_epoch,
        "start_kept": best_epoch == -1,
        "chosen_by": best.get("chosen_by", "validation mAP"),
        "history": [
            {
                **{k: h[k] for k in ("epoch", "loss", "val_map", "seconds")},
                "val_localization": (h.get("validation_scores") or {}).get("localization"),
            }
            for h in history
        ],  # fmt: skip
    }


def localization_numbers(loc: dict) -> dict:
    """The summary's localization part: per query and method, PR area (also on the authors' grid) and the
    operating point."""
    return {
        k: {
            m: {kk: v[m][kk] for kk in ("pr_auc", "pr_auc_public_grid", "precision", "recall")}
            for m in ("SI", "SI+R", "Bayes", "Bayes+R")
        }
        for k, v in loc.items()
        if k != "intervals"
    }


#: how far a pinned number may move between platforms before a fresh run disagrees with its record: float rounding
#: (thread counts, vector units) reorders a few near-tied similarities, which moves an mAP or a PR area a little and a
#: count by a node or a link; anything larger is a change that must update the record, with a CHANGELOG line
RECORD_TOLERANCE = {"mAP": 0.02, "pr_auc": 0.04, "count": 2, "epoch": 0}


def demo_numbers(summary: dict) -> dict[str, float]:
    """The numbers a demo run is pinned by, flat (``retrieval.trained.cross.mAP`` -> value): every mAP, every PR area,
    the node, link and registration counts, the epoch ``best.pt`` holds and each paired difference."""
    out: dict[str, float] = {}
    for model, per in summary["retrieval"].items():
        for bench, r in per.items():
            out[f"retrieval.{model}.{bench}.mAP"] = r["mAP"]
    for query, per in summary["localization"].items():
        for method, r in per.items():
            out[f"localization.{query}.{method}.pr_auc"] = r["pr_auc"]
    for what, per in summary["intervals"].items():
        kind = "pr_auc" if "PR area" in what else "mAP"
        for on, v in per.items():
            out[f"intervals.{what}.{on}.{kind}"] = v["difference"]
    out["mapping.nodes.count"] = summary["mapping"]["nodes"]
    out["covis.registered.count"] = summary["covis"]["registered"]
    out["links.automatic.count"] = summary["links"]["automatic"]
    out["training.best_epoch.epoch"] = summary["training"].get("best_epoch")
    return out


def record_differences(record: dict[str, float], fresh: dict[str, float], tolerance: dict | None = None) -> list[str]:
    """Where a fresh run's :func:`demo_numbers` leave its record's by more than the tolerance (one line each, naming
    the number, both values and the tolerance); a number one side lacks is a difference too."""
    tol = {**RECORD_TOLERANCE, **(tolerance or {})}
    lines = []
    for key in sorted(set(record) | set(fresh)):
        if key not in record or key not in fresh:
            lines.append(f"{key}: {'only in the fresh run' if key in fresh else 'missing from the fresh run'}")
            continue
        a, b = record[key], fresh[key]
        if a is None or b is None:
            if a != b:
                lines.append(f"{key}: record {a}, fresh {b}")
            continue
        t = tol[key.rsplit(".", 1)[1]]
        if abs(float(a) - float(b)) > t:
            lines.append(f"{key}: record {a:.4f}, fresh {b:.4f} (tolerance {t})")
    return lines


def run_demo(out: str | Path, quick: bool = False, device: str = "auto", conf: dict | None = None) -> dict:
    """The whole pipeline on a phantom patient (``conf`` over conf/demo.yaml: patient_seed, image_size,
    frames_per_phase, train, colmap); writes ``report.md`` and ``summary.json`` under ``out`` and returns the
    summary. Each stage reuses its output on a rerun."""
    t_start = time.time()
    c = merge_conf(load_conf("demo"), conf)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    d = DemoRun(
        out, quick, resolve_device(device), int(c["patient_seed"]), int(c["image_size"]),
        int(c["frames_per_phase"]), dict(c["train"]), dict(c["colmap"]), str(c["links"]),
        int(c["reject_seed_offset"]), dict(c["bootstrap"]), phantom_version=int(c["phantom_version"]),
        validate_localization=bool(c["validate_localization"]),
    )  # fmt: skip
    if quick:  # a short colon keeps consecutive frames close with few frames
        d.image_size, d.frames_per_phase, d.length_mm = 128, 70, 380.0
        d.tc.update(queries_per_epoch=24, remine_every=24, neg_pool=60, epochs=2, input_size=96)

    with d.timed("phantom"):
        demo_phantom(d)
    model_conf = demo_model_conf(d)
    with d.timed("covis"):
        covis_row = demo_covisibility(d)
        links = demo_links(d, model_conf)
    covis_row = {**covis_row, "cluster_links": links["automatic" if d.links == "auto" else "groundtruth"]}
    bench_dir = demo_benchmarks(d)
    with d.timed("training"):
        history = demo_training(d, model_conf, bench_dir)
    with d.timed("retrieval"):
        retrieval = demo_retrieval(d, model_conf, bench_dir)
    with d.timed("mapping"):
        model = load_descriptor(out / "train" / "best.pt", d.dev)
        th = resolve_thresholds(model.thresholds, model.config["aggregation"], "checkpoint")
        logger.info("%s", describe_thresholds(th))
        topo, map_stats = demo_mapping(d, model, th)
    with d.timed("localization"):
        loc, decisions, threshold_sets = demo_localization(d, model, th, topo)
    intervals = {"Bayes+R - SI+R (PR area)": loc["intervals"]}
    if "phantom-pretrained" in retrieval:
        intervals["trained - phantom-pretrained (mAP)"] = retrieval_intervals(
            retrieval, "trained", "phantom-pretrained", d.bootstrap
        )
    for m in retrieval.values():  # per-query APs were for the intervals: the summary keeps the numbers
        for v in m.values():
            v.pop("ap_per_query", None)
    suite = None
    if c.get("suite"):
        with d.timed("suite"):
            suite = demo_suite(d, model_conf)

    summary = {
        "date": date.today().isoformat(),
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, device {d.dev}",
        "quick": quick,
        "phantom": json.loads((out / "phantom" / "summary.json").read_text()),
        "covis": covis_row,
        "links": links,
        "training": training_record(model_conf, history),
        "retrieval": retrieval,
        "mapping": map_stats,
        "thresholds": threshold_summary(th),
        "localization": localization_numbers(loc),
        "intervals": intervals,
        "decision_rules": decisions,
        "threshold_sets": threshold_sets,
        "suite": suite,
        "timings_s": d.timings,
        "total_s": time.time() - t_start,
    }
    write_json_atomic(out / "summary.json", summary)
    write_text_atomic(out / "report.md", render_report(summary, d.bootstrap["level"]))
    return summary


def demo_suite(d: DemoRun, model_conf: dict) -> dict:
    """The trained model and its start on the held-out test cohort (``colonmapper suite``, conf/suite.yaml), at the
    trained model's input; returns the pooled numbers and the comparison with its intervals."""
    checkpoints = [str(d.out / "train" / "best.pt")]
    start = shipped_start(model_conf)
    if start:
        checkpoints.append(start)
    s = run_suite(
        {
            "checkpoints": checkpoints,
            "names": ["trained", "phantom-pretrained"][: len(checkpoints)],
            "input_size": int(model_conf["input_size"][0]),
            "baselines": [],
            "cohort": {"phantom_version": d.phantom_version},
        },  # fmt: skip
        d.out / "suite",
        device=str(d.dev),
        overwrite=True,
    )
    return {
        "seeds": s["seeds"],
        "pooled": {k: v["pooled"] for k, v in s["models"].items()},
        "comparisons": s["comparisons"],
        "methods_compared": {k: v["methods_compared"] for k, v in s["models"].items()},
    }


def compare_threshold_sets(topo, q: np.ndarray, reject: np.ndarray, ids: np.ndarray, labels: dict, model) -> dict:
    """PR area of the four methods with the paper's thresholds, the checkpoint's calibrated ones, the calibrated ones
    with the calibrated likelihood, and that with the window_mode decision (a checkpoint without calibration gives
    the paper's row only). The p_sum decision unless named."""
    agg = model.config["aggregation"]
    sets = {"paper": (paper_thresholds(agg), "paper", "p_sum")}
    if model.thresholds and model.thresholds.get("source") == "calibrated":
        sets["calibrated"] = (model.thresholds, "paper", "p_sum")
        sets["calibrated + likelihood"] = (model.thresholds, "calibrated", "p_sum")
        sets["calibrated + likelihood, window_mode"] = (model.thresholds, "calibrated", "window_mode")
    out = {}
    for name, (th, lik, decision) in sets.items():
        params = filter_params(th, {"likelihood": lik, "decision": decision})
        summ = evaluate_localization(
            topo, localize_descriptors(topo, q, reject, params, th["si_threshold"]), ids, labels
        )
        out[name] = {
            m: {k: summ[m][k] for k in ("pr_auc", "precision", "recall")} for m in ("SI", "SI+R", "Bayes", "Bayes+R")
        }
    return out


def _links_lines(links: dict | None) -> list[str]:
    if not links:
        return []
    return [
        f"Cluster links: `colonmapper link` ({links['describer']} descriptor, SIFT, priors) found {links['automatic']}, "
        f"precision {links['precision']:.3f} recall {links['recall']:.3f} against the {links['groundtruth']} of the "
        f"ground truth; training read the {links['trained_on']} links.",
    ]


def _report_retrieval(s: dict) -> list[str]:
    """The retrieval table."""
    r = s["retrieval"]
    lines = [
        "# ColonMapper demo report",
        "",
        f"Measured {s['date']} on {s['machine']}; total {s['total_s'] / 60:.1f} min.",
        "",
        "## Retrieval (mAP: trapezoidal AP as cirtorch computes it; ground-truth covisibility of the phantom)",
        "",
        "| model | mAP intra | mAP cross | mAP sum | R@1 intra | R@1 cross |",
        "|---|---|---|---|---|---|",
    ]
    for m in [k for k in ("trained", "phantom-pretrained", "untrained", "handcrafted") if k in r]:
        i, c = r[m]["intra"], r[m]["cross"]
        lines.append(
            f"| {m} | {i['mAP']:.3f} | {c['mAP']:.3f} | {i['mAP'] + c['mAP']:.3f} | {i['R@1']:.3f} | {c['R@1']:.3f} |"
        )
    return lines


def _report_covis_training(s: dict) -> list[str]:
    """COLMAP covisibility, the cluster links and the training history."""
    lines: list[str] = []
    cv = s["covis"]
    lines += [
        "",
        "## COLMAP covisibility (training exploration)",
        "",
        f"{cv['registered']}/{cv['frames']} frames registered in {cv['clusters']} cluster(s), {cv['pairs']} pairs, "
        f"pair precision {cv.get('pair_precision', float('nan')):.3f} against ground truth, {cv['seconds']:.0f} s.",
        "",
        *_links_lines(s.get("links")),
        "",
        "## Training",
        "",
        "| epoch | loss | val mAP | val Bayes+R PR area | seconds |",
        "|---|---|---|---|---|",
    ]
    for h in s["training"]["history"]:
        loss = "start" if h["loss"] is None else f"{h['loss']:.4f}"
        loc = "" if h.get("val_localization") is None else f"{h['val_localization']:.3f}"
        lines.append(f"| {h['epoch']} | {loss} | {h['val_map']:.3f} | {loc} | {h['seconds']:.0f} |")
    tr = s["training"]
    if tr.get("start_kept"):
        lines += ["", f"No epoch beat the start on the validation patient ({tr.get('chosen_by', 'validation mAP')}): "
                  "`best.pt` is the start (epoch -1), so the trained model and the phantom-pretrained start below "
                  "are the same network."]  # fmt: skip
    elif tr.get("best_epoch") is not None:
        lines += [
            "",
            f"`best.pt` is epoch {tr['best_epoch']}, the best on the validation patient by {tr.get('chosen_by', 'validation mAP')}"
            " (their mean; epoch -1: the start).",
        ]
    return lines


def _report_map_localization(s: dict) -> list[str]:
    """The map, then localization by method and by decision rule."""
    lines: list[str] = []
    mp = s["mapping"]
    lines += [
        "",
        "## Map",
        "",
        f"{mp['nodes']} nodes, {mp['images_per_node_mean']:.1f} images per node, "
        f"{mp['discarded_nodes']} discarded, regions: {', '.join(mp['regions'])}, "
        f"{mp['frames_per_second']:.1f} frames/s.",
        "",
        "![map](map/map.png)",
        "",
        "## Localization (PR area; precision / recall at the operating point)",
        "",
        "| query | SI | SI+R | Bayes | Bayes+R |",
        "|---|---|---|---|---|",
    ]
    for k, v in s["localization"].items():
        lines.append(
            f"| {k} | "
            + " | ".join(
                f"{v[m]['pr_auc']:.3f} ({v[m]['precision']:.2f} / {v[m]['recall']:.2f})"
                for m in ("SI", "SI+R", "Bayes", "Bayes+R")
            )
            + " |"
        )
    lines += [
        "",
        f"Bayes / Bayes+R PR area by decision rule (p_sum: the paper's; {FILTER_DEFAULTS['decision']}: the default):",
        "",
        "| query | " + " | ".join(f"{d}: Bayes / +R" for d in s["decision_rules"]["intra"]) + " |",
        "|---|" + "---|" * len(s["decision_rules"]["intra"]),
    ]
    for k, v in s["decision_rules"].items():
        lines.append(
            f"| {k} | "
            + " | ".join(f"{r['Bayes']['pr_auc']:.3f} / {r['Bayes+R']['pr_auc']:.3f}" for r in v.values())
            + " |"
        )
    return lines


def _report_thresholds(s: dict) -> list[str]:
    """The thresholds used and the threshold sets compared."""
    lines: list[str] = []
    th = s["thresholds"]
    lines += [
        "",
        f"Thresholds used above: {th['source']} (s_skip {th['s_skip']:.3f}, score_threshold "
        f"{th['score_threshold']:.3f}, low_score {th['low_score']:.3f}, si_threshold {th['si_threshold']:.3f}). "
        "PR area (precision / recall at the operating point) by threshold set (p_sum decision unless named); a PR curve sweeps "
        "the acceptance score, so SI's area does not depend on its threshold, only its operating point does:",
        "",
        "| query | set | SI | SI+R | Bayes | Bayes+R |",
        "|---|---|---|---|---|---|",
    ]
    for k, v in s.get("threshold_sets", {}).items():
        for name, res in v.items():
            lines.append(
                f"| {k} | {name} | "
                + " | ".join(
                    f"{res[m]['pr_auc']:.3f} ({res[m]['precision']:.2f} / {res[m]['recall']:.2f})"
                    for m in ("SI", "SI+R", "Bayes", "Bayes+R")
                )
                + " |"
            )
    lines += ["", "![calibration](train/calibration.png)"]
    return lines


def _report_intervals(s: dict, level: float) -> list[str]:
    """The paired differences, and the held-out cohort where the suite ran."""
    lines: list[str] = []
    lines += ["", f"## Differences with their {level:.0%} paired intervals", "",
              "Blocks of consecutive queries (frames) resampled; a difference is a claim only where its interval "
              "excludes 0.", "", "| difference | on | value [interval], verdict |", "|---|---|---|"]  # fmt: skip
    for what, per in s.get("intervals", {}).items():
        for on, v in per.items():
            lines.append(f"| {what} | {on} | {describe_difference(v)} |")
    if s.get("suite"):
        su = s["suite"]
        lines += ["", f"## On the held-out test cohort (patients {', '.join(map(str, su['seeds']['measured']))})", ""]
        for name, p in su["pooled"].items():
            loc = p["localization"]["all"]
            lines.append(
                f"- {name}: mAP intra {p['retrieval']['intra']['mAP']:.3f}, cross {p['retrieval']['cross']['mAP']:.3f};"
                f" PR area SI+R {loc['SI+R']['pr_auc']:.3f}, Bayes+R {loc['Bayes+R']['pr_auc']:.3f}"
            )
        for pair, metrics in su["comparisons"].items():
            for key in ("retrieval.intra.mAP", "retrieval.cross.mAP", "localization.all.Bayes+R.pr_auc"):
                lines.append(f"- {pair}, {key}: {describe_difference(metrics[key])}")
    return lines


def _report_figures(s: dict) -> list[str]:
    """The figures, the viewers and the stage times."""
    lines: list[str] = []
    lines += [
        "",
        "![PR intra](localization/intra/pr.png) ![PR cross](localization/cross/pr.png)",
        "",
        "![probability evolution](localization/cross/probability.png)",
        "",
        "Step through a localization frame by frame: [intra](localization/intra/viewer.html), "
        "[cross](localization/cross/viewer.html) (self-contained pages, open them in a browser).",
        "",
        "Stage times (s): " + ", ".join(f"{k} {v:.0f}" for k, v in s["timings_s"].items()),
        "",
    ]
    return lines


def render_report(s: dict, level: float) -> str:
    """The demo's report.md: every number of ``s`` (its summary) in tables, with the figures."""
    sections = (_report_retrieval(s), _report_covis_training(s), _report_map_localization(s), _report_thresholds(s),
                _report_intervals(s, level), _report_figures(s))  # fmt: skip
    return "\n".join(line for section in sections for line in section)


def run(cfg: DictConfig) -> None:
    conf = {k: OmegaConf.to_container(cfg[k]) for k in ("train", "colmap")}
    conf.update(
        {
            k: int(cfg[k])
            for k in ("patient_seed", "image_size", "frames_per_phase", "reject_seed_offset", "phantom_version")
        }
    )
    conf.update(links=str(cfg.links), suite=bool(cfg.suite), bootstrap=OmegaConf.to_container(cfg.bootstrap),
                validate_localization=bool(cfg.validate_localization))  # fmt: skip
    s = run_demo(cfg.out, bool(cfg.quick), cfg.device, conf)
    print(render_report(s, float(cfg.bootstrap.level)))
    print(f"wrote {cfg.out}/report.md and {cfg.out}/summary.json (every number above), figures under {cfg.out}/")
