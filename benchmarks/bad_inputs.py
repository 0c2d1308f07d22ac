"""The hostile-input battery, rerun: every case of ``tests/test_bad_inputs.py`` (bad files, paths, outputs,
concurrent writers, full disks, foreign and malicious files), every schema rule with its hostile values
(``tests/test_schema.py``: NaN, infinities, out-of-range numbers, strings for booleans) and the viewer's hostile
labels (``tests/test_viewer.py``), counted by class.

A case passes only when the command exits 2 with one error line that names the file (or the key and what is
allowed), prints no traceback, and leaves every file that was there unchanged: so failures are the tracebacks,
silent wrong results and lost outputs together, and the table's last column must be 0.

    python benchmarks/bad_inputs.py
"""

from __future__ import annotations

import re
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ET
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import report  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SELECTION = [
    "tests/test_bad_inputs.py",
    "tests/test_schema.py",
    "tests/test_viewer.py::test_hostile_labels_never_become_markup",
    "tests/test_viewer.py::test_an_edited_or_foreign_localization_is_refused_in_one_line",
    "tests/test_viewer.py::test_a_string_pr_area_is_shown_as_not_available",
    "tests/test_viewer.py::test_the_page_never_throws_on_its_query_string",
    "tests/test_live.py::test_a_run_that_fails_at_its_first_frame_leaves_the_previous_run_whole",
    "tests/test_data.py::test_a_spreadsheet_saved_labels_csv_is_read",
    "tests/test_cli.py::test_every_commands_help_and_cfg_job_exit_0",
]


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        xml = Path(tmp) / "junit.xml"
        subprocess.run(
            [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", f"--junitxml={xml}", *SELECTION],
            cwd=ROOT,
            check=False,
        )
        cases = ET.parse(xml).getroot().iter("testcase")
        total, failed = Counter(), Counter()
        for case in cases:
            name = re.sub(r"\[.*\]$", "", case.get("name"))
            total[name] += 1
            if any(case.find(tag) is not None for tag in ("failure", "error", "skipped")):  # skipped is not clear
                failed[name] += 1
    rows = [{"class (test)": k, "cases": v, "clear": v - failed[k], "failing": failed[k]} for k, v in total.items()]
    rows.append({"class (test)": "all", "cases": sum(total.values()), "clear": sum(total.values()) - sum(failed.values()),
                 "failing": sum(failed.values())})  # fmt: skip
    report("bad_inputs", rows, {"selection": SELECTION, "command": "python benchmarks/bad_inputs.py"})


if __name__ == "__main__":
    main()
