"""The paper's claims table at the shipped backbone's budget, on the held-out test cohort: hard against easy
positives, same- against other-sequence negatives, NetVLAD against GeM.

Every row fine-tunes the shipped phantom backbone (ResNet-18 + GeM, 160 px) the same way: the pretraining cohort's
first patients (conf/pretrain.yaml's, two explorations each with their cross-exploration positives), the same
queries, steps and seeds, BatchNorm statistics fixed and learning rate 2e-5 (the fine-tune that cost least on the
validation patients: experiments/heads/heads.py, ``heads_bn``); the paper's recipe is hard positives, same-sequence
negatives and GeM, and each other row changes one of them. Three seeds per row; the suite scores every
checkpoint on the test patients (retrieval, localization, the descriptor's diagnostics). A claim is the difference
of the seed-averaged metric, with a paired bootstrap interval (patients and blocks of frames resampled, the same
resample for every seed) and the spread of the per-seed differences beside it. Rows are not calibrated
(``calibrate=False``: default thresholds, the paper's likelihood) while the shipped backbone is, so against the
start only retrieval is compared; between rows, localization too. Trainings are kept in ``--work``
and reused when the script is run again.

From an ImageNet start (``--start effl2:blocks5``: EfficientNet-Lite2 from its pip package, cut after its stride-32
stage, trained and described at 1 view) the start row is that network untuned (the paper's sense of "untrained"),
and, as no row is calibrated, localization is compared against it too.

    python benchmarks/claims.py [--queries 300] [--epochs 2] [--seeds 0,1,2] [--work .cache/claims]
    python benchmarks/claims.py --start effl2:blocks5 --lr 1e-4 --patients 4 --queries 200 \
        --cohort .cache/pretrain_effl2 --work .cache/claims_effl2 --test-seeds 500,501,502 --name claims_imagenet
"""

from __future__ import annotations

import argparse
import json
import logging
import shlex
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import report, suite_metrics, untuned_checkpoint  # noqa: E402

from colonmapper.conf import load_conf, merge_conf  # noqa: E402
from colonmapper.evaluation import (
    full_selection,  # noqa: E402
    paired_difference,  # noqa: E402
)
from colonmapper.suite import (  # noqa: E402
    LOC_GROUPS,
    lengths_of,
    load_records,
    pr_stat,
    records_file,
    retrieval_stat,
    run_suite,
)
from colonmapper.train import (  # noqa: E402
    covis_file,
    cross_covis_file,
    prepare_cohort,
    train,  # noqa: E402
)

START = "start"  # the claims' name for the untrained start, whichever it is
STARTS = {"phantom": "shipped phantom backbone (no training)", "imagenet": "untuned ImageNet network (no training)"}
RECIPE_ROW = "paper recipe (hard, same-sequence negatives, GeM)"
# name -> (model overrides, training overrides): one of the paper's choices changed each
ROWS = {
    RECIPE_ROW: ({}, {}),
    "easy positives": ({}, {"mining": {"positive": "easy"}}),
    "other-sequence negatives": ({}, {"mining": {"negatives": {"source": "other"}}}),
    "NetVLAD": ({"aggregation": "netvlad", "num_clusters": 32}, {}),
}
# claim -> (row a, row b): the paper's claim is that a beats b; then each row against the start it fine-tunes
CLAIMS = {
    "hard - easy positives": (RECIPE_ROW, "easy positives"),
    "same - other-sequence negatives": (RECIPE_ROW, "other-sequence negatives"),
    "NetVLAD - GeM": ("NetVLAD", RECIPE_ROW),
    **{f"{row} - no fine-tuning": (row, START) for row in ROWS},
}
METRICS = {
    "mAP intra": lambda recs: retrieval_stat(recs, "intra"),
    "mAP cross": lambda recs: retrieval_stat(recs, "cross"),
    "SI+R": lambda recs: pr_stat(recs, LOC_GROUPS["all"], "SI+R"),
    "Bayes+R": lambda recs: pr_stat(recs, LOC_GROUPS["all"], "Bayes+R"),
}


def slug(text: str) -> str:
    return "".join(ch if ch.isalnum() else "_" for ch in text).strip("_")


