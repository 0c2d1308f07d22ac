"""Fine-tuning on a new patient, the way a user does it: does it beat not fine-tuning on that patient?

Per patient of the suite cohort (``--split val`` chooses the recipe, ``--split test`` measures it once):

1. ``colonmapper covis`` on exploration 0 (COLMAP, sequential, the demo's deterministic settings): its clusters'
   covisibility is the only supervision, no ground truth;
2. ``colonmapper link`` with the start descriptor: the clusters it links (``cluster_links.csv``) are not negatives
   of each other; for the ``verified positives`` recipes its matcher-verified frame pairs between linked clusters
   (``link.positive_inliers``: entry and withdrawal views of one place) are positives too (``positives.csv``);
3. ``colonmapper train`` from the start (the shipped phantom backbone unless ``--start``), each recipe of
   ``--recipes``, without a validation benchmark (a user has only this patient: ``best.pt`` is the epoch of lowest
   training loss), calibrated at the end as ``train`` does;
4. the suite's measurement of that patient (:func:`colonmapper.suite.evaluate_patient`) for the start and for each
   fine-tuned model.

Only what exploration 0 never showed the model is reported: retrieval ``cross`` (exploration 1's withdrawal
against exploration 0's) and localization ``cross_entry`` / ``cross_withdrawal`` (exploration 1's frames against
exploration 0's map). ``intra`` queries are exploration 0's own frames, trained on here, so they are left out. Each
recipe minus the start is a paired difference over the patients (patients and blocks of queries resampled), pooled.
The suite's held-out check is bypassed on purpose: training on the patient's first exploration is the experiment.

    python experiments/patient_finetune/patient_finetune.py --split val --recipes "demo,bn fixed,bn fixed + augment"
    python experiments/patient_finetune/patient_finetune.py --split test --recipes "bn fixed" --name patient_finetune_test
"""

from __future__ import annotations

import argparse
import logging
import shlex
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import report  # noqa: E402

from colonmapper.colmap_covis import (  # noqa: E402
    cluster_links_from_groundtruth,
    groundtruth_covis,
    groundtruth_cross_covis,
    load_covis,
    reconstruct_all,
    save_covis,
    save_cross_covis,
    write_pairs_csv,
)
from colonmapper.colmap_covis import default_conf as covis_default  # noqa: E402
from colonmapper.conf import load_conf, merge_conf  # noqa: E402
from colonmapper.demo import demo_train_conf  # noqa: E402
from colonmapper.linking import link_sequence  # noqa: E402
from colonmapper.models import resolve_checkpoint  # noqa: E402
from colonmapper.runtime import resolve_device  # noqa: E402
from colonmapper.suite import compare_records, evaluate_patient, open_network, prepare_cohort, summarize  # noqa: E402
from colonmapper.suite import default_conf as suite_default  # noqa: E402
from colonmapper.train import RECIPE_AUGMENT, train  # noqa: E402

NO_POSITIVES = {"positive_inliers": 0, "positive_radius": 0}
# `colonmapper link`'s matcher-verified positives across entry and withdrawal (positives.csv), at the inliers of the
# validation probe (at 15 every pair of both validation patients was true by ground truth, at 11 77-97 %)
VERIFIED = {"positive_inliers": 15, "positive_radius": 4}
DENSE = {"positive_inliers": 15, "positive_radius": 8}
DATA = ("colmap", "groundtruth", "cross_entry")


