"""Learning benchmark: does training generalise to patients the model never saw, and which of the paper's
choices matter? ResNet-18 + GeM (or, with --start, an ImageNet EfficientNet-Lite) at 96 px on CPU, phantom
patients rendered at 128 px.

Patients (phantom seeds), each used for one role only:
  pretrain 1000..1008  one exploration each: the phantom-pretrained backbone (train/pretrain.py), 1008 validates it
  train    100..103    two explorations each: fine-tuning data (ground-truth covisibility within each exploration
                       and across the two, as a person's labelled pairs would give)
  val      150, 151    two explorations each: validation (chooses best.pt, early stopping, and the best configuration)
                       for every fine-tuning run: 1 withdrawal frame of 2 of each, against the other exploration
  test     300, 301    two explorations: intra (withdrawal vs entry of exploration 0) and cross (withdrawal of
                       exploration 1 vs withdrawal of exploration 0); the reported numbers, never used to choose

Rows: untrained (random weights), handcrafted (bag of RootSIFT words), the start without fine-tuning, the recipe and its
ablations (positives easy / semihard / hard, negatives same / other sequence, GeM / NetVLAD / MixVPR / BoQ, triplet /
multi-similarity loss; 3 seeds each), the
recipe's parts removed one at a time (augmentation, schedule, pretraining, data: 1 seed), the old demo recipe, and
as a ceiling SIFT + RANSAC re-ranking of the recipe's top 20 (a number to compare to, not a method to ship).

    python benchmarks/learning.py            # about 80 min on 2 cores; writes results/learning.json, docs/learning.png
    python benchmarks/learning.py --quick    # smoke test, a few minutes
    python benchmarks/learning.py --start effl2:blocks5   # every row from the untuned ImageNet Lite2 instead
    python benchmarks/learning.py --only "MixVPR,BoQ,multi-similarity loss" --name learning_heads  # + the recipe
"""

from __future__ import annotations

import argparse
import copy
import json
import logging
import shlex
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RESULTS, report, untuned_checkpoint  # noqa: E402

from colonmapper.conf import load_conf, merge_conf  # noqa: E402
from colonmapper.data import FrameCache  # noqa: E402
from colonmapper.evaluation import (  # noqa: E402  # noqa: E402  # noqa: E402
    benchmark_similarity,
    build_groundtruth_benchmark,  # noqa: E402
    handcrafted_describer,
    merge_benchmarks,
    model_describer,
    retrieval_metrics,
    save_benchmark,
    untrained_model,
)
from colonmapper.mapping import SiftMatcher  # noqa: E402
from colonmapper.models import load_descriptor  # noqa: E402
from colonmapper.train import (
    RECIPE_AUGMENT,
    covis_file,
    cross_covis_file,
    held_out_benchmark,  # noqa: E402
    prepare_cohort,
    pretrain,
    train,  # noqa: E402
)

DOCS = Path(__file__).resolve().parent.parent / "docs"
logger = logging.getLogger("learning")

