"""docs/results.md, generated from benchmarks/results/*.json and the archived studies' experiments/*/results/*.json:
every measured table, with the date and machine it was measured on and the command that reproduces it, so that no
number in the docs can drift from its JSON (tests/test_results_doc.py fails when they disagree).

    python benchmarks/results_doc.py          # writes docs/results.md
    python benchmarks/results_doc.py --check  # exit 1 when docs/results.md is not what the JSON gives
"""

from __future__ import annotations

import argparse
import ast
import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
DOC = HERE.parent / "docs" / "results.md"
EXPERIMENTS = HERE.parent / "experiments"


def _cell(v) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, (dict, list)):
        return json.dumps(v, separators=(",", ":")).replace("|", "\\|")
    return "" if v is None else str(v).replace("|", "\\|")


def table(rows: list[dict]) -> list[str]:
    keys = list(dict.fromkeys(k for r in rows for k in r))
    out = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    out += ["| " + " | ".join(_cell(r.get(k)) for k in keys) + " |" for r in rows]
    return out


def script_of(name: str, folder: Path = HERE) -> Path | None:
    """The script in ``folder`` that writes results/<name>.json: the longest prefix of the name that is one
    (``learning_only`` is a run of ``learning.py``, ``patient_finetune_verified_val`` of ``patient_finetune.py``)."""
    parts = name.split("_")
    for end in range(len(parts), 0, -1):
        if (folder / f"{'_'.join(parts[:end])}.py").is_file():
            return folder / f"{'_'.join(parts[:end])}.py"
    return None


def _purpose(script: Path | None) -> str:
    """The first paragraph of the benchmark script's docstring."""
    if script is None:
        return ""
    doc = ast.get_docstring(ast.parse(script.read_text())) or ""
    return " ".join(doc.split("\n\n")[0].split())


def _interval(d: dict) -> str:
    lo, hi = d["interval"]
    return f"{d['difference']:+.3f} [{lo:+.3f}, {hi:+.3f}], {d['verdict']}"


def suite_extra(d: dict) -> list[str]:
    s = d["suite"]
    seeds = s["seeds"]
    lines = [
        "",
        f"Test patients {seeds['test']}, validation patients {seeds['validation']}, reject images from seeds "
        f"{sorted(seeds['reject'].values())}; measured on the {s['split']} split ({seeds['measured']}). "
        f"Intervals: {s['bootstrap']['level']:.0%} paired bootstrap, patients resampled and blocks of "
        f"{s['bootstrap']['block']} frames inside each ({s['bootstrap']['samples']} resamples).",
        "",
        "| model | difference | value [interval], verdict |",
        "|---|---|---|",
    ]
    for name, m in s["models"].items():
        for k, v in m["methods_compared"].items():
            if ".all." in k:
                lines.append(f"| {name} | {k} | {_interval(v)} |")
    for pair, metrics in s["comparisons"].items():
        for k, v in metrics.items():
            if k.startswith("retrieval") or ".all." in k:
                lines.append(f"| {pair} | {k} | {_interval(v)} |")
    lines += ["", "Per patient (mAP intra / cross; Bayes+R and SI+R PR area over the three experiments):", ""]
    lines += ["| model | patient | mAP intra | mAP cross | SI+R | Bayes+R |", "|---|---|---|---|---|---|"]
    for name, m in s["models"].items():
        for seed, p in m["per_patient"].items():
            loc = p["localization"]["all"]
            lines.append(
                f"| {name} | {seed} | {p['retrieval']['intra']['mAP']:.3f} | {p['retrieval']['cross']['mAP']:.3f} | "
                f"{loc['SI+R']['pr_auc']:.3f} | {loc['Bayes+R']['pr_auc']:.3f} |"
            )
    return lines


def filter_selection_extra(d: dict) -> list[str]:
    lines = ["", f"Chosen on the validation patients: **{d['chosen_on_validation']}**. On the test patients:", ""]
    lines += ["| difference | value [interval], verdict |", "|---|---|"]
    lines += [f"| {k} | {_interval(v)} |" for k, v in d["test"]["differences"].items()]
    if d.get("skipped"):
        lines += ["", "Not run: " + "; ".join(f"{k} ({v})" for k, v in d["skipped"].items())]
    return lines


