"""A reduced demo end to end: every stage, the report and the summary keys the README quotes."""

from __future__ import annotations

import json
from pathlib import Path

from colonmapper.demo import demo_numbers, record_differences

QUICK_RECORD = Path(__file__).resolve().parent / "records" / "demo_quick.json"


def test_quick_demo_end_to_end(tmp_path, run_cli):
    out = tmp_path / "demo"
    r = run_cli("demo", f"out={out}", "quick=true", "device=cpu")
    assert r.returncode == 0, r.stderr[-3000:]
    log = r.stderr
    s = json.loads((out / "summary.json").read_text())
    for model in ("trained", "untrained", "handcrafted"):
        for bench in ("intra", "cross"):
            assert 0 <= s["retrieval"][model][bench]["mAP"] <= 1
    for q in ("intra", "cross"):
        for m in ("SI", "SI+R", "Bayes", "Bayes+R"):
            assert 0 <= s["localization"][q][m]["pr_auc"] <= 1
    assert s["mapping"]["nodes"] >= 1 and s["covis"]["registered"] > 0
    # quality, not only ranges (the demo is deterministic): the trained descriptor tells places apart better than
    # the same network untrained
    r = s["retrieval"]
    assert r["trained"]["cross"]["mAP"] > r["untrained"]["cross"]["mAP"], r
    # the report's claims carry paired intervals: Bayes+R against SI+R, and the trained model against its start
    loc_diff = s["intervals"]["Bayes+R - SI+R (PR area)"]
    for q in ("intra", "cross"):
        want = s["localization"][q]["Bayes+R"]["pr_auc"] - s["localization"][q]["SI+R"]["pr_auc"]
        assert abs(loc_diff[q]["difference"] - want) < 1e-9
        lo, hi = loc_diff[q]["interval"]
        assert lo <= hi and loc_diff[q]["verdict"] in ("beats", "worse", "within noise")
    map_diff = s["intervals"]["trained - phantom-pretrained (mAP)"]["cross"]
    want = s["retrieval"]["trained"]["cross"]["mAP"] - s["retrieval"]["phantom-pretrained"]["cross"]["mAP"]
    assert abs(map_diff["difference"] - want) < 1e-9
    assert "paired intervals" in (out / "report.md").read_text()
    # the quick demo's numbers are pinned: a change that moves them fails here until the record is updated in the
    # same commit (python benchmarks/demo_record.py --summary OUT/summary.json --record RECORD --update), with a
    # CHANGELOG line saying why
    record = json.loads(QUICK_RECORD.read_text())
    moved = record_differences(record, demo_numbers(s))
    assert not moved, "the quick demo's numbers left tests/records/demo_quick.json:\n" + "\n".join(moved)
    assert s["training"]["history"][0]["epoch"] == -1  # the start validated before training (best.pt if unbeaten)
    # the validation patient's localization chooses best.pt too where it can (make demo); the quick demo's 35 frames a
    # phase at 128 px make no SIFT node, so it says so and chooses by retrieval alone
    assert s["training"]["chosen_by"] == "validation mAP"
    assert "no localization validation" in log and "val Bayes+R PR area" in (out / "report.md").read_text()
    for f in ("report.md", "map/map.png", "localization/intra/pr.png", "localization/cross/probability.png"):
        assert (out / f).is_file()
    # a rerun reuses every stage's output
    r2 = run_cli("demo", f"out={out}", "quick=true", "device=cpu")
    assert r2.returncode == 0 and "reusing existing output" in r2.stderr
    links = s["links"]  # the automatic links, measured against the phantom's ground truth
    assert links["trained_on"] == "auto" and 0 <= links["precision"] <= 1 and 0 <= links["recall"] <= 1
    from colonmapper.colmap_covis import read_cluster_links

    csv = out / "covis" / "exploration_00" / "cluster_links.csv"
    auto = json.loads((out / "links" / "links.json").read_text())
    assert set(read_cluster_links(csv)) == {(p["cluster_a"], p["cluster_b"]) for p in auto["pairs"] if p["linked"]}
    assert len(read_cluster_links(csv)) == links["automatic"] == s["covis"]["cluster_links"]
    truth = {(p["cluster_a"], p["cluster_b"]) for p in auto["pairs"] if p["truth"]}
    assert len(truth) == links["groundtruth"] and truth != set(read_cluster_links(csv))  # the next run's are other
    # the ground-truth stand-in on the same out: the finished model read the automatic links, so it is refused
    before = csv.read_text()
    r3 = run_cli("demo", f"out={out}", "quick=true", "device=cpu", "links=groundtruth")
    err = r3.stderr.strip().splitlines()
    assert r3.returncode == 2 and str(out / "train") in err[-1] and "other cluster links" in err[-1]
    assert csv.read_text() == before


def test_record_differences_name_each_number_past_its_tolerance():
    record = {"retrieval.trained.cross.mAP": 0.30, "localization.cross.SI.pr_auc": 0.40, "mapping.nodes.count": 28,
              "training.best_epoch.epoch": 2}  # fmt: skip
    same = {**record, "retrieval.trained.cross.mAP": 0.31, "mapping.nodes.count": 29}  # inside the tolerance
    assert record_differences(record, same) == []
    moved = {**record, "localization.cross.SI.pr_auc": 0.35, "mapping.nodes.count": 25, "training.best_epoch.epoch": -1}
    lines = record_differences(record, moved)
    assert len(lines) == 3 and lines[0].startswith("localization.cross.SI.pr_auc: record 0.4000, fresh 0.3500")
    assert any(line.startswith("mapping.nodes.count") for line in lines)
    missing = record_differences(record, {k: v for k, v in record.items() if k != "mapping.nodes.count"})
    assert missing == ["mapping.nodes.count: missing from the fresh run"]
