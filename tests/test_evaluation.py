"""mAP / recall against hand-worked rankings, benchmark building, the table."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch

from colonmapper.cli import main
from colonmapper.errors import ColonMapperError
from colonmapper.evaluation import (
    average_precision,
    build_groundtruth_benchmark,
    center_by_sequence,
    load_benchmark,
    mean_average_precision,
    recall_at_k,
    save_benchmark,
)
from colonmapper.evaluation.retrieval import evaluate_benchmark, write_table
from colonmapper.evaluation.run import evaluate


def test_average_precision_hand_worked():
    # ranking: d0 (pos), d1, d2 (pos), d3
    sim = np.array([0.9, 0.8, 0.7, 0.1])
    assert average_precision(sim, [0, 2], "non_interpolated") == pytest.approx((1 + 2 / 3) / 2)
    assert average_precision(sim, [3], "non_interpolated") == pytest.approx(1 / 4)
    # cirtorch's trapezoids: (precision before + after each positive) / 2, averaged over positives
    assert average_precision(sim, [0, 2]) == pytest.approx(((1 + 1) / 2 + (1 / 2 + 2 / 3) / 2) / 2)
    assert average_precision(sim, [3]) == pytest.approx((0 + 1 / 4) / 2)


def test_trapezoidal_ap_matches_cirtorch_compute_ap():
    def compute_ap(ranks, nres):  # cirtorch.utils.evaluate.compute_ap, as published
        ap = 0.0
        for j, rank in enumerate(ranks):
            precision_0 = 1.0 if rank == 0 else j / rank
            precision_1 = (j + 1) / (rank + 1)
            ap += (precision_0 + precision_1) / nres / 2.0
        return ap

    rng = np.random.default_rng(0)
    for _ in range(20):
        sim = rng.random(50)
        pos = rng.choice(50, rng.integers(1, 10), replace=False)
        ranks = np.sort(np.flatnonzero(np.isin(np.argsort(-sim), pos)))
        assert average_precision(sim, pos) == pytest.approx(compute_ap(ranks, len(pos)))


def test_ties_are_pessimistic():
    sim = np.array([0.5, 0.5, 0.5])
    assert average_precision(sim, [0], "non_interpolated") == pytest.approx(1 / 3)  # a tie gives no credit
    assert average_precision(sim, [0]) == pytest.approx((0 + 1 / 3) / 2)


def test_queries_without_positives_are_excluded():
    sim = np.array([[0.9, 0.1], [0.2, 0.8]])
    m, ap = mean_average_precision(sim, [[0], []])
    assert m == pytest.approx(1.0) and np.isnan(ap[1])
    rec = recall_at_k(np.array([[0.1, 0.9, 0.5], [0.9, 0.1, 0.5]]), [[0], [0]], ks=(1, 2, 3))
    assert rec == {1: 0.5, 2: 0.5, 3: 1.0}


def test_groundtruth_benchmark_and_table(tiny_phantom, tmp_path):
    e0 = tiny_phantom / "exploration_00"
    b = build_groundtruth_benchmark(
        "intra", e0, np.arange(150, 300, 10), e0, np.arange(0, 150, 3), overlap=0.5, min_frame_gap=20
    )
    save_benchmark(tmp_path / "b.json", b)
    b = load_benchmark(tmp_path / "b.json")
    assert b["kind"] == "intra" and len(b["queries"]) > 5
    assert sum(len(p) > 0 for p in b["positives"]) >= len(b["queries"]) // 2

    # an oracle descriptor (the coverage itself) must beat a random one
    from colonmapper.phantom import load_coverage

    ids, occ = load_coverage(e0)
    oracle = occ.astype(np.float32) / np.maximum(np.linalg.norm(occ, axis=1, keepdims=True), 1)
    rng = np.random.default_rng(0)
    rand = rng.normal(size=(len(ids), 16)).astype(np.float32)
    good = evaluate_benchmark(b, lambda s, f: oracle[f])
    bad = evaluate_benchmark(b, lambda s, f: rand[f])
    assert good["mAP"] > 0.6 > bad["mAP"]
    write_table(
        [{"model": "oracle", "benchmark": "intra", **good}, {"model": "random", "benchmark": "intra", **bad}], tmp_path
    )
    rows = list(csv.reader(open(tmp_path / "table.csv")))
    assert rows[0] == ["model", "benchmark", "mAP", "R@1", "R@5", "R@10"] and len(rows) == 3
    assert "| oracle |" in (tmp_path / "table.md").read_text()


def test_eval_with_handcrafted_and_untrained_baselines(tiny_phantom, tmp_path):
    import torch

    from colonmapper.evaluation.run import evaluate
    from colonmapper.models import DescriptorNet, save_checkpoint

    e0 = tiny_phantom / "exploration_00"
    save_benchmark(
        tmp_path / "b.json",
        build_groundtruth_benchmark("intra", e0, np.arange(150, 300, 15), e0, np.arange(0, 150, 5), min_frame_gap=20),
    )
    torch.manual_seed(0)
    save_checkpoint(
        DescriptorNet({"arch": "resnet18", "aggregation": "gem", "input_size": [64, 64]}), tmp_path / "m.pt"
    )
    rows = evaluate(
        [str(tmp_path / "b.json")],
        tmp_path / "ev",
        {"checkpoints": [str(tmp_path / "m.pt")], "baselines": ["untrained", "handcrafted"], "device": "cpu",
         "names": ["mine"]},
    )  # fmt: skip
    assert [r["model"] for r in rows] == ["mine", "untrained", "handcrafted"]
    assert all(0 <= r["mAP"] <= 1 for r in rows)


def test_eval_compares_checkpoints_with_paired_intervals(tiny_phantom, tmp_path):
    import json

    from colonmapper.cli import main
    from colonmapper.evaluation.bootstrap import paired_difference

    e0, e1 = tiny_phantom / "exploration_00", tiny_phantom / "exploration_01"
    save_benchmark(
        tmp_path / "cross.json",
        build_groundtruth_benchmark("cross", e1, np.arange(150, 300, 5), e0, np.arange(150, 300, 3)),
    )
    out = tmp_path / "ev"
    # the shipped backbone against its random-weights twin: a large difference the interval must call
    assert main(["eval", f"benchmark=[{tmp_path / 'cross.json'}]", "checkpoints=[phantom]", "names=[shipped]",
                 "baselines=[untrained]", f"out={out}", "device=cpu", "bootstrap.samples=300"]) == 0  # fmt: skip
    res = json.loads((out / "results.json").read_text())
    assert res["format"] == "colonmapper-eval" and [r["model"] for r in res["rows"]] == ["shipped", "untrained"]
    (c,) = res["comparisons"]
    assert c["model"] == "untrained" and c["reference"] == "shipped" and c["benchmark"] == "cross"
    maps = {r["model"]: r["mAP"] for r in res["rows"]}
    assert c["difference"] == pytest.approx(maps["untrained"] - maps["shipped"], abs=1e-9)
    lo, hi = c["interval"]
    assert lo <= c["difference"] <= hi and c["verdict"] == "worse" and hi < 0
    # the very statistic the suite's bootstrap computes, from the stored per-query APs
    ap = {r["model"]: np.array(r["ap_per_query"], np.float64) for r in res["rows"]}
    mean = lambda v: lambda sel: float(np.mean(v[np.concatenate([rows for _, _, rows in sel])]))  # noqa: E731
    again = paired_difference(mean(ap["untrained"]), mean(ap["shipped"]), [{"cross": len(ap["shipped"])}], 300, 10)
    assert again["interval"] == pytest.approx(c["interval"])
    table = (out / "table.md").read_text()
    assert "| untrained | shipped | cross |" in table and "| worse |" in table
    # compare= another row, by name; a name that is no row is one line
    assert main(["eval", f"benchmark=[{tmp_path / 'cross.json'}]", "checkpoints=[phantom]", "names=[shipped]",
                 "baselines=[untrained]", f"out={tmp_path / 'ev2'}", "compare=untrained", "device=cpu",
                 "bootstrap.samples=50"]) == 0  # fmt: skip
    (c2,) = json.loads((tmp_path / "ev2" / "results.json").read_text())["comparisons"]
    assert c2["model"] == "shipped" and c2["verdict"] == "beats"
    assert main(["eval", f"benchmark=[{tmp_path / 'cross.json'}]", "checkpoints=[phantom]", "baselines=[untrained]",
                 f"out={tmp_path / 'ev3'}", "compare=nobody", "device=cpu"]) == 2  # fmt: skip


def test_eval_names_runs_by_folder_and_refuses_duplicates(tiny_phantom, tmp_path, run_cli):
    from colonmapper.models import DescriptorNet, save_checkpoint

    e0 = tiny_phantom / "exploration_00"
    for name in ("intra", "cross"):  # both built without a name: columns from their file stems
        r = run_cli("benchmark", "protocol=groundtruth", f"query={e0}", f"database={e0}", "query_frames=150:300:10",
                    "database_frames=0:150:5", f"out={tmp_path / (name + '.json')}", "min_frame_gap=20")  # fmt: skip
        assert r.returncode == 0, r.stderr
    for run in ("a", "b"):
        torch.manual_seed(ord(run))
        save_checkpoint(
            DescriptorNet({"arch": "resnet18", "aggregation": "gem", "input_size": [64, 64]}),
            tmp_path / "runs" / run / "best.pt",
        )
    cmd = ["eval", f"benchmark=[{tmp_path}/intra.json,{tmp_path}/cross.json]", "baselines=[]", "device=cpu"]
    r = run_cli(*cmd, f"checkpoints=[{tmp_path}/runs/a/best.pt,{tmp_path}/runs/b/best.pt]", f"out={tmp_path / 't'}")
    assert r.returncode == 0, r.stderr
    rows = {(x["model"], x["benchmark"]) for x in csv.DictReader(open(tmp_path / "t" / "table.csv"))}
    assert rows == {("a", "intra"), ("a", "cross"), ("b", "intra"), ("b", "cross")}
    r = run_cli(*cmd, f"checkpoints=[{tmp_path}/runs/a/best.pt,{tmp_path}/runs/a/best.pt]", f"out={tmp_path / 't2'}")
    assert r.returncode == 2 and "given twice" in r.stderr and not (tmp_path / "t2").exists()


@pytest.mark.parametrize(
    "content,message",
    [
        ("[1, 2]", "not a colonmapper benchmark file"),
        (
            '{"format": "colonmapper-benchmark", "version": 1, "sequences": ["s"], "queries": [[0, 1]], "positives": [[0]]}',
            "no 'database' list",
        ),
        (
            '{"format": "colonmapper-benchmark", "version": 1, "sequences": ["s"], "database": [[0, 1]], "queries": [],'
            ' "positives": []}',
            "the benchmark holds no query",
        ),
        (
            '{"format": "colonmapper-benchmark", "version": 1, "sequences": ["s"], "database": [[0, 1]],'
            ' "queries": [[3, 2]], "positives": [[0]]}',
            r"queries entry \[3, 2\] is not \[sequence index < 1, frame\]",
        ),
        (
            '{"format": "colonmapper-benchmark", "version": 1, "sequences": ["s"], "database": [[0, 1]],'
            ' "queries": [[0, 2]], "positives": [[]]}',
            "no query has a positive",
        ),
    ],
)
def test_malformed_benchmarks_are_one_line(tmp_path, content, message):
    from colonmapper.evaluation import load_benchmark

    (tmp_path / "b.json").write_text(content)
    with pytest.raises(ColonMapperError, match=f"b.json: {message}"):
        load_benchmark(tmp_path / "b.json")


def test_untrained_baseline_is_seeded_and_says_when_imagenet_is_missing(tmp_path, monkeypatch, caplog):
    import logging

    import torch

    from colonmapper.evaluation.run import untrained_model
    from colonmapper.models import DescriptorNet, save_checkpoint

    net = DescriptorNet({"arch": "resnet18", "aggregation": "gem", "input_size": [64, 64], "pretrained": "none"})
    net.config["pretrained"] = "imagenet"  # a run that started from ImageNet weights
    ck = save_checkpoint(net, tmp_path / "m.pt")
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "empty"))
    monkeypatch.setattr(
        torch.hub, "load_state_dict_from_url", lambda *a, **k: (_ for _ in ()).throw(OSError("offline"))
    )
    torch.manual_seed(123)  # the caller's RNG state must not matter
    with caplog.at_level(logging.WARNING):
        a, name = untrained_model(str(ck), "cpu")
    torch.manual_seed(456)
    b, _ = untrained_model(str(ck), "cpu")
    assert name == "untrained-random" and "random weights instead" in caplog.text
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    caplog.clear()
    with caplog.at_level(logging.WARNING):  # random weights asked for: no ImageNet file is looked for
        c, name = untrained_model(str(ck), "cpu", random=True)
    assert name == "untrained" and "random weights instead" not in caplog.text
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), c.state_dict().values()))


def test_merged_benchmarks_keep_each_querys_positives_over_the_union_of_databases():
    from colonmapper.evaluation import merge_benchmarks

    a = {"name": "a", "kind": "cross", "sequences": ["db_a", "q_a"], "database": [[0, 1], [0, 2]],
         "queries": [[1, 5]], "positives": [[1]], "ignore": [[]]}  # fmt: skip
    b = {"name": "b", "kind": "cross", "sequences": ["db_b", "q_b"], "database": [[0, 7]],
         "queries": [[1, 8], [1, 9]], "positives": [[0], []], "ignore": [[], [0]]}  # fmt: skip
    m = merge_benchmarks("val", [a, b])
    assert m["sequences"] == ["db_a", "q_a", "db_b", "q_b"] and m["kind"] == "cross"
    assert m["database"] == [[0, 1], [0, 2], [2, 7]]
    assert m["queries"] == [[1, 5], [3, 8], [3, 9]]
    assert m["positives"] == [[1], [2], []] and m["ignore"] == [[], [], [2]]
    assert [m["database"][j] for j in m["positives"][1]] == [[2, 7]]  # still b's own database frame


def _offset_benchmark():
    """Two explorations of 6 places; exploration 1 adds one large shared offset (its light / tint) to every frame."""
    rng = np.random.default_rng(3)
    places = rng.normal(size=(6, 16))
    offset = 4.0 * rng.normal(size=16)
    desc = {"e0": places, "e1": places + offset + 0.1 * rng.normal(size=(6, 16))}
    bench = {
        "sequences": ["e0", "e1"],
        "database": [[0, f] for f in range(6)],
        "queries": [[1, f] for f in range(6)],
        "positives": [[f] for f in range(6)],
    }

    def describe(seq, frames):
        x = desc[seq][frames]
        return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)

    return bench, describe


def test_sequence_centering_takes_out_what_an_exploration_shares():
    bench, describe = _offset_benchmark()
    raw = evaluate_benchmark(bench, describe)
    centered = evaluate_benchmark(bench, describe, center="sequence")
    assert raw["mAP"] < 0.8 and centered["mAP"] == pytest.approx(1.0)
    # rows of unit norm; a sequence is centred on its own rows only, whatever else is in the array
    x = np.r_[describe("e0", list(range(6))), describe("e1", list(range(6)))]
    y = center_by_sequence(x, np.r_[np.zeros(6), np.ones(6)])
    assert np.allclose(np.linalg.norm(y, axis=1), 1.0, atol=1e-6)
    assert np.allclose(y[:6], center_by_sequence(x[:6], np.zeros(6)), atol=1e-6)  # one sequence: its own mean only
    # a frame listed twice (query and database) counts once in its sequence's mean
    counted = np.ones(12, bool)
    dup = np.r_[x, x[:1]]
    assert np.allclose(
        center_by_sequence(dup, np.r_[np.zeros(6), np.ones(6), 0], np.r_[counted, False])[:12], y, atol=1e-6
    )
    with pytest.raises(ColonMapperError, match="center='mean'"):
        evaluate_benchmark(bench, describe, center="mean")
    with pytest.raises(ColonMapperError, match="do not match"):
        center_by_sequence(x, np.zeros(5))


def test_eval_center_option_is_checked_before_any_output(tmp_path):
    with pytest.raises(ColonMapperError, match="center='mean'"):
        evaluate([str(tmp_path / "missing.json")], tmp_path / "out", {"center": "mean"})
    assert not (tmp_path / "out").exists()
    code = main(["eval", f"benchmark={tmp_path / 'missing.json'}", "center=mean", f"out={tmp_path / 'out'}"])
    assert code == 2 and not (tmp_path / "out").exists()
