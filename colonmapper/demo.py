"""``colonmapper demo``: the whole system on a phantom patient, on a CPU, with one report.

Stages (each reused on a rerun when its output exists): phantom -> COLMAP covisibility of the training
exploration -> training of a small descriptor -> retrieval mAP (intra / cross) against the untrained and
handcrafted baselines -> a map from one withdrawal -> localization of the other phase (intra) and the
other exploration (cross) with SI, SI+R, Bayes, Bayes+R -> report.md and summary.json.
"""

from __future__ import annotations

import json
import logging
import os
import platform
import time
from datetime import date
from pathlib import Path

import cv2
import numpy as np
from omegaconf import DictConfig, OmegaConf

from .thresholds import describe as describe_thresholds
from .thresholds import filter_params, paper_thresholds, resolve_thresholds
from .thresholds import summary as threshold_summary
from .utils import resolve_device, write_json_atomic, write_text_atomic

logger = logging.getLogger("colonmapper.demo")


def _stage(name: str, done: bool):
    logger.info("== %s%s", name, " (reusing existing output)" if done else "")


def run_demo(
    out: str | Path,
    quick: bool = False,
    device: str = "auto",
    seed: int = 7,
    image_size: int = 256,
    frames_per_phase: int = 300,
    train_conf: dict | None = None,
    colmap_conf: dict | None = None,
) -> dict:
    from colonmapper.colmap_covis import default_conf as covis_default
    from colonmapper.colmap_covis import reconstruct_all
    from colonmapper.data import open_sequence, read_labels
    from colonmapper.evaluation import build_groundtruth_benchmark, save_benchmark
    from colonmapper.evaluation.run import evaluate
    from colonmapper.localization import DECISIONS
    from colonmapper.localization.run import evaluate_localization, localize_descriptors, write_outputs
    from colonmapper.localization.viewer import write_viewer
    from colonmapper.mapping import MapperConfig, SiftMatcher, build_map, load_map
    from colonmapper.mapping.figures import map_figure
    from colonmapper.models import cached_descriptors, describe_images, load_descriptor
    from colonmapper.models.networks import phantom_weights
    from colonmapper.phantom import generate
    from colonmapper.train import train
    from colonmapper.train.pretrain import RECIPE_AUGMENT

    t_start = time.time()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    dev = resolve_device(device)
    tc = {
        "queries_per_epoch": 240,
        "remine_every": 120,
        "neg_pool": 600,
        "epochs": 4,
        "batch_size": 4,
        "lr": 1e-4,
        "input_size": 128,
        "positive": "easy",
        "pretrained": "phantom",
        "augment": False,
        **(train_conf or {}),
    }
    length_mm = None
    if quick:  # a short colon keeps consecutive frames close with few frames
        image_size, frames_per_phase, length_mm = 128, 70, 380.0
        tc.update(queries_per_epoch=24, remine_every=24, neg_pool=60, epochs=2, input_size=96)
    timings = {}

    # 1. phantom: a patient, two explorations, a reject set
    ph = out / "phantom"
    t0 = time.time()
    _stage("phantom", (ph / "summary.json").is_file())
    if not (ph / "summary.json").is_file():
        generate(
            {
                "patient": {"seed": seed, "length_mm": length_mm},
                "explorations": 2,
                "image_size": image_size,
                "frames_per_phase": frames_per_phase,
                "reject": {"count": 25 if not quick else 6, "seed_offset": 1000},
            },
            ph,
            overwrite=True,
        )
    # a second, small patient only validates (chooses best.pt): never a frame the model trains on or is tested on
    val_ph = out / "phantom_val"
    if not (val_ph / "summary.json").is_file():
        generate(
            {
                "patient": {"seed": seed + 1, "length_mm": length_mm},
                "explorations": 1,
                "image_size": 128,
                "frames_per_phase": frames_per_phase // 2,
                "reject": {"count": 0, "seed_offset": 1000},
            },
            val_ph,
            overwrite=True,
        )
    timings["phantom"] = time.time() - t0
    e0, e1 = ph / "exploration_00", ph / "exploration_01"
    n_phase = frames_per_phase

    # 2. COLMAP covisibility of the training exploration (exploration_00, both phases)
    t0 = time.time()
    cov_dir = out / "covis"
    _stage("COLMAP covisibility", (cov_dir / "exploration_00" / "done.json").is_file())
    rows = reconstruct_all(
        [str(e0)], cov_dir, {**covis_default, "device": str(dev), **(colmap_conf or {})}, workers=1, resume=True
    )
    if "error" in rows[0]:
        raise RuntimeError(rows[0]["error"])
    covis_row = rows[0]
    # the person who links clusters by hand is stood in for by the phantom's ground truth
    from colonmapper.colmap_covis import load_covis, write_pairs_csv
    from colonmapper.colmap_covis.covisibility import cluster_links_from_groundtruth

    links = cluster_links_from_groundtruth(load_covis(cov_dir / "exploration_00" / "covis.npz"), e0)
    write_pairs_csv(cov_dir / "exploration_00" / "cluster_links.csv", links, ("cluster_a", "cluster_b"))
    covis_row = {**covis_row, "cluster_links": len(links)}
    timings["covis"] = time.time() - t0

    # 3. retrieval benchmarks from ground truth (phantom coverage)
    bench_dir = out / "benchmarks"
    wd0 = np.arange(n_phase, 2 * n_phase)
    intra = build_groundtruth_benchmark(
        "intra", e1, np.arange(n_phase, 2 * n_phase, 5), e1, np.arange(0, n_phase, 2), overlap=0.5, min_frame_gap=20
    )
    cross = build_groundtruth_benchmark("cross", e1, np.arange(n_phase, 2 * n_phase, 5), e0, wd0[::2], overlap=0.5)
    vh = frames_per_phase // 2
    val = build_groundtruth_benchmark(
        "val",
        val_ph / "exploration_00",
        np.arange(vh, 2 * vh, 4),
        val_ph / "exploration_00",
        np.arange(0, vh, 2),
        overlap=0.5,
        min_frame_gap=20,
    )
    for name, b in (("intra", intra), ("cross", cross), ("val", val)):
        save_benchmark(bench_dir / f"{name}.json", b)

    # 4. training: ResNet-18 + GeM at a small input on CPU; ResNet-50 + NetVLAD at 480x640 on CUDA
    t0 = time.time()
    train_dir = out / "train"
    if dev.type == "cuda" and not quick:
        model_conf = {
            "arch": "resnet50",
            "aggregation": "netvlad",
            "input_size": [480, 640],
            "pretrained": "none",
            "freeze": "layer1",
        }
    else:  # the shipped phantom-pretrained backbone (benchmarks/learning.py: the best start measured)
        model_conf = {
            "arch": "resnet18",
            "aggregation": "gem",
            "input_size": [tc["input_size"], tc["input_size"]],
            "pretrained": tc["pretrained"],
            "freeze": "layer1",
        }
    _stage("training", (train_dir / "best.pt").is_file() and (train_dir / "history.json").is_file())
    conf = {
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
    history = json.loads((train_dir / "history.json").read_text()) if (train_dir / "history.json").is_file() else []
    if len(history) < tc["epochs"]:
        res = train(
            model_conf,
            [str(cov_dir / "exploration_00" / "covis.npz")],
            train_dir,
            conf,
            str(bench_dir / "val.json"),
            str(dev),
            resume=True,
        )
        history = res["history"]
    timings["training"] = time.time() - t0

    # 5. retrieval evaluation against the baselines
    t0 = time.time()
    ev_dir = out / "retrieval"
    checkpoints, names = [str(train_dir / "best.pt")], ["trained"]
    if model_conf["pretrained"] == "phantom":  # the start, without fine-tuning, as a row of its own
        checkpoints.append(str(phantom_weights()))
        names.append("phantom-pretrained")
    rows = evaluate(
        [str(bench_dir / "intra.json"), str(bench_dir / "cross.json")],
        checkpoints,
        ["untrained", "handcrafted"],
        ev_dir,
        str(dev),
        names=names,
        overwrite=True,
    )
    retrieval = {}
    for r in rows:
        retrieval.setdefault(r["model"], {})[r["benchmark"]] = {k: r[k] for k in ("mAP", "R@1", "R@5", "R@10")}
    timings["retrieval"] = time.time() - t0

    # 6. map from exploration_01's withdrawal with the offline SIFT matcher
    t0 = time.time()
    model = load_descriptor(train_dir / "best.pt", dev)
    th = resolve_thresholds(model.thresholds, model.config["aggregation"], "checkpoint")
    logger.info("%s", describe_thresholds(th))
    map_dir = out / "map"
    seq_map = open_sequence(e1, frames=f"{n_phase}:{2 * n_phase}")
    _stage("mapping", (map_dir / "map.npz").is_file())
    if not (map_dir / "map.npz").is_file() or load_map(map_dir / "map.npz").fingerprint != model.fingerprint:
        _, desc = cached_descriptors(model, seq_map, map_dir / "descriptors.npz")
        mask = np.asarray(cv2.imread(str(e1 / "mask.png"), 0))
        s_skip = th["s_skip"]
        # SIFT inliers calibrated on the phantom (benchmarks/mapping_stats.py): 10 separate neighbours from unrelated
        # frames at 256 px, fewer pixels give proportionally fewer. The phantom moves ~5 mm between frames (a
        # 10 frames/s video): the paper's n_skip=7 is for 25-50 frames/s, here every frame is matched (n_skip=0)
        min_matches = max(6, int(round(10 * image_size / 256)))
        topo, map_stats = build_map(
            seq_map,
            desc,
            SiftMatcher(mask),
            MapperConfig(s_skip=s_skip, n_skip=0, min_matches=min_matches),
            model.fingerprint,
            read_labels(e1 / "labels.csv"),
        )
        topo.save(map_dir / "map.npz", overwrite=True)
        write_json_atomic(map_dir / "map_stats.json", map_stats)
    topo = load_map(map_dir / "map.npz", model.fingerprint)
    map_stats = json.loads((map_dir / "map_stats.json").read_text())
    map_figure(topo, map_dir / "map.png")
    timings["mapping"] = time.time() - t0

    # 7. localization: the other phase (intra) and the other exploration (cross), frames 1 of 5
    t0 = time.time()
    rej_seq = open_sequence(ph / "reject")
    reject = describe_images(model, np.stack([img for _, img in rej_seq]))
    params = filter_params(th)
    loc, decisions, threshold_sets = {}, {}, {}
    for name, seq_path, frames in (("intra", e1, f"0:{n_phase}:5"), ("cross", e0, f"{n_phase}:{2 * n_phase}:5")):
        seq = open_sequence(seq_path, frames=frames)
        ids, q = cached_descriptors(model, seq, out / "localization" / name / "query_descriptors.npz")
        labels = read_labels(Path(seq_path) / "labels.csv")
        decisions[name] = {}
        for decision in DECISIONS:  # the paper's rule (the default) first, the others beside it
            result = localize_descriptors(topo, q, reject, {**params, "decision": decision}, th["si_threshold"])
            summ = evaluate_localization(topo, result, ids, labels, public_grid=True)
            decisions[name][decision] = {
                m: {k: summ[m][k] for k in ("pr_auc", "pr_auc_public_grid", "precision", "recall")}
                for m in ("Bayes", "Bayes+R")
            }
            if decision == "p_sum":
                inputs = {"map": str((map_dir / "map.npz").resolve()), "sequence": str(Path(seq_path).resolve())}
                write_outputs(
                    out / "localization" / name,
                    topo,
                    result,
                    {**summ, "inputs": {**inputs, "frames": frames}},
                    ids,
                    labels,
                )
                write_viewer(out / "localization" / name, overwrite=True)  # a replay a person can step through
                loc[name] = summ
        threshold_sets[name] = compare_threshold_sets(topo, q, reject, ids, labels, model)
    timings["localization"] = time.time() - t0

    summary = {
        "date": date.today().isoformat(),
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, device {dev}",
        "quick": quick,
        "phantom": json.loads((ph / "summary.json").read_text()),
        "covis": covis_row,
        "training": {
            "model": model_conf,
            "epochs": len(history),
            "best_val_map": max(h["val_map"] for h in history),
            "history": [{k: h[k] for k in ("epoch", "loss", "val_map", "seconds")} for h in history],
        },
        "retrieval": retrieval,
        "mapping": map_stats,
        "thresholds": threshold_summary(th),
        "localization": {
            k: {
                m: {kk: v[m][kk] for kk in ("pr_auc", "pr_auc_public_grid", "precision", "recall")}
                for m in ("SI", "SI+R", "Bayes", "Bayes+R")
            }
            for k, v in loc.items()
        },
        "decision_rules": decisions,
        "threshold_sets": threshold_sets,
        "timings_s": timings,
        "total_s": time.time() - t_start,
    }
    write_json_atomic(out / "summary.json", summary)
    write_text_atomic(out / "report.md", render_report(summary))
    return summary


def compare_threshold_sets(topo, q: np.ndarray, reject: np.ndarray, ids: np.ndarray, labels: dict, model) -> dict:
    """PR area of the four methods with the paper's thresholds, the checkpoint's calibrated ones, the calibrated ones
    with the calibrated likelihood, and that with the window_mode decision (a checkpoint without calibration gives
    the paper's row only). The p_sum decision unless named."""
    from colonmapper.localization.run import evaluate_localization, localize_descriptors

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


def render_report(s: dict) -> str:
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
    cv = s["covis"]
    lines += [
        "",
        "## COLMAP covisibility (training exploration)",
        "",
        f"{cv['registered']}/{cv['frames']} frames registered in {cv['clusters']} cluster(s), {cv['pairs']} pairs, "
        f"pair precision {cv.get('pair_precision', float('nan')):.3f} against ground truth, {cv['seconds']:.0f} s.",
        "",
        "## Training",
        "",
        "| epoch | loss | val mAP | seconds |",
        "|---|---|---|---|",
    ]
    for h in s["training"]["history"]:
        lines.append(f"| {h['epoch']} | {h['loss']:.4f} | {h['val_map']:.3f} | {h['seconds']:.0f} |")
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
        "Bayes / Bayes+R PR area by decision rule (p_sum: the paper's default):",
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
    return "\n".join(lines)


def run(cfg: DictConfig) -> None:
    s = run_demo(
        cfg.out,
        bool(cfg.quick),
        cfg.device,
        int(cfg.patient_seed),
        int(cfg.image_size),
        int(cfg.frames_per_phase),
        OmegaConf.to_container(cfg.train),
        OmegaConf.to_container(cfg.colmap),
    )
    print(render_report(s))
    print(f"wrote {cfg.out}/report.md and {cfg.out}/summary.json (every number above), figures under {cfg.out}/")