@dataclass(frozen=True)
class Recipe:
    """Model and training overrides on the demo's recipe (conf/demo.yaml `train`: easy positives, lr 1e-4, 4 epochs
    of 240 queries, layer1 frozen, no augmentation), the supervision it trains on and the link options of its
    positives. ``data``: ``colmap`` (the user's path: exploration 0's COLMAP covisibility and its links),
    ``groundtruth`` (a bound: exploration 0's exact ground-truth covisibility, every pair that sees common tissue,
    entry and withdrawal included; still nothing of exploration 1) or ``cross_entry`` (a second bound: that, and
    exploration 1's entry with its ground truth and its pairs with exploration 0: the change between explorations,
    seen on frames the retrieval queries are not, as they are exploration 1's withdrawal)."""

    model: dict = field(default_factory=dict)
    training: dict = field(default_factory=dict)
    data: str = "colmap"
    link: dict = field(default_factory=lambda: dict(NO_POSITIVES))

    def __post_init__(self) -> None:
        if self.data not in DATA:
            raise ValueError(f"Recipe.data: {self.data!r} is not one of {DATA}")


BN = {"bn_statistics": "fixed"}
AUG = {"augment": RECIPE_AUGMENT}
AUG_LOW = {"augment": RECIPE_AUGMENT, "optim": {"lr": 2.0e-5}}
# no name has a comma (--recipes splits on them)
RECIPES: dict[str, Recipe] = {
    "demo": Recipe(),
    "bn fixed": Recipe(BN),
    "bn fixed + augment": Recipe(BN, AUG),
    "bn fixed lr 2e-5": Recipe(BN, {"optim": {"lr": 2.0e-5}}),
    "augment": Recipe({}, AUG),
    "hard positives + bn fixed": Recipe(BN, {"mining": {"positive": "hard"}}),
    "bn fixed + augment lr 2e-5": Recipe(BN, AUG_LOW),
    "bn fixed + augment + 8 epochs": Recipe(BN, {**AUG, "train": {"epochs": 8}}),
    "bn fixed + augment + frozen up to layer2": Recipe({**BN, "freeze": "layer2"}, AUG),
    "verified positives + bn fixed + augment lr 2e-5": Recipe(BN, AUG_LOW, link=VERIFIED),
    "verified positives + bn fixed + augment": Recipe(BN, AUG, link=VERIFIED),
    "verified positives + bn fixed": Recipe(BN, link=VERIFIED),
    "dense verified positives as half the queries + bn fixed + augment lr 2e-5": Recipe(
        BN, {**AUG_LOW, "mining": {"labelled_share": 0.5}}, link=DENSE
    ),
    "dense verified positives as half the queries + bn fixed + augment": Recipe(
        BN, {**AUG, "mining": {"labelled_share": 0.5}}, link=DENSE
    ),
    "ground truth of exploration 0 (bound) + bn fixed + augment lr 2e-5": Recipe(BN, AUG_LOW, "groundtruth"),
    "ground truth of exploration 0 (bound) + bn fixed + augment": Recipe(BN, AUG, "groundtruth"),
    "ground truth with exploration 1's entry (bound) + bn fixed + augment lr 2e-5": Recipe(BN, AUG_LOW, "cross_entry"),
}
DEVICE = str(resolve_device("auto"))
HELD_OUT_LOC = ("cross_entry", "cross_withdrawal")


def positives_key(link: dict) -> tuple:
    """Link options, hashable (one covis copy per distinct set)."""
    return tuple(sorted(link.items()))


def patient_covis(p, work: Path) -> tuple[Path, dict]:
    """COLMAP covisibility of exploration 0 (reused when done); returns covis.npz and its summary row."""
    colmap = {**covis_default, **load_conf("demo")["colmap"], "device": DEVICE}
    rows = reconstruct_all([str(p.exploration(0))], work / "covis", colmap, workers=1, resume=True)
    if "error" in rows[0]:
        raise RuntimeError(f"patient {p.seed}: {rows[0]['error']}")
    return work / "covis" / "exploration_00" / "covis.npz", rows[0]


def groundtruth_file(p, work: Path) -> Path:
    """Exploration 0's ground-truth covisibility (phantom coverage) as a covis file: the bound's supervision."""
    path = work / "groundtruth" / "exploration_00" / "covis.npz"
    if not path.is_file():
        save_covis(path, groundtruth_covis(p.exploration(0)), str(p.exploration(0)), "groundtruth")
    return path