def learning_extra(d: dict) -> list[str]:
    lines = []
    if d.get("claims"):
        lines += ["", "The paper's training claims (sum of intra and cross mAP, mean ± std over seeds):", ""]
        lines += table(d["claims"])
    if d.get("options"):
        lines += ["", "The heads and loss added as options, each against the paper's recipe (the same measure):", ""]
        lines += table(d["options"])
    if d.get("targets"):
        lines += [
            "",
            "Targets: " + ", ".join(f"{k} {_cell(v)}" for k, v in d["targets"].items() if k != "validation_mAP"),
        ]
    if d.get("start", "scratch") != "scratch" and (RESULTS / "learning.json").is_file():
        lines += starts_side_by_side(json.loads((RESULTS / "learning.json").read_text()), d)
    return lines


def _mean(v) -> float:
    return v["mean"] if isinstance(v, dict) else v


def starts_side_by_side(phantom: dict, imagenet: dict) -> list[str]:
    """Each row of the learning benchmark from the phantom-pretrained start (``learning``) beside the same row from
    the ImageNet start (the same patient seeds, recipe and training seeds; only the start differs)."""
    lines = ["", "Beside the phantom-pretrained start (`learning`: the same patient seeds, recipe and training seeds, "
             "measured with the code of its own date; mean mAP over seeds):", "",
             "| row | phantom start intra | ImageNet start intra | phantom start cross | ImageNet start cross |",
             "|---|---|---|---|---|"]  # fmt: skip
    pairs = [(n, phantom["baselines"][n], imagenet["baselines"][n]) for n in ("untrained", "handcrafted")]
    pairs.append(("the start, no fine-tuning", phantom["baselines"]["phantom-pretrained, no fine-tuning"],
                  imagenet["baselines"][f"ImageNet {imagenet['start']}, no fine-tuning"]))  # fmt: skip
    pairs += [(n, phantom["ablation"][n], v) for n, v in imagenet["ablation"].items() if n in phantom["ablation"]]
    for n, a, b in pairs:
        cells = [f"{_mean(x[k]):.3f}" for k in ("intra", "cross") for x in (a, b)]
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    return lines


def comparisons_extra(d: dict) -> list[str]:
    lines = ["", "| comparison | metric | value [interval], verdict |", "|---|---|---|"]
    for pair, metrics in d["comparisons"].items():
        lines += [f"| {pair} | {k} | {_interval(v)} |" for k, v in metrics.items()]
    return lines


def link_verifier_extra(d: dict) -> list[str]:
    lines = comparisons_extra(d) if d.get("comparisons") else []
    if d.get("chosen"):
        lines += [
            "",
            f"The learned fit chosen on the validation patients: {d['chosen']['rule']}, {d['chosen']['candidates']} "
            "candidates.",
        ]
    if d.get("graded"):
        chosen = ", ".join(f"{k} {v}" for k, v in d["graded"]["chosen on val"].items())
        lines += ["", f"Graded temporal prior and alignment, chosen on the validation patients by the hand-set rule's "
                  f"recall at precision 0.95 ({len(d['graded']['grid'])} settings tried; `temporal`, `mirror`, "
                  f"`alignment`: the parts' weights): {chosen}."]  # fmt: skip
    by = d.get("by_overlap")
    if by:
        bands = [k for k in next(iter(by.values())) if k.startswith("[")]
        lines += ["", "Test links found at the rule's threshold, by their ground-truth tissue overlap, and the overlaps "
                  "of its false links (a link is an overlap of 0.3 or more):", "",
                  "| rule | " + " | ".join(f"overlap {b}" for b in bands) + " | false links' overlaps |",
                  "|---|" + "---|" * (len(bands) + 1)]  # fmt: skip
        for rule, v in by.items():
            cells = [f"{v[b]['found']} of {v[b]['links']}" for b in bands]
            false = _cell(v["false links' overlaps"])
            lines.append(f"| {rule} | " + " | ".join(cells) + f" | {false} |")
    return lines


def live_extra(d: dict) -> list[str]:
    lines = pipeline_summary([r for r in d.get("rows", []) if r["part"] == "pipeline"])
    o = d.get("online")
    return lines + (online_extra(o) if o else [])


def pipeline_summary(rows: list[dict]) -> list[str]:
    """The describer thread against one frame at a time, over the patients of the ``pipeline`` part."""
    if not rows:
        return []
    speedup = [r["speedup"] for r in rows]
    slowest = min(rows, key=lambda r: r["pipeline_realtime_factor_10fps"])
    same = sum(bool(r["same_answers"] and r["same_loop_closures"]) for r in rows)
    return ["", f"The describer thread (`pipeline=true`): one frame at a time takes {_cell(min(speedup))} to "
            f"{_cell(max(speedup))} times as long (each patient's two runs back to back, on the same machine); the "
            f"slowest patient ({slowest['patient']}) runs at a real-time factor of "
            f"{_cell(slowest['pipeline_realtime_factor_10fps'])} at 10 fps (one frame at a time: "
            f"{_cell(slowest['serial_realtime_factor_10fps'])}). The answers, nodes and loop closures are the same "
            f"on {same} of {len(rows)} patients."]  # fmt: skip