def start_model(start: str, size: int) -> tuple[dict, str]:
    """The model every row fine-tunes and the checkpoint of that start untrained: ``phantom`` (the shipped
    ResNet-18 + GeM) or ``effl2:blocks5`` (an ImageNet EfficientNet-Lite from its pip package, cut at that stage,
    described at 1 view as it trains)."""
    if start == "phantom":
        model = {"arch": "resnet18", "crop": "layer3", "aggregation": "gem", "pretrained": "phantom"}
        return {**model, "input_size": [size, size], "bn_statistics": "fixed"}, "phantom"
    name, _, crop = start.partition(":")
    model = load_conf(f"model/{name}_gem")
    model.update(input_size=[size, size], views=1, bn_statistics="fixed", **({"crop": crop} if crop else {}))
    return model, str(untuned_checkpoint(start, size, 1))


def train_row(
    name: str, seed: int, recipe: dict, covis: list[str], cross: list[str], base: dict, work: Path
) -> tuple[Path, float]:
    """One fine-tuning of the shipped backbone: its ``best.pt`` and training seconds; a finished one (its
    ``row.json``) is reused."""
    run_dir = work / "runs" / slug(name) / f"seed{seed}"
    done = run_dir / "row.json"
    if done.is_file():
        return run_dir / "best.pt", json.loads(done.read_text())["train_s"]
    m_over, t_over = ROWS[name]
    model = {**base, **m_over}
    conf = merge_conf(recipe, merge_conf(t_over, {"train": {"seed": seed}}))
    t0 = time.time()
    res = train(
        model, covis, run_dir, conf=conf, device="auto", resume=True, data={"cross_covis": cross}, calibrate=False
    )
    train_s = time.time() - t0
    done.write_text(json.dumps({"train_s": train_s, "final_loss": res["history"][-1]["loss"],
                                "model": model, "history": res["history"]}, indent=1))  # fmt: skip
    logging.info("%s seed %d trained in %.0f s", name, seed, train_s)
    return run_dir / "best.pt", train_s


def reused_suite(out: Path, names: list[str], input_size: int, seeds: list[int] | None = None) -> dict | None:
    """The suite's summary in ``out`` when it measured exactly these models at this input on the test patients
    (the trainings it scored are the ones kept in ``--work``); None when it has to run."""
    path = out / "suite.json"
    if not path.is_file():
        return None
    s = json.loads(path.read_text())
    models = s.get("models", {})
    sizes = {tuple(m.get("input_size") or ()) for n, m in models.items() if n != "untrained"}
    other_seeds = seeds is not None and s.get("seeds", {}).get("measured") != seeds
    if (
        s.get("split") != "test"
        or sorted(models) != sorted(names)
        or sizes != {(input_size, input_size)}
        or other_seeds
    ):
        return None
    logging.info("%s: the suite's measurement of these models, reused", path)
    return s