def cross_entry_files(p, work: Path, entry_frames: int) -> tuple[list[str], list[str]]:
    """The second bound's supervision: exploration 0's ground truth, exploration 1's entry (its withdrawal
    unregistered: never a query, positive or negative) and the pairs between them; returns (covis, cross_covis)."""
    e0, e1 = p.exploration(0), p.exploration(1)
    gt1 = groundtruth_covis(e1)
    gt1["cluster"] = np.where(gt1["frame_ids"] >= entry_frames, -1, gt1["cluster"])
    keep = (gt1["pairs"] < entry_frames).all(1)
    c1 = work / "groundtruth" / "exploration_01_entry" / "covis.npz"
    save_covis(c1, {**gt1, "pairs": gt1["pairs"][keep], "shared": gt1["shared"][keep]}, str(e1), "groundtruth")
    cross = groundtruth_cross_covis(e0, e1)
    keep = cross["pairs"][:, 1] < entry_frames
    x = work / "groundtruth" / "cross_entry.npz"
    save_cross_covis(x, {**cross, "pairs": cross["pairs"][keep], "shared": cross["shared"][keep]}, "groundtruth")
    return [str(groundtruth_file(p, work)), str(c1)], [str(x)]


def linked_covis(
    covis: Path, p, start: str, folder: Path, positives: dict = NO_POSITIVES, links: list | None = None
) -> tuple[Path, dict]:
    """A copy of ``covis`` with the cluster links ``colonmapper link`` decides with the start descriptor beside it
    and, with ``positives`` (link options), its matcher-verified positives (``positives.csv``); returns the copy and the
    links' (and positives') precision / recall against the phantom's ground truth, and the links themselves
    (``linked``). ``links``: those of an earlier call on the same covis, written without verifying again (the
    positive options do not change which clusters link)."""
    folder.mkdir(parents=True, exist_ok=True)
    dst = folder / "covis.npz"
    shutil.copyfile(covis, dst)
    cv = load_covis(dst)
    clusters = len({int(c) for c in cv["cluster"] if c >= 0})  # -1: a frame COLMAP did not register
    truth = set(cluster_links_from_groundtruth(cv, p.exploration(0)))
    auto: list[tuple[int, int]] = list(links or [])
    res: dict = {"positives": []}
    t0 = time.time()
    if clusters >= 2 and (links is None or positives["positive_inliers"] > 0):
        res = link_sequence(dst, open_network(start, None, DEVICE, "start").network, positives, DEVICE)
        auto = [(q["cluster_a"], q["cluster_b"]) for q in res["pairs"] if q["linked"]]
    write_pairs_csv(folder / "cluster_links.csv", auto, ("cluster_a", "cluster_b"))
    if positives["positive_inliers"] > 0:
        write_pairs_csv(folder / "positives.csv", res["positives"], ("query_frame", "positive_frame"))
    kept = set(auto)
    return dst, {
        "clusters": clusters,
        "links": len(auto),
        "links_truth": len(truth),
        "link_precision": len(kept & truth) / len(kept) if kept else 1.0,
        "link_recall": len(kept & truth) / len(truth) if truth else 1.0,
        "link_seconds": time.time() - t0,
        "linked": auto,
        **(
            {"positives": len(res["positives"]), "positives_precision": res.get("positives_precision")}
            if positives["positive_inliers"] > 0
            else {}
        ),
    }


