"""Which Bayes filter settings to use by default: chosen on the validation patients, confirmed on the test patients.

Every configuration of ``CONFIGS`` (likelihood x decision rule) runs through the suite on ``split=val``; the one with
the highest pooled Bayes+R PR area there is then measured once on the test patients, against SI+R and against the
paper's filter, each difference with its paired interval. The test patients choose nothing.

    python benchmarks/filter_selection.py --checkpoint phantom --input-size 128
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import report  # noqa: E402

from colonmapper.suite import compare_records, load_records, records_file, run_suite  # noqa: E402

LIKELIHOODS = {
    "paper": {"likelihood": "paper"},
    "calibrated": {"likelihood": "calibrated"},
    "tempered (fitted tau)": {"likelihood": "tempered"},
    "rank": {"likelihood": "rank"},
}
DECISIONS = ("p_sum", "window_mode", "posterior")
CONFIGS = {f"{lk}, {dec}": {**v, "decision": dec} for lk, v in LIKELIHOODS.items() for dec in DECISIONS}
PAPER = "paper, p_sum"


def run(conf: dict, split: str, out: Path, samples: int) -> dict:
    return run_suite(
        {**conf, "split": split, "baselines": [], "bootstrap": {"samples": samples}}, out, device="auto", overwrite=True
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default="phantom")
    ap.add_argument("--input-size", type=int, default=None)
    ap.add_argument("--configs", default=None, help="';'-separated names of CONFIGS (default: all)")
    ap.add_argument("--val-samples", type=int, default=200)
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    names = [n.strip() for n in args.configs.split(";")] if args.configs else list(CONFIGS)
    unknown = [n for n in names if n not in CONFIGS]
    if unknown:
        sys.exit(f"--configs: unknown {unknown}; expected names of {list(CONFIGS)}")
    base = {"checkpoints": [args.checkpoint], "names": ["model"], "input_size": args.input_size}
    rows, skipped = [], {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        val = {}
        for name in names:
            try:
                s = run(
                    {**base, "filter": CONFIGS[name]}, "val", tmp / "val" / name.replace(" ", "_"), args.val_samples
                )
            except Exception as e:  # e.g. a likelihood the checkpoint has no calibration for
                skipped[name] = str(e).splitlines()[0]
                logging.warning("%s: skipped (%s)", name, skipped[name])
                continue
            m = s["models"]["model"]
            loc = m["pooled"]["localization"]["all"]
            val[name] = loc["Bayes+R"]["pr_auc"]
            rows.append(
                {
                    "config": name,
                    "val Bayes+R": loc["Bayes+R"]["pr_auc"],
                    "val SI+R": loc["SI+R"]["pr_auc"],
                    "val Bayes+R top-1": loc["Bayes+R"]["top1_accuracy"],
                    "val SI top-1": loc["SI"]["top1_accuracy"],
                }
            )
        if not val:
            sys.exit(f"no configuration ran: {skipped}")
        chosen = max(val, key=val.get)
        logging.info("chosen on validation: %s (Bayes+R %.3f)", chosen, val[chosen])
        test_dirs = {}
        tests = {}
        for name in dict.fromkeys([chosen, PAPER]):
            test_dirs[name] = tmp / "test" / name.replace(" ", "_")
            tests[name] = run({**base, "filter": CONFIGS[name]}, "test", test_dirs[name], 1000)
        t = tests[chosen]["models"]["model"]
        confirm = {
            "Bayes+R - SI+R (PR area)": t["methods_compared"]["Bayes+R - SI+R.all.pr_auc"],
            "Bayes+R - SI+R (top-1 accuracy)": t["methods_compared"]["Bayes+R - SI+R.all.top1_accuracy"],
            "Bayes - SI (top-1 accuracy)": t["methods_compared"]["Bayes - SI.all.top1_accuracy"],
        }
        if chosen != PAPER:
            a = load_records(records_file(test_dirs[chosen], "model"))
            b = load_records(records_file(test_dirs[PAPER], "model"))
            d = compare_records(a, b, tests[chosen]["bootstrap"])
            confirm["chosen - paper filter (Bayes+R PR area)"] = d["localization.all.Bayes+R.pr_auc"]
        for row in rows:
            row["chosen"] = "yes" if row["config"] == chosen else ""
        test_pooled = {k: v["models"]["model"]["pooled"] for k, v in tests.items()}
    report(
        "filter_selection",
        rows,
        {
            "checkpoint": args.checkpoint,
            "input_size": args.input_size,
            "chosen_on_validation": chosen,
            "seeds": tests[chosen]["seeds"],
            "skipped": skipped,
            "test": {"pooled": test_pooled, "differences": confirm},
            "command": " ".join(["python benchmarks/filter_selection.py", *sys.argv[1:]]),
        },
    )
    for k, v in confirm.items():
        lo, hi = v["interval"]
        print(f"test, {k}: {v['difference']:+.3f} [{lo:+.3f}, {hi:+.3f}] ({v['verdict']})")


if __name__ == "__main__":
    main()