PHANTOM = {"image_size": 128, "frames_per_phase": 250}
MODEL = {"arch": "resnet18", "crop": "layer3", "aggregation": "gem", "input_size": [96, 96], "freeze": "layer1"}
RECIPE = {
    "mining": {
        "positive": "hard",
        "queries_per_epoch": 400,
        "remine_every": 400,
        "neg_pool": 1000,
        "num_negatives": 5,
        "negatives": {"source": "same"},
    },
    "optim": {"lr": 1e-4, "schedule": "cosine", "warmup_steps": 20},
    "train": {"epochs": 3, "batch_size": 8, "patience": 3},
    "augment": RECIPE_AUGMENT,
}
RECIPE_ROW = "recipe (hard, same, GeM)"
# name -> (overrides of MODEL, overrides of RECIPE, training patients, seeds); "pretrained" stands for the backbone
ABLATION = {
    RECIPE_ROW: ({}, {}, "all", 3),
    "easy positives": ({}, {"mining": {"positive": "easy"}}, "all", 3),
    "semihard positives": ({}, {"mining": {"positive": "semihard"}}, "all", 3),
    "other-sequence negatives": ({}, {"mining": {"negatives": {"source": "other"}}}, "all", 3),
    "NetVLAD": ({"aggregation": "netvlad", "num_clusters": 64}, {}, "all", 3),
    "MixVPR": ({"aggregation": "mixvpr"}, {}, "all", 3),
    "BoQ": ({"aggregation": "boq"}, {}, "all", 3),
    "multi-similarity loss": ({}, {"train": {"loss": "multisimilarity"}}, "all", 3),
    "- augmentation": ({}, {"augment": {"enabled": False}}, "all", 1),
    "- schedule (constant lr)": ({}, {"optim": {"schedule": "constant", "warmup_steps": 0}}, "all", 1),
    "- pretraining (from scratch)": ({"pretrained": "none"}, {"optim": {"lr": 3e-4}}, "all", 1),
    "- cross-exploration positives": ({}, {}, "no_cross", 1),
    "- data (1 patient)": ({}, {}, "one", 1),
    "batch 4 queries (instead of 8)": ({}, {"train": {"batch_size": 4}}, "all", 1),
    "10 negatives per query (instead of 5)": ({}, {"mining": {"num_negatives": 10}}, "all", 1),
    "old demo recipe (scratch, 1 patient, no aug.)": (
        {"pretrained": "none"},
        {"augment": {"enabled": False}, "optim": {"schedule": "constant", "warmup_steps": 0, "lr": 1e-4}},
        "one",
        1,
    ),
}
SEEDS = {"train": [100, 101, 102, 103], "val": [150, 151], "test": [300, 301]}


def benchmarks(test_dirs: dict[int, list[Path]], n: int, out: Path) -> dict[str, Path]:
    """Intra and cross benchmark files of every test patient."""
    files = {}
    for seed, (e0, e1) in test_dirs.items():
        wd = np.arange(n, 2 * n)
        intra = held_out_benchmark(f"intra_{seed}", e0, n)
        cross = build_groundtruth_benchmark(f"cross_{seed}", e1, wd[::5], e0, wd[::2], overlap=0.5)
        for b in (intra, cross):
            files[b["name"]] = save_benchmark(out / f"{b['name']}.json", b)
    return files


def evaluate_describer(describe, benches: dict[str, dict]) -> dict:
    """Per-benchmark metrics and the mean intra / cross mAP over test patients."""
    per = {name: retrieval_metrics(benchmark_similarity(b, describe), b) for name, b in benches.items()}
    return {
        "per_benchmark": {k: {m: v[m] for m in ("mAP", "R@1")} for k, v in per.items()},
        "intra": float(np.mean([v["mAP"] for k, v in per.items() if k.startswith("intra")])),
        "cross": float(np.mean([v["mAP"] for k, v in per.items() if k.startswith("cross")])),
    }


def score_overlap(describe, benches: dict[str, dict], bins: int = 100) -> dict:
    """Scores of positives and of the other database images on the cross benchmarks; their histogram overlap
    (the shared area of the two normalised histograms: 0 separates perfectly, 1 is indistinguishable)."""
    pos, neg = [], []
    for name, b in benches.items():
        if not name.startswith("cross"):
            continue
        sim = benchmark_similarity(b, describe)
        for i, p in enumerate(b["positives"]):
            is_pos = np.zeros(sim.shape[1], bool)
            is_pos[p] = True
            ok = np.isfinite(sim[i])
            pos.append(sim[i][is_pos & ok])
            neg.append(sim[i][~is_pos & ok])
    pos, neg = np.concatenate(pos), np.concatenate(neg)
    lo, hi = float(min(pos.min(), neg.min())), float(max(pos.max(), neg.max()))
    hp, _ = np.histogram(pos, bins, (lo, hi))
    hn, _ = np.histogram(neg, bins, (lo, hi))
    overlap = float(np.minimum(hp / hp.sum(), hn / hn.sum()).sum())
    return {
        "overlap": overlap,
        "positive_mean": float(pos.mean()),
        "negative_mean": float(neg.mean()),
        "positive_q10_q50_q90": np.quantile(pos, [0.1, 0.5, 0.9]).tolist(),
        "negative_q10_q50_q90": np.quantile(neg, [0.1, 0.5, 0.9]).tolist(),
    }