def averaged(stat_of, runs: list[list[dict]]):
    """The statistic averaged over seeds, every seed's records resampled by the same selection."""
    stats = [stat_of(r) for r in runs]
    return lambda sel: float(np.mean([s(sel) for s in stats]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--queries", type=int, default=300, help="training queries per epoch")
    ap.add_argument("--epochs", type=int, default=2)
    ap.add_argument("--lr", type=float, default=2e-5)
    ap.add_argument("--input-size", type=int, default=160)
    ap.add_argument("--patients", type=int, default=8, help="pretraining-cohort patients to train on")
    ap.add_argument("--seeds", default="0,1,2", help="comma-separated training seeds")
    ap.add_argument("--name", default="claims", help="results/<name>.json")
    ap.add_argument("--cohort", default=".cache/pretrain_cohort")
    ap.add_argument("--work", default=".cache/claims", help="trainings and the suite's output (reused)")
    ap.add_argument("--test-seeds", default=None, help="comma-separated test patients (default: the suite's cohort)")
    ap.add_argument("--start", default="phantom", help="phantom (the shipped backbone) or an ImageNet model:crop, e.g. "
                    "effl2:blocks5")  # fmt: skip
    args = ap.parse_args()
    if args.start != "phantom" and args.start.partition(":")[0] not in ("effl0", "effl2"):
        sys.exit(f"--start {args.start!r}: expected phantom, effl0[:crop] or effl2[:crop]")
    if args.queries < 8 or args.epochs < 1 or not 0 < args.lr < 1 or args.input_size < 32 or args.patients < 1:
        sys.exit("--queries >= 8, --epochs >= 1, 0 < --lr < 1, --input-size >= 32, --patients >= 1")
    try:
        seeds = [int(s) for s in args.seeds.split(",")]
    except ValueError:
        sys.exit(f"--seeds {args.seeds!r}: expected comma-separated integers")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    work = Path(args.work)
    pc = load_conf("pretrain")
    cohort_seeds = [int(pc["first_seed"]) + i for i in range(args.patients)]
    dirs = prepare_cohort(Path(args.cohort) / "phantom", cohort_seeds, pc["phantom"], 2)
    covis = [str(covis_file(d)) for d in dirs]
    cross = [str(cross_covis_file(d)) for d in dirs if not d.name.endswith("_00")]
    recipe = merge_conf(
        pc["training"],
        {"mining": {"queries_per_epoch": args.queries, "remine_every": args.queries, "positive": "hard",
                    "negatives": {"source": "same"}},
         "train": {"epochs": args.epochs, "patience": args.epochs}, "optim": {"lr": args.lr, "warmup_steps": 20}},
    )  # fmt: skip
    start_name = STARTS["phantom" if args.start == "phantom" else "imagenet"]
    base, start_checkpoint = start_model(args.start, args.input_size)
    checkpoints, names = [start_checkpoint], [start_name]
    train_seconds: dict[str, list[float]] = {}
    for name in ROWS:
        for seed in seeds:
            best, secs = train_row(name, seed, recipe, covis, cross, base, work)
            checkpoints.append(str(best))
            names.append(f"{name} / seed {seed}")
            train_seconds.setdefault(name, []).append(secs)
    suite_out = work / "suite"
    test_seeds = [int(v) for v in args.test_seeds.split(",")] if args.test_seeds else None
    s = reused_suite(suite_out, [*names, "untrained"], args.input_size, test_seeds)
    if s is None:
        suite_conf = {"checkpoints": checkpoints, "names": names, "baselines": ["untrained"], "split": "test",
                      "input_size": args.input_size, "compare": [[names[1], start_name]]}  # fmt: skip
        if test_seeds:
            suite_conf["cohort"] = {"test_seeds": test_seeds}
        s = run_suite(suite_conf, suite_out, overwrite=True)
    boot = s["bootstrap"]
    kw = {k: boot[k] for k in ("samples", "block", "level", "seed")}
    records = {n: load_records(records_file(suite_out, n)) for n in names}
    lengths = lengths_of(records[start_name])  # the bootstrap's units: every model was measured on the same frames
    full = full_selection(lengths)
    pooled = {n: s["models"][n]["pooled"] for n in [*names, "untrained"]}

    def row_of(label: str, members: list[str]) -> dict:
        per_model = [suite_metrics(pooled[n]) for n in members]
        row = {"row": label, "seeds": len(members)}
        for k in per_model[0]:
            v = [m[k] for m in per_model]
            row[k] = float(np.mean(v))
            if len(v) > 1:
                row[f"{k} std"] = float(np.std(v, ddof=1))
        return row

    rows = [row_of("untrained", ["untrained"]), row_of(start_name, [start_name])]
    members = {name: [f"{name} / seed {sd}" for sd in seeds] for name in ROWS}
    rows += [row_of(name, m) for name, m in members.items()]
    members[START] = [start_name] * len(seeds)  # one model: its seed-average is itself, paired with every seed's row
    claims = {}
    for claim, (a, b) in CLAIMS.items():
        ra, rb = [records[n] for n in members[a]], [records[n] for n in members[b]]
        claims[claim] = {}
        for metric, stat_of in METRICS.items():
            if b == START and args.start == "phantom" and not metric.startswith("mAP"):
                continue  # the shipped start is calibrated (its thresholds, rank likelihood), the rows are not
            d = paired_difference(averaged(stat_of, ra), averaged(stat_of, rb), lengths, **kw)
            per_seed = [stat_of(x)(full) - stat_of(y)(full) for x, y in zip(ra, rb)]
            d["per_seed"] = per_seed
            d["per_seed_std"] = float(np.std(per_seed, ddof=1)) if len(per_seed) > 1 else None
            claims[claim][metric] = d
            lo, hi = d["interval"]
            print(f"{claim} {metric}: {d['difference']:+.4f} [{lo:+.4f}, {hi:+.4f}] {d['verdict']}"
                  f" (per seed {', '.join(f'{x:+.4f}' for x in per_seed)})")  # fmt: skip
    report(
        args.name,
        rows,
        {
            "split": "test",
            "seeds": s["seeds"],
            "training_seeds": seeds,
            "budget": {
                "queries_per_epoch": args.queries,
                "epochs": args.epochs,
                "lr": args.lr,
                "input_size": [args.input_size] * 2,
                "patients": cohort_seeds,
                "start": f"{args.start} ({start_name}), BatchNorm statistics fixed",
            },  # fmt: skip
            "recipe": recipe,
            "comparisons": claims,
            "train_seconds": train_seconds,
            "command": shlex.join(["python", "benchmarks/claims.py", *sys.argv[1:]]),
        },
    )


if __name__ == "__main__":
    main()
