"""The full demo against its committed record: every mAP, PR area, paired difference, node, link and registration
count of a fresh `make demo` beside `benchmarks/records/demo_full.json`, within the platform tolerance
(colonmapper.demo.RECORD_TOLERANCE). A number that moves past it fails (exit 1) until the record is updated in the
same commit (``--update``), with a CHANGELOG line saying why.

    python benchmarks/demo_record.py                        # runs the demo into demo_out (reusing its stages), compares
    python benchmarks/demo_record.py --summary demo_out/summary.json   # compares a finished run
    python benchmarks/demo_record.py --summary demo_out/summary.json --update   # the run becomes the record
    python benchmarks/demo_record.py --summary OUT/summary.json --record tests/records/demo_quick.json --update
                                                            # the quick demo's record (the test's, `quick=true`)
    python benchmarks/demo_record.py --phantom-version 2    # the demo on the anatomical phantom, against its own
                                                            # record (records/demo_full_v2.json, results/demo_record_v2.json)
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from _common import report

from colonmapper.demo import RECORD_TOLERANCE, demo_numbers, record_differences

RECORDS = {1: Path(__file__).resolve().parent / "records" / "demo_full.json",
           2: Path(__file__).resolve().parent / "records" / "demo_full_v2.json"}  # fmt: skip
RESULT_NAMES = {1: "demo_record", 2: "demo_record_v2"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--summary", type=Path, help="a finished demo's summary.json (default: run the demo into --out)")
    ap.add_argument("--out", type=Path, default=None, help="default: demo_out (demo_v2_out for --phantom-version 2)")
    ap.add_argument("--phantom-version", type=int, choices=sorted(RECORDS), default=1)
    ap.add_argument("--record", type=Path, default=None, help="default: the version's full-demo record")
    ap.add_argument("--update", action="store_true", help="write the run's numbers as the record")
    args = ap.parse_args()
    version = args.phantom_version
    args.record = args.record or RECORDS[version]
    args.out = args.out or Path("demo_out" if version == 1 else "demo_v2_out")
    summary_path = args.summary
    if summary_path is None:
        subprocess.run([sys.executable, "-m", "colonmapper.cli", "demo", f"out={args.out}",
                        f"phantom_version={version}"], check=True)  # fmt: skip
        summary_path = args.out / "summary.json"
    summary = json.loads(summary_path.read_text())
    fresh = demo_numbers(summary)
    if args.update:
        args.record.parent.mkdir(parents=True, exist_ok=True)
        args.record.write_text(json.dumps(fresh, indent=1, sort_keys=True) + "\n")
        print(f"wrote {args.record}")
    record = json.loads(args.record.read_text())
    differences = record_differences(record, fresh)
    rows = [
        {
            "number": k,
            "record": record.get(k),
            "fresh": fresh.get(k),
            "difference": None if record.get(k) is None or fresh.get(k) is None else fresh[k] - record[k],
            "tolerance": RECORD_TOLERANCE[k.rsplit(".", 1)[1]],
        }
        for k in sorted(set(record) | set(fresh))
    ]
    if args.record.resolve() == RECORDS[version].resolve():  # a full demo's record: its comparison is a results file
        command = "python benchmarks/demo_record.py" + (f" --phantom-version {version}" if version != 1 else "")
        report(RESULT_NAMES[version], rows, {"command": command, "outside_tolerance": differences,
                                             "demo_total_s": summary.get("total_s")})  # fmt: skip
    else:  # another record (the quick demo's, tests/records/): the table only
        for r in rows:
            print(f"{r['number']}: record {r['record']}, fresh {r['fresh']}")
    if differences:
        print("outside the record's tolerance:\n  " + "\n  ".join(differences))
        sys.exit(1)
    print(f"all {len(rows)} numbers within the record's tolerance")


if __name__ == "__main__":
    main()