def held_out_row(name: str, records: list[dict]) -> dict:
    s = summarize(records)
    loc = {x: s["localization"][x] for x in HELD_OUT_LOC}
    return {
        "row": name,
        "cross mAP": s["retrieval"]["cross"]["mAP"],
        "cross R@1": s["retrieval"]["cross"]["R@1"],
        **{f"{x} Bayes+R": loc[x]["Bayes+R"]["pr_auc"] for x in HELD_OUT_LOC},
        **{f"{x} SI+R": loc[x]["SI+R"]["pr_auc"] for x in HELD_OUT_LOC},
        "true node best (cross)": float(
            sum(
                s["diagnostics"][x]["true_node_scores_best"] * s["diagnostics"][x]["frames_with_true_node"]
                for x in HELD_OUT_LOC
            )
            / sum(s["diagnostics"][x]["frames_with_true_node"] for x in HELD_OUT_LOC)
        ),  # fmt: skip
        "top1-top7 gap (cross)": float(
            sum(s["diagnostics"][x]["median_gap_top1_top7"] for x in HELD_OUT_LOC) / len(HELD_OUT_LOC)
        ),
    }


def start_model(start, start_path: str, size: list[int]) -> dict:
    """The model a recipe fine-tunes: the start's own architecture, cut, head and views (a ResNet-18 of the
    shipped backbone, or an ImageNet EfficientNet-Lite fine-tuned from), its weights the start, its paper-style
    freeze (the stem and the first stage)."""
    cfg = dict(start.network.config)
    if str(cfg.get("arch", "resnet18")).startswith("resnet"):  # the shipped backbone: as its stored results ran
        return {"arch": "resnet18", "crop": "layer3", "aggregation": start.aggregation, "input_size": size,
                "pretrained": start_path, "freeze": "layer1"}  # fmt: skip
    keep = ("arch", "crop", "aggregation", "views", "num_clusters", "gem_p", "gem_prenorm", "projection", "out_dim")
    model = {k: cfg[k] for k in keep if k in cfg}
    return {**model, "input_size": size, "pretrained": start_path, "freeze": "blocks1"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--split", choices=("val", "test"), default="val")
    ap.add_argument("--recipes", default="demo,bn fixed", help=f"comma-separated names of {list(RECIPES)}")
    ap.add_argument("--start", default="phantom", help="the checkpoint fine-tuning starts from")
    ap.add_argument("--seeds", default=None, help="comma-separated patient seeds (default: the split's)")
    ap.add_argument("--work", default=".cache/patient_finetune", help="COLMAP, links and trainings (reused)")
    ap.add_argument("--name", default=None, help="results/<name>.json (default patient_finetune_<split>)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    names = [n.strip() for n in args.recipes.split(",") if n.strip()]
    unknown = [n for n in names if n not in RECIPES]
    if unknown or not names:
        sys.exit(f"--recipes: unknown {unknown or names}; expected names of {list(RECIPES)}")
    conf = merge_conf(suite_default, {"split": args.split})
    seeds = [int(s) for s in args.seeds.split(",")] if args.seeds else None
    patients = prepare_cohort(conf, seeds)
    start_path = str(resolve_checkpoint(args.start))
    start = open_network(start_path, None, DEVICE, "no fine-tuning")
    size = list(start.input_size)
    work = Path(args.work)
    cache_root = Path(conf["cohort"]["dir"]) / "descriptors"
    base_train = demo_train_conf(load_conf("demo")["train"])
    base_model = start_model(start, start_path, size)
    records: dict[str, list[dict]] = {"no fine-tuning": []}
    per_patient: dict[str, dict] = {}
    for p in patients:
        t0 = time.time()
        pwork = work / f"patient_{p.seed:04d}"
        colmap_file, crow = patient_covis(p, pwork)
        entry = per_patient[str(p.seed)] = {"registered": crow.get("registered"), "frames": crow.get("frames"),
                                            "covis_seconds": crow.get("seconds"), "recipes": {}}  # fmt: skip
        covis_by_link, linked, link_seconds = {}, None, None
        # the recipes' positive options first: a link run with positives decides the same links as one without,
        # so the plain covis copy reuses them (and reports the seconds of the run that decided them) instead of
        # verifying every cluster pair a second time
        keys = {positives_key(RECIPES[name].link) for name in names} - {positives_key(NO_POSITIVES)}
        for key in [*sorted(keys), positives_key(NO_POSITIVES)]:
            opts = dict(key)
            n, r = opts["positive_inliers"], opts["positive_radius"]
            sub = "covis" if n == 0 else f"covis_positives_{n}" + (f"_r{r}" if r != 4 else "")
            covis_by_link[key], stats = linked_covis(
                colmap_file, p, start_path, pwork / start.fingerprint / sub / "exploration_00", opts, linked
            )
            if linked is None:
                link_seconds = stats["link_seconds"]
            linked = stats.pop("linked")
            if n == 0:
                entry.update(stats, link_seconds=link_seconds)
            else:
                entry[sub.removeprefix("covis_")] = {k: stats[k] for k in ("positives", "positives_precision",
                                                                            "link_seconds")}  # fmt: skip
        records["no fine-tuning"].append(evaluate_patient(start, p, conf, cache_root))
        for name in names:
            recipe = RECIPES[name]
            run_dir = pwork / start.fingerprint / name.replace(" ", "_").replace("+", "").replace(",", "")
            t1 = time.time()
            covis_files, cross = [str(covis_by_link[positives_key(recipe.link)])], None
            if recipe.data == "groundtruth":
                covis_files = [str(groundtruth_file(p, pwork))]
            elif recipe.data == "cross_entry":
                covis_files, cross = cross_entry_files(p, pwork, int(conf["cohort"]["frames_per_phase"]))
            res = train(merge_conf(base_model, recipe.model), covis_files, run_dir,
                        conf=merge_conf(base_train, recipe.training), device=DEVICE, resume=True,
                        data={"cross_covis": cross})  # fmt: skip
            tuned = open_network(str(run_dir / "best.pt"), None, DEVICE, name)
            records.setdefault(name, []).append(evaluate_patient(tuned, p, conf, cache_root))
            per_patient[str(p.seed)]["recipes"][name] = {
                "train_seconds": time.time() - t1,
                "epochs": res["epochs"],
                "final_loss": res["history"][-1]["loss"],
                "cross mAP": summarize(records[name][-1:])["retrieval"]["cross"]["mAP"],
            }
        per_patient[str(p.seed)]["no fine-tuning cross mAP"] = summarize(records["no fine-tuning"][-1:])["retrieval"][
            "cross"
        ]["mAP"]
        logging.info("patient %d done in %.0f s: %s", p.seed, time.time() - t0, per_patient[str(p.seed)])
    rows = [held_out_row(n, r) for n, r in records.items()]
    comparisons = {}
    for name in names:
        c = compare_records(records[name], records["no fine-tuning"], conf["bootstrap"])
        keep = ["retrieval.cross.mAP"] + [
            f"localization.{x}.{m}.pr_auc" for x in HELD_OUT_LOC for m in ("SI+R", "Bayes+R")
        ]
        comparisons[f"{name} - no fine-tuning"] = {k: c[k] for k in keep}
        d = c["retrieval.cross.mAP"]
        for r in rows:
            if r["row"] == name:
                r["cross mAP diff"] = d["difference"]
                r["cross mAP 90% interval"] = [round(v, 4) for v in d["interval"]]
    report(
        args.name or f"patient_finetune_{args.split}",
        rows,
        {
            "split": args.split,
            "seeds": [p.seed for p in patients],
            "start": {"entry": args.start, "fingerprint": start.fingerprint, "input_size": size},
            "recipes": {
                n: {
                    "model": RECIPES[n].model,
                    "training": RECIPES[n].training,
                    "data": RECIPES[n].data,
                    "link": RECIPES[n].link,
                }
                for n in names
            },
            "base": {"model": base_model, "training": base_train},
            "comparisons": comparisons,
            "per_patient": per_patient,
            "bootstrap": conf["bootstrap"],
            "command": shlex.join(["python", "experiments/patient_finetune/patient_finetune.py", *sys.argv[1:]]),
        },
    )


if __name__ == "__main__":
    main()
