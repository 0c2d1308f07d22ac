"""docs/results.md is generated from benchmarks/results/*.json and must agree with it."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))

import results_doc  # noqa: E402


def test_docs_results_is_what_the_json_gives():
    assert (ROOT / "docs" / "results.md").read_text() == results_doc.render(), (
        "docs/results.md is stale: run python benchmarks/results_doc.py"
    )


def test_a_changed_number_changes_the_generated_doc(tmp_path):
    shutil.copy(ROOT / "benchmarks" / "results" / "suite.json", tmp_path / "suite.json")
    before = results_doc.render(tmp_path)
    d = json.loads((tmp_path / "suite.json").read_text())
    d["rows"][0]["mAP cross"] = 0.123456
    (tmp_path / "suite.json").write_text(json.dumps(d))
    after = results_doc.render(tmp_path)
    assert after != before and "| 0.1235 |" in after
    assert "reproduce with `python benchmarks/suite.py" in after


def test_each_result_names_the_benchmark_that_wrote_it():
    bench = ROOT / "benchmarks"
    assert results_doc.script_of("learning_only") == bench / "learning.py"
    topic = ROOT / "experiments" / "patient_finetune"
    assert results_doc.script_of("patient_finetune_verified_val", topic) == topic / "patient_finetune.py"
    assert results_doc.script_of("backbones_v6_val", ROOT / "experiments" / "backbones") == (
        ROOT / "experiments" / "backbones" / "backbones.py"
    )
    assert results_doc.script_of("no_such_benchmark") is None
