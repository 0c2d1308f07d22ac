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
    "tests/test_viewer.py::test_the_page_reads_a_query_number_whole_or_opens_the_first_frame_with_a_note",
    "tests/test_label.py::test_the_page_refuses_what_another_web_page_can_send",
    "tests/test_label.py::test_hostile_requests_and_files_end_clear_with_nothing_written",
    "tests/test_verifier.py::test_a_broken_verifier_is_refused_in_one_line",
    "tests/test_fidelity.py::test_a_positives_csv_is_read_as_a_spreadsheet_writes_it_and_never_loses_a_row",
    "tests/test_models.py::test_a_weights_file_of_another_network_or_a_bare_tensor_is_one_line",
    "tests/test_suite.py::test_an_interval_on_fewer_queries_than_a_block_says_too_few_queries",
    "tests/test_launchers.py::test_a_misspelt_launcher_or_no_jobs_is_one_line_before_any_work",
    "tests/test_live.py::test_a_loop_verifier_with_nan_coefficients_or_a_zero_scale_is_refused",
    "tests/test_index.py::test_a_required_gpu_that_is_not_there_is_refused_with_the_options",
    "tests/test_bad_inputs.py::test_a_command_that_fails_before_writing_never_marks_another_commands_folder",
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
