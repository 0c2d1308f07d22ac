"""``colonmapper suite``: every model on a held-out cohort of phantom patients, with paired intervals.

The cohort (``conf/suite.yaml`` ``cohort``) is rendered once and reused: per patient two explorations (entry then
withdrawal), 25 reject images from a seed of their own, and, built from the phantom's ground truth and frames alone
(so every model sees the same ones):

- two retrieval benchmarks, ``intra`` (exploration 0's withdrawal against its entry) and ``cross`` (exploration 1's
  withdrawal against exploration 0's), 1 frame of ``retrieval_step``;
- a canonical map of exploration 0's withdrawal: nodes cut by the SIFT matcher with every frame matched
  (``n_skip=0``: no descriptor decides a node), described by each model in turn;
- the paper's three localization experiments against that map, 1 frame of ``query_step``, with region labels:
  ``intra`` (exploration 0's entry), ``cross_entry`` and ``cross_withdrawal`` (exploration 1's two phases).

Each model gets mAP / R@k and the four localization methods (SI, SI+R, Bayes, Bayes+R, with the ``filter`` options
given), per patient and pooled over patients; each comparison is a difference with a paired bootstrap interval
(patients resampled, contiguous blocks of frames inside each: :mod:`colonmapper.evaluation.bootstrap`). Test
patients are disjoint from every seed a model trained, was pretrained or validated on (:mod:`colonmapper.phantom.roles`);
``split=val`` runs on the validation patients, where settings are chosen.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

from colonmapper.conf import load_conf, merge_conf
from colonmapper.errors import ColonMapperError
from colonmapper.evaluation import check_center
from colonmapper.outputs import prepare_output_dir, write_json_atomic, write_text_atomic
from colonmapper.runtime import resolve_device

from .cohort import (
    BENCHMARKS,
    COHORT_KEYS,
    EXPERIMENTS,
    Patient,
    build_canonical_nodes,
    cohort_roles,
    prepare_cohort,
    prepare_patient,
)
from .compare import (
    LOC_GROUPS,
    accuracy_stat,
    check_same_input,
    compare_methods,
    compare_records,
    lag_of,
    lengths_of,
    pr_stat,
    resolve_pairs,
    retrieval_stat,
    summarize,
)
from .measure import (
    RECOVERY_NODES,
    SPECIAL,
    Describer,
    cached_descriptors,
    check_held_out,
    evaluate_patient,
    load_records,
    open_describers,
    open_handcrafted,
    open_network,
    open_untrained,
    records_file,
    recovery_steps,
    save_records,
)
from .report import render_table

logger = logging.getLogger("colonmapper.suite")


default_conf = {**load_conf("suite"), "filter": load_conf("filter/default")}  # the CLI composes the same group


FORMAT, VERSION = "colonmapper-suite", 1


def _int(c: dict, key: str, lo: int, where: str = "cohort.") -> int:
    v = c[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not float(v).is_integer() or int(v) < lo:
        raise ColonMapperError(f"{where}{key}={v!r}: expected an integer >= {lo}")
    return int(v)


def check_conf(conf: dict) -> dict:
    """Types and ranges of every suite option, before any work; returns the normalised settings."""
    c = dict(conf["cohort"])
    for key, lo in (("image_size", 64), ("frames_per_phase", 50), ("reject_count", 0), ("retrieval_step", 1),
                    ("query_step", 1), ("min_matches", 1), ("reject_offset", 1)):  # fmt: skip
        c[key] = _int(c, key, lo)
    ov = c["overlap"]
    if isinstance(ov, bool) or not isinstance(ov, (int, float)) or not (0.0 < float(ov) <= 1.0):
        raise ColonMapperError(f"cohort.overlap={ov!r}: expected a number in (0, 1]")
    c["overlap"] = float(ov)
    length = c.get("length_mm")
    if length is not None and (isinstance(length, bool) or not isinstance(length, (int, float)) or not length >= 200):
        raise ColonMapperError(f"cohort.length_mm={length!r}: expected null (the patient's own) or a length >= 200 mm")
    version = c["phantom_version"]
    if isinstance(version, bool) or version not in (1, 2):
        raise ColonMapperError(f"cohort.phantom_version={version!r}: expected 1 (texture) or 2 (anatomical)")
    c["phantom_version"] = int(version)
    if version == 2:  # the anatomical phantom's cohort has its own folder and patients
        v2 = dict(c.get("v2") or {})
        missing = [k for k in ("dir", "test_seeds", "val_seeds") if k not in v2]
        if missing:
            raise ColonMapperError(f"cohort.v2 lacks {', '.join(missing)}: phantom_version=2 reads them there")
        c.update({k: v2[k] for k in ("dir", "test_seeds", "val_seeds")})
    for key in ("test_seeds", "val_seeds"):
        seeds = list(c[key] or [])
        if not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds):
            raise ColonMapperError(f"cohort.{key}={seeds!r}: expected a list of non-negative integer seeds")
        if len(set(seeds)) != len(seeds):
            raise ColonMapperError(f"cohort.{key}={seeds!r}: a seed is listed twice")
        c[key] = seeds
    split = conf["split"]
    if split not in ("test", "val"):
        raise ColonMapperError(f"split='{split}': expected test or val")
    if not c["test_seeds" if split == "test" else "val_seeds"]:
        raise ColonMapperError(
            f"cohort.{'test_seeds' if split == 'test' else 'val_seeds'} is empty: nothing to measure"
        )
    b = dict(conf["bootstrap"])
    b["samples"] = _int(b, "samples", 1, "bootstrap.")
    b["block"] = _int(b, "block", 1, "bootstrap.")
    b["seed"] = _int(b, "seed", 0, "bootstrap.")
    lvl = b["level"]
    if isinstance(lvl, bool) or not isinstance(lvl, (int, float)) or not 0.0 < float(lvl) < 1.0:
        raise ColonMapperError(f"bootstrap.level={lvl!r}: expected a number in (0, 1)")
    b["level"] = float(lvl)
    size = conf.get("input_size")
    if size is not None and (isinstance(size, bool) or not isinstance(size, int) or size < 32):
        raise ColonMapperError(f"input_size={size!r}: expected an integer >= 32, or null (each model its own)")
    check_center(conf["center"])
    return {**conf, "cohort": c, "bootstrap": b, "split": split}


def run_suite(
    conf: dict | None = None, out: str | Path | None = None, *, device: str = "auto", overwrite: bool = False
) -> dict:
    """Evaluate ``conf``'s models on the cohort's ``split``; writes ``suite.json``, ``table.md`` and one records file
    per model under ``out`` and returns the summary."""
    conf = check_conf(merge_conf(default_conf, conf))
    out = Path(out if out is not None else conf["out"])
    out = prepare_output_dir(out, ["suite.json", "table.md"], overwrite)
    t0 = time.time()
    patients = prepare_cohort(conf)
    val_patients = patients if conf["split"] == "val" else None
    baselines = [str(b) for b in conf.get("baselines") or []]
    if "handcrafted" in baselines or "handcrafted" in [str(e) for e in conf.get("checkpoints") or []]:
        if not conf["cohort"]["val_seeds"]:
            raise ColonMapperError(
                "the handcrafted baseline fits its vocabulary on validation patients: cohort.val_seeds is empty"
            )
        val_patients = val_patients or prepare_cohort(conf, conf["cohort"]["val_seeds"])
    cohort_secs = time.time() - t0
    describers = open_describers(conf, str(resolve_device(device)), val_patients or [])
    check_held_out(describers, patients)
    pairs = resolve_pairs(conf, describers)
    by_name = {d.name: d for d in describers}
    for a, b in pairs:
        check_same_input(by_name[a], by_name[b])
    cache_root = Path(conf["cohort"]["dir"]) / "descriptors"
    records: dict[str, list[dict]] = {}
    models: dict[str, dict] = {}
    for d in describers:
        t1 = time.time()
        records[d.name] = [evaluate_patient(d, p, conf, cache_root) for p in patients]
        secs = time.time() - t1
        per_patient = {str(r["seed"]): summarize([r]) for r in records[d.name]}
        models[d.name] = {
            "entry": d.entry,
            "fingerprint": d.fingerprint,
            "input_size": list(d.input_size) if d.input_size else None,
            "trained_on_phantom_seeds": list(d.trained_on),
            "pooled": summarize(records[d.name]),
            "per_patient": per_patient,
            "methods_compared": compare_methods(records[d.name], conf["bootstrap"]),
            "seconds": secs,
        }
        save_records(records_file(out, d.name), records[d.name])
        logger.info("suite: %s done in %.0f s", d.name, secs)
    comparisons = {f"{a} - {b}": compare_records(records[a], records[b], conf["bootstrap"]) for a, b in pairs}
    c = conf["cohort"]
    summary = {
        "format": FORMAT,
        "version": VERSION,
        "split": conf["split"],
        "seeds": {
            "test": c["test_seeds"], "validation": c["val_seeds"],
            "reject": {str(s): s + c["reject_offset"] for s in c["test_seeds"] + c["val_seeds"]},
            "measured": [p.seed for p in patients],
        },
        "cohort": {k: c[k] for k in COHORT_KEYS} | {"dir": str(Path(c["dir"]).resolve())},
        "filter": dict(conf["filter"]),
        "thresholds": conf.get("thresholds"),
        "si_reject": conf.get("si_reject"),
        "center": conf["center"],
        "bootstrap": conf["bootstrap"],
        "models": models,
        "comparisons": comparisons,
        "seconds": {"cohort": cohort_secs, "total": time.time() - t0},
    }  # fmt: skip
    write_text_atomic(out / "table.md", render_table(summary), True)
    write_json_atomic(out / "suite.json", summary, True)  # last: a rerun checks it
    return summary


def run(cfg) -> None:
    """CLI entry: ``colonmapper suite checkpoints=[...] out=DIR``."""
    from omegaconf import OmegaConf

    conf = OmegaConf.to_container(cfg, resolve=True)
    s = run_suite(conf, conf["out"], device=str(conf["device"]), overwrite=bool(conf["overwrite"]))
    print(render_table(s), end="")
    print(f"wrote {Path(conf['out']) / 'suite.json'}")


__all__ = [
    "BENCHMARKS",
    "EXPERIMENTS",
    "COHORT_KEYS",
    "cohort_roles",
    "Patient",
    "prepare_patient",
    "build_canonical_nodes",
    "prepare_cohort",
    "SPECIAL",
    "Describer",
    "open_network",
    "open_untrained",
    "open_handcrafted",
    "open_describers",
    "check_held_out",
    "cached_descriptors",
    "evaluate_patient",
    "RECOVERY_NODES",
    "recovery_steps",
    "records_file",
    "save_records",
    "load_records",
    "retrieval_stat",
    "pr_stat",
    "accuracy_stat",
    "lengths_of",
    "lag_of",
    "LOC_GROUPS",
    "summarize",
    "compare_records",
    "compare_methods",
    "resolve_pairs",
    "render_table",
    "check_conf",
    "default_conf",
    "run",
    "run_suite",
]