def sift_rerank(describe, benches: dict[str, dict], cache: FrameCache, top: int = 20) -> dict:
    """The descriptor's top ``top`` re-ranked by SIFT + RANSAC inliers (ties keep the descriptor's order)."""
    matcher = SiftMatcher(None)
    out = {}
    for name, b in benches.items():
        sim = benchmark_similarity(b, describe)
        seqs = b["sequences"]
        for i, (qs, qf) in enumerate(b["queries"]):
            cand = np.argsort(-sim[i])[:top]
            qimg = cache.get(seqs[qs], [int(qf)])[0]
            inl = np.array(
                [matcher(qimg, cache.get(seqs[b["database"][j][0]], [int(b["database"][j][1])])[0]) for j in cand],
                np.float64,
            )
            sim[i, cand] = 10.0 + inl + 1e-3 * sim[i, cand]  # above every other score, by inliers
        out[name] = retrieval_metrics(sim, b)
    return {
        "per_benchmark": {k: {m: v[m] for m in ("mAP", "R@1")} for k, v in out.items()},
        "intra": float(np.mean([v["mAP"] for k, v in out.items() if k.startswith("intra")])),
        "cross": float(np.mean([v["mAP"] for k, v in out.items() if k.startswith("cross")])),
    }


def curve(history: list[dict], start: dict | None) -> list[dict]:
    """Held-out (test) mAP after each epoch against cumulative training minutes (mining + steps, no evaluation)."""
    pts = [] if start is None else [{"minutes": 0.0, "intra": start["intra"], "cross": start["cross"], "val": None}]
    t = 0.0
    for h in (h for h in history if h["epoch"] >= 0):  # the start's validation (epoch -1) is the start point
        t += (h["mining_seconds"] + h["train_seconds"]) / 60
        mon = h.get("monitor") or {}
        pts.append(
            {
                "minutes": t,
                "val": h["val_map"],
                "intra": float(np.mean([v["mAP"] for k, v in mon.items() if k.startswith("intra")])),
                "cross": float(np.mean([v["mAP"] for k, v in mon.items() if k.startswith("cross")])),
            }
        )
    return pts


def figure(curves: dict[str, list[dict]], path: Path, baselines: dict[str, float], offset: dict[str, float]) -> None:
    """Held-out mAP against training minutes; a fine-tuning curve starts where its pretraining ended (``offset``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(14, 5.2))
    colours = plt.get_cmap("tab20").colors
    for ax, key in zip(axes, ("cross", "intra")):
        for i, (name, pts) in enumerate(curves.items()):
            x0 = offset.get(name, 0.0)
            ax.plot(
                [x0 + p["minutes"] for p in pts],
                [p[key] for p in pts],
                marker="o",
                ms=3,
                lw=1.4,
                color=colours[(2 * i) % 20 if i < 10 else (2 * i - 19) % 20],
                ls="-" if i < 7 else "--",
                label=name,
            )
        for name, v in baselines.items():
            ax.axhline(
                v[key],
                ls=":",
                lw=1.2,
                color={"untrained": "grey", "handcrafted": "black"}.get(name, "red"),
                label=f"{name} ({v[key]:.3f})",
            )
        ax.set_xlabel("training minutes, 2 CPU cores (fine-tuning starts after pretraining)")
        ax.set_ylabel(f"held-out {key} mAP (mean of 2 test patients)")
        ax.set_title(f"{key}-sequence retrieval on patients never trained on")
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def figure_offsets(curves: dict[str, list[dict]], ablation: dict) -> dict[str, float]:
    """Fine-tuning from the pretrained backbone starts after the pretraining's minutes."""
    pre = next((k for k in curves if k.startswith("pretraining")), None)
    end = curves[pre][-1]["minutes"] if pre else 0.0
    return {k: end for k, (m, _, _, _) in ablation.items() if m.get("pretrained") != "none" and k in curves}


