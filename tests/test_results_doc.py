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


def test_live_gets_a_table_per_part_and_the_pipelines_summary(tmp_path):
    rows = [
        {"part": "latency", "patient": 500, "latency_p50_ms": 25.0},
        {"part": "pipeline", "patient": 450, "speedup": 1.2, "serial_realtime_factor_10fps": 1.3,
         "pipeline_realtime_factor_10fps": 1.5, "same_answers": True, "same_loop_closures": True},
        {"part": "pipeline", "patient": 453, "speedup": 1.4, "serial_realtime_factor_10fps": 0.9,
         "pipeline_realtime_factor_10fps": 1.3, "same_answers": True, "same_loop_closures": False},
    ]  # fmt: skip
    (tmp_path / "live.json").write_text(json.dumps({"rows": rows}))
    text = "\n".join(results_doc.section(tmp_path / "live.json", tmp_path))
    latency, pipeline = text.split("Part `latency`:")[1].split("Part `pipeline`:")
    assert "| patient | latency_p50_ms |" in latency and "speedup" not in latency  # its own columns, no `part`
    assert "| patient | speedup | serial_realtime_factor_10fps |" in pipeline
    assert "1.2 to 1.4 times as long" in pipeline and "slowest patient (453)" in pipeline
    assert (
        "real-time factor of 1.3 at 10 fps (one frame at a time: 0.9)" in pipeline and "on 1 of 2 patients" in pipeline
    )