def online_extra(o: dict) -> list[str]:
    keys = list(o["grid"])
    ok = [c for c in o["choice"] if c["precision"] is not None and c["precision"] >= 0.95]
    ok.sort(key=lambda c: (-c["recall"], c["candidates"], c["track_radius"]))
    lines = ["", f"Online mapping, loop settings replayed on validation patients {', '.join(map(str, o['chosen_on']))} "
             f"from each run's inliers ({o['settings_tried']} settings; the 10 of the highest recall at precision "
             f">= 0.95; `min_matches`, `track_matches` in inliers at 256 px):", ""]  # fmt: skip
    lines += table([{k: c[k] for k in keys + ["edges", "precision", "recall"]} for c in ok[:10]])
    same = "the defaults of conf/live.yaml" if o["chosen_is_default"] else "not conf/live.yaml's defaults"
    lines += ["", f"The rule chosen there is {same}. Each on the test patients (pooled; recall interval: patients "
              "resampled; the default minus it: paired, 95 %):", "",
              "| rule | settings | val precision | val recall | test edges | test precision (one-sided 95 % lower) "
              "| test recall [95 %] | default minus it, test recall | default minus it, test precision |",
              "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for name, m in o["rules"].items():
        if name == "chosen on val" and o["chosen_is_default"]:
            continue  # the defaults' row
        settings = " ".join(f"{k} {v}" for k, v in m["rule"].items())
        lo, hi = m["test_recall_interval_95"]
        diff = _interval(m["default_minus_this_recall"]) if "default_minus_this_recall" in m else ""
        pdiff = _interval(m["default_minus_this_precision"]) if "default_minus_this_precision" in m else ""
        lines.append(f"| {name} | {settings} | {_cell(m['val_precision'])} | {_cell(m['val_recall'])} | "
                     f"{m['test_edges']} | {_cell(m['test_precision'])} ({_cell(m['test_precision_lower_95'])}) | "
                     f"{_cell(m['test_recall'])} [{_cell(lo)}, {_cell(hi)}] | {diff} | {pdiff} |")  # fmt: skip
    v = o.get("verifier")
    if v:
        f, m = v["fitted_on"], o["rules"]["learned verifier (fitted on train)"]
        lines += ["", f"The loop verifier (`loop.verifier`): logistic regression over a candidate's evidence, fitted on "
                  f"training patients {', '.join(map(str, f['patients']))} ({f['candidates']} candidates at "
                  f"conf/live.yaml's rule, {f['revisits']} of them revisits in the ground truth) at L2 strengths "
                  f"1/c, c in {v['c']}; c, the candidates, track radius, fill and threshold chosen on the validation "
                  f"patients ({v['settings_tried']} settings; the 10 of the highest recall at precision >= 0.95):",
                  ""]  # fmt: skip
        vk = ["c", "candidates", "track_radius", "fill", "threshold", "edges", "precision", "recall"]
        vok = [c for c in v["choice"] if c["precision"] is not None and c["precision"] >= 0.95]
        vok.sort(key=lambda c: (-c["recall"], c["c"], c["candidates"], c["track_radius"], -c["threshold"]))
        lines += table([{k: c[k] for k in vk} for c in vok[:10]])
        coef = ", ".join(f"{k} {_cell(c)}" for k, c in m["coef"].items())
        lines += ["", f"Its coefficients (standardised features): {coef}."]
    prev = o.get("previous_rule")
    if prev:
        lines += ["", f"The previous rule (the filter's answer and the 2 best-scoring old nodes checked a frame, a "
                  f"revisit where 2 of 3 frames' checks passed within 1 node; its own run on the same maps): test "
                  f"recall {_cell(prev['test_recall'])}; the default minus it: "
                  f"{_interval(prev['default_minus_this_recall'])}."]  # fmt: skip
    return lines


def transition_extra(d: dict) -> list[str]:
    f, p = d["fitted"], d["paper"]
    same = (f["m"], f["alpha"]) == (p["m"], p["alpha"])
    return ["", f"Fitted: m {f['m']}, alpha {_cell(f['alpha'])} over {f['steps']} query steps of {f['walks']} walks "
            f"({'the paper' + chr(39) + 's values: filter.transition=fitted runs as fixed for this checkpoint' if same else 'the paper: m ' + str(p['m']) + ', alpha ' + _cell(p['alpha'])})."]  # fmt: skip


def place_content_extra(d: dict) -> list[str]:
    cv = d["content_cv_mean"]
    lines = ["", "What the wall shows from place to place inside one segment: the coefficient of variation between "
             f"{_cell(d.get('window_mm', 20))} mm windows (mean over segments and patients {', '.join(map(str, d['seeds']))}):", ""]  # fmt: skip
    lines += table([{k.removeprefix("CV "): v for k, v in cv.items()}])
    folds = ", ".join(f"{s} {_cell(v)}" for s, v in d["fold_spacing_cv"].items())
    return lines + ["", f"Haustral fold spacing, std over mean, per patient: {folds}."]


# a results file with paired "comparisons" and no section of its own gets comparisons_extra
EXTRA = {"live": live_extra, "transition_fit": transition_extra, "suite": suite_extra, "suite_val": suite_extra,
         "filter_selection": filter_selection_extra, "learning": learning_extra,
         "learning_effl2_blocks5": learning_extra, "place_content": place_content_extra,
         "place_content_test": place_content_extra, "link_verifier": link_verifier_extra,
         "link_verifier_effl2": link_verifier_extra}  # fmt: skip


#: results whose rows are of several parts (the ``part`` key), each with columns of its own
BY_PART = {"live", "precision"}

FINDINGS = Path(__file__).resolve().parents[1] / "docs" / "findings.md"


def section(path: Path, folder: Path = HERE, level: str = "##") -> list[str]:
    """One results file as a section: what its script measures, when and where, how to reproduce it, its table."""
    d = json.loads(path.read_text())
    name = path.stem
    script = script_of(name, folder)
    where = script.relative_to(HERE.parent).as_posix() if script else None
    command = d.get("command") or (f"python {where}" if where else "?")
    if script is not None and folder != HERE:  # an archived study, moved from benchmarks/ with its stored command
        command = command.replace(f"benchmarks/{script.name}", where)
    lines = ["", f"{level} {name}", ""]
    purpose = _purpose(script)
    if purpose:
        lines += [purpose, ""]
    lines += [f"Measured {d.get('date', '?')} on {d.get('machine', '?')}; reproduce with `{command}`.", ""]
    rows = d.get("rows") or []
    if name in BY_PART:  # its parts measure different things: a table each, of its own columns
        for n, part in enumerate(dict.fromkeys(r["part"] for r in rows)):
            lines += ([""] if n else []) + [f"Part `{part}`:", ""]
            lines += table([{k: v for k, v in r.items() if k != "part"} for r in rows if r["part"] == part])
    else:
        lines += table(rows)
    if name in EXTRA:
        lines += EXTRA[name](d)
    elif isinstance(d.get("suite"), dict):  # benchmarks/suite.py under another --name
        lines += suite_extra(d)
    elif d.get("comparisons"):
        lines += comparisons_extra(d)
    return lines


def decided(topic: Path) -> str:
    """The line of an experiment's README that says what it decided."""
    readme = topic / "README.md"
    text = " ".join(readme.read_text().split()) if readme.is_file() else ""
    return text[text.index("What it decided:") :] if "What it decided:" in text else ""


def render(results: Path = RESULTS, experiments: Path = EXPERIMENTS) -> str:
    lines = [
        "# Measured results",
        "",
        "Generated by `python benchmarks/results_doc.py` from `benchmarks/results/*.json` (the maintained benchmarks)",
        "and `experiments/*/results/*.json` (archived studies, at the end); do not edit by hand.",
        "Each section names the date and machine of its measurement and the command that reproduces it.",
    ]
    if FINDINGS.is_file():  # the hand-written reading of the sections below (docs/findings.md)
        lines += ["", FINDINGS.read_text().rstrip()]
    for path in sorted(results.glob("*.json")):
        lines += section(path)
    topics = sorted(t for t in experiments.iterdir() if (t / "results").is_dir()) if experiments.is_dir() else []
    if topics:
        lines += ["", "# Experiments (archive)", "",
                  "One-off studies whose decisions the defaults and the findings above record; each folder of",
                  "`experiments/` holds its scripts, its results and what it decided."]  # fmt: skip
    for topic in topics:
        lines += ["", f"## experiments/{topic.name}", "", decided(topic)]
        for path in sorted((topic / "results").glob("*.json")):
            lines += section(path, topic, "###")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--check", action="store_true")
    args = ap.parse_args()
    text = render()
    if args.check:
        if not DOC.is_file() or DOC.read_text() != text:
            sys.exit(f"{DOC} is not what the results JSON files give: run python benchmarks/results_doc.py")
        return
    DOC.write_text(text)
    print(f"wrote {DOC}")


if __name__ == "__main__":
    main()