def choose_on_validation(results: dict[str, dict]) -> str:
    """The configuration of highest validation mAP (each run's best epoch, mean over its seeds): test patients never
    choose anything."""
    return max(results, key=lambda k: float(np.mean([r["best_val_map"] for r in results[k]["runs"]])))


# (statement, a, b): does row a beat row b? The paper's training claims ...
PAPER_CLAIMS = (
    ("hard positives beat easy positives", RECIPE_ROW, "easy positives"),
    ("hard positives beat semihard positives", RECIPE_ROW, "semihard positives"),
    ("same-sequence negatives beat other-sequence negatives", RECIPE_ROW, "other-sequence negatives"),
    ("NetVLAD beats GeM", "NetVLAD", RECIPE_ROW),
)
# ... and the heads and loss this framework adds as options, each against the paper's recipe on the same budget
OPTIONS = (
    ("MixVPR beats GeM", "MixVPR", RECIPE_ROW),
    ("BoQ beats GeM", "BoQ", RECIPE_ROW),
    ("the multi-similarity loss beats the triplet loss", "multi-similarity loss", RECIPE_ROW),
)


def claims(results: dict[str, dict], statements: tuple = PAPER_CLAIMS) -> list[dict]:
    """Each statement with the numbers that decide it here (mean of intra + cross mAP over seeds; it holds when the
    difference exceeds the sum of the two rows' seed standard deviations); statements whose rows did not run are
    left out."""

    def stat(name):
        runs = results[name]["runs"]
        v = np.array([r["intra"] + r["cross"] for r in runs])
        return float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else 0.0

    rows = []
    for claim, a, b in statements:
        if a not in results or b not in results:
            continue
        (ma, sa), (mb, sb) = stat(a), stat(b)
        diff = ma - mb
        verdict = "holds" if diff > sa + sb else ("reversed" if -diff > sa + sb else "within the seeds' spread")
        rows.append(
            {
                "claim": claim,
                "a": a,
                "mAP_sum_a": f"{ma:.3f} ± {sa:.3f}",
                "b": b,
                "mAP_sum_b": f"{mb:.3f} ± {sb:.3f}",
                "difference": round(diff, 4),
                "verdict": verdict,
            }
        )
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="smoke test: tiny cohort, 1 epoch, 1 seed")
    ap.add_argument("--out", default="benchmarks/_learning", help="cohort, checkpoints and logs (reused on a rerun)")
    ap.add_argument("--only", default=None, help="comma-separated ablation names to run (default: all)")
    ap.add_argument("--name", default=None, help="results/<name>.json of an --only run (default learning_only)")
    ap.add_argument(
        "--start",
        default="scratch",
        help="scratch (a ResNet-18 pretrained on phantom patients from random weights first) or an ImageNet start "
        "from its pip package, model[:crop] (effl2:blocks5): every row fine-tunes it untuned (results/learning_<start>.json)",
    )
    ap.add_argument("--figure-only", action="store_true", help="redraw docs/learning.png from results/learning.json")
    ap.add_argument(
        "--reselect",
        action="store_true",
        help="rechoose the best configuration of results/learning.json on validation and recompute its claims",
    )
    args = ap.parse_args()
    if args.name is not None and (not args.only or args.name == "learning" or not args.name.startswith("learning")):
        ap.error("--name: only with --only, a name starting with 'learning' other than 'learning' itself")
    imagenet = args.start != "scratch"
    if imagenet and args.start.partition(":")[0] not in ("effl0", "effl2"):
        ap.error(f"--start {args.start!r}: expected scratch, effl0[:crop] or effl2[:crop]")
    if args.reselect:
        d = json.loads((RESULTS / "learning.json").read_text())
        best_name = choose_on_validation(d["ablation"])
        if best_name != d["targets"]["best"]:
            sys.exit(f"validation chooses '{best_name}', not the stored '{d['targets']['best']}': rerun the benchmark")
        d["claims"] = claims(d["ablation"])
        d["options"] = claims(d["ablation"], OPTIONS)
        d["targets"]["chosen_on"] = f"validation patients {d['seeds']['val']} (mean best_val_map over seeds)"
        d["targets"]["validation_mAP"] = {
            k: float(np.mean([r["best_val_map"] for r in v["runs"]])) for k, v in d["ablation"].items()
        }
        (RESULTS / "learning.json").write_text(json.dumps(d, indent=2) + "\n")
        print(f"best on validation: {best_name} (the stored choice); wrote {RESULTS / 'learning.json'}")
        return
    if args.figure_only:
        d = json.loads((RESULTS / "learning.json").read_text())
        figure(
            d["curves"],
            DOCS / "learning.png",
            {k: d["baselines"][k] for k in ("untrained", "handcrafted")},
            figure_offsets(d["curves"], ABLATION),
        )
        print(f"wrote {DOCS / 'learning.png'}")
        return
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    t_start = time.time()
    out = Path(args.out) / ("quick" if args.quick else "full")
    if imagenet:  # its own cohort copy, trainings and checkpoints: a resumed run never mixes the two starts
        out = out.with_name(f"{out.name}_{args.start.replace(':', '_')}")
    phantom = dict(PHANTOM)
    model, recipe = copy.deepcopy(MODEL), copy.deepcopy(RECIPE)
    # the first shipped backbone's recipe (phantom_v1): from random weights, one exploration per patient, 96 px
    # (every setting the shipped recipe in conf/pretrain.yaml has moved on from is pinned here)
    pre_conf: dict = {
        "patients": 8,
        "explorations": 1,
        "val_step": 5,
        "phantom": dict(PHANTOM),
        "model": {"input_size": [96, 96], "pretrained": "none", "bn_statistics": "train"},
        "training": {
            "mining": {"queries_per_epoch": 800, "remine_every": 800},
            "optim": {"lr": 3.0e-4},
            "train": {"epochs": 10},
        },
    }
    ablation = dict(ABLATION)
    seeds = {k: list(v) for k, v in SEEDS.items()}
    if args.quick:
        phantom = {"image_size": 96, "frames_per_phase": 60, "patient": {"length_mm": 380.0}}
        seeds = {"train": [100, 101], "val": [150], "test": [300]}
        recipe = merge_conf(
            recipe, {"mining": {"queries_per_epoch": 32, "remine_every": 32, "neg_pool": 480}, "train": {"epochs": 1}}
        )
        pre_conf = {
            **pre_conf,
            "patients": 2,
            "phantom": phantom,
            "training": {
                "mining": {"queries_per_epoch": 32, "remine_every": 32, "neg_pool": 100},
                "train": {"epochs": 1},
            },
        }
        model["input_size"] = [64, 64]
        pre_conf["model"] = {"input_size": [64, 64], "pretrained": "none"}
        # one seed each; the first five rows unless --only names others
        ablation = {k: (m, r, d, 1) for k, (m, r, d, _) in list(ABLATION.items())[: None if args.only else 5]}
    start_row = "phantom-pretrained, no fine-tuning"
    if imagenet:  # the paper's start: the ImageNet network, its BatchNorm statistics kept, at 1 view as it trains
        start_row = f"ImageNet {args.start}, no fine-tuning"
        arch, _, crop = args.start.partition(":")
        net = load_conf(f"model/{arch}_gem")
        model = {"arch": net["arch"], "crop": crop or net["crop"], "aggregation": "gem", "freeze": net["freeze"],
                 "input_size": model["input_size"], "views": 1, "bn_statistics": "fixed"}  # fmt: skip
    if args.only:
        keep = set(args.only.split(","))
        unknown = keep - set(ablation)
        if unknown:
            sys.exit(f"--only: unknown configuration(s) {sorted(unknown)}; see ABLATION")
        ablation = {k: v for k, v in ablation.items() if k in keep or k.startswith("recipe")}
    n = int(phantom["frames_per_phase"])
    times: dict[str, float] = {}

    t0 = time.time()
    train_dirs = prepare_cohort(out / "phantom", seeds["train"], phantom, 2)
    val_dirs = prepare_cohort(out / "phantom", seeds["val"], phantom, 2)
    test_dirs = {s: prepare_cohort(out / "phantom", [s], phantom, 2) for s in seeds["test"]}
    bench_files = benchmarks(test_dirs, n, out / "benchmarks")
    wd = np.arange(n, 2 * n)
    val_file = save_benchmark(
        out / "benchmarks" / "val.json",
        merge_benchmarks(
            "val",
            [
                build_groundtruth_benchmark(f"val_{i}", e1, wd[::2], e0, wd[::2], overlap=0.5)
                for i, (e0, e1) in enumerate(zip(val_dirs[::2], val_dirs[1::2]))
            ],
        ),
    )
    times["render_s"] = time.time() - t0
    from colonmapper.evaluation import load_benchmark

    benches = {k: load_benchmark(v) for k, v in bench_files.items()}
    monitor = {k: str(v) for k, v in bench_files.items()}

    t0 = time.time()
    if imagenet:
        pretrained, pre_history = untuned_checkpoint(args.start, int(model["input_size"][0]), 1), None
    else:
        pretrained = pretrain(pre_conf, out / "pretrain", device="auto", monitor=monitor)
        pre_history = json.loads((out / "pretrain" / "train" / "history.json").read_text())
    times["pretrain_s"] = time.time() - t0

    cache = FrameCache(None)
    t0 = time.time()
    untrained = untrained_model(str(pretrained), "cpu", random=True)[0]  # random weights of the start's architecture
    baselines = {
        "untrained": evaluate_describer(model_describer(untrained, cache), benches),
        "handcrafted": evaluate_describer(handcrafted_describer(list(benches.values()), cache), benches),
        start_row: evaluate_describer(model_describer(load_descriptor(pretrained), cache), benches),
    }
    times["baselines_s"] = time.time() - t0
    for name, r in baselines.items():
        logger.info("%s: intra %.3f cross %.3f", name, r["intra"], r["cross"])

    results, curves = {}, {}
    if pre_history is not None:
        curves["pretraining (8 patients, from scratch)"] = curve(pre_history, baselines["untrained"])
    for name, (m_over, r_over, data, n_seeds) in ablation.items():
        results[name] = {"runs": []}
        for seed in range(n_seeds):
            mconf = {**model, "pretrained": str(pretrained), **m_over}
            if m_over.get("pretrained") == "none":  # random weights have no statistics worth keeping
                mconf["bn_statistics"] = "train"
            conf = merge_conf(recipe, {**r_over, "train": {**recipe["train"], **r_over.get("train", {}), "seed": seed}})
            dirs = train_dirs[:1] if data == "one" else train_dirs
            covis = [str(covis_file(d)) for d in dirs]
            cross = [str(cross_covis_file(d)) for d in dirs if data == "all" and not d.name.endswith("_00")]
            run_dir = out / "runs" / f"{name.replace(' ', '_').replace('/', '_')}_seed{seed}"
            t0 = time.time()
            res = train(
                mconf,
                covis,
                run_dir,
                conf=conf,
                data={"val_benchmark": str(val_file), "monitor": monitor if seed == 0 else None, "cross_covis": cross},
                device="auto",
                resume=True,
            )
            secs = time.time() - t0
            ev = evaluate_describer(model_describer(load_descriptor(run_dir / "best.pt"), cache), benches)
            results[name]["runs"].append(
                {
                    "seed": seed,
                    "intra": ev["intra"],
                    "cross": ev["cross"],
                    "per_benchmark": ev["per_benchmark"],
                    "best_val_map": res["best_val_map"],
                    "epochs": res["epochs"],
                    "wall_s": secs,
                    "train_minutes": sum(h["mining_seconds"] + h["train_seconds"] for h in res["history"]) / 60,
                }
            )
            logger.info(
                "%s seed %d: intra %.3f cross %.3f (val %.3f, %.0f s)",
                name,
                seed,
                ev["intra"],
                ev["cross"],
                res["best_val_map"],
                secs,
            )
            if seed == 0:
                start = baselines["untrained"] if m_over.get("pretrained") == "none" else baselines[start_row]
                curves[name] = curve(res["history"], start)
        runs = results[name]["runs"]
        for key in ("intra", "cross"):
            v = np.array([r[key] for r in runs])
            results[name][key] = {
                "mean": float(v.mean()),
                "std": float(v.std(ddof=1)) if len(v) > 1 else 0.0,
                "n": len(v),
            }

    best_name = choose_on_validation(results)
    best_dir = out / "runs" / f"{best_name.replace(' ', '_').replace('/', '_')}_seed0"
    best_describe = model_describer(load_descriptor(best_dir / "best.pt"), cache)
    t0 = time.time()
    ceiling = sift_rerank(best_describe, benches, cache)
    times["sift_rerank_s"] = time.time() - t0
    separation = {
        "trained (best, seed 0)": score_overlap(best_describe, benches),
        "untrained": score_overlap(model_describer(untrained, cache), benches),
        start_row: score_overlap(model_describer(load_descriptor(pretrained), cache), benches),
    }
    claim_rows, option_rows = claims(results), claims(results, OPTIONS)
    ut, hc = baselines["untrained"], baselines["handcrafted"]
    best = results[best_name]
    targets = {
        "best": best_name,
        "chosen_on": f"validation patients {seeds['val']} (mean best_val_map over seeds); test patients only measured",
        "cross_mAP": best["cross"]["mean"],
        "x_untrained_cross": best["cross"]["mean"] / ut["cross"],
        "x_handcrafted_cross": best["cross"]["mean"] / hc["cross"],
        "target_2x_untrained": best["cross"]["mean"] >= 2 * ut["cross"],
        "target_1.5x_handcrafted": best["cross"]["mean"] >= 1.5 * hc["cross"],
    }
    times["total_s"] = time.time() - t_start

    table = [{"model": k, "intra_mAP": v["intra"], "cross_mAP": v["cross"]} for k, v in baselines.items()]
    table += [
        {
            "model": k,
            "intra_mAP": f"{v['intra']['mean']:.3f} ± {v['intra']['std']:.3f}",
            "cross_mAP": f"{v['cross']['mean']:.3f} ± {v['cross']['std']:.3f}",
            "seeds": v["intra"]["n"],
        }
        for k, v in results.items()
    ]
    table.append(
        {
            "model": f"ceiling: SIFT+RANSAC re-ranking of the top 20 ({best_name})",
            "intra_mAP": ceiling["intra"],
            "cross_mAP": ceiling["cross"],
        }
    )
    payload = {
        "command": shlex.join(["python", "benchmarks/learning.py", *sys.argv[1:]]),
        "quick": args.quick,
        "start": args.start,
        "phantom": phantom,
        "seeds": seeds,
        "roles": {
            "train": seeds["train"],
            "validation (chooses best.pt and the best configuration)": seeds["val"],
            "test (measured only)": seeds["test"],
            "pretrain": "conf/pretrain.yaml seeds",
        },  # fmt: skip
        "model": model,
        "recipe": recipe,
        "baselines": baselines,
        "ablation": results,
        "ceiling": ceiling,
        "separation": separation,
        "claims": claim_rows,
        "options": option_rows,
        "targets": targets,
        "curves": curves,
        "times_s": times,
    }
    # a partial run (--only) must not replace the full benchmark's results
    name = "learning_quick" if args.quick else ((args.name or "learning_only") if args.only else "learning")
    if imagenet and not args.name:
        name = f"{name}_{args.start.replace(':', '_')}"
    report(name, table, payload)
    for c in claim_rows + option_rows:
        print(f"{c['claim']}: {c['verdict']} ({c['a']} {c['mAP_sum_a']} vs {c['b']} {c['mAP_sum_b']})")
    print(json.dumps(targets))
    fig = DOCS / (f"{name}.png")
    figure(curves, fig, {"untrained": ut, "handcrafted": hc}, figure_offsets(curves, ablation))
    print(f"wrote {fig}; total {times['total_s'] / 60:.1f} min")


if __name__ == "__main__":
    main()
