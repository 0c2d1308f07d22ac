"""The Bayes filter against its equations, the reject rule, the p_sum window, P/R definitions."""

from __future__ import annotations

import numpy as np
import pytest

from colonmapper.evaluation.localization_pr import pr_curve, precision_recall_at
from colonmapper.localization import (
    BayesFilter,
    near_counts,
    paper_likelihood,
    predict,
    single_image,
    transition_matrix,
    window_sum,
)


@pytest.mark.parametrize("n", [1, 2, 5, 6, 40])
def test_transition_matches_equation(n):
    alpha, m = 0.05, 2
    T = transition_matrix(n, alpha, m)
    assert np.allclose(T.sum(0), 1)  # every column sums to 1
    if n >= 6:
        j = n // 2  # interior: banded (1-a)/(2m+1), elsewhere a/(n-2m-1)
        assert np.allclose(T[j - m : j + m + 1, j], (1 - alpha) / (2 * m + 1))
        assert np.allclose(np.delete(T[:, j], range(j - m, j + m + 1)), alpha / (n - 2 * m - 1))
        assert np.allclose(T[: m + 1, 0], (1 - alpha) / (m + 1))  # map end: near mass over the 3 nodes within m
        assert np.allclose(T[m + 1 :, 0], alpha / (n - m - 1))
    p = np.random.default_rng(n).random(n)
    p /= p.sum()
    assert np.allclose(predict(p, alpha, m), T @ p)


def test_likelihood_rules():
    s = np.array([0.95, 0.1, 0.6, 0.4, 0.45, 0.3, 0.2, 0.8, 0.7, 0.05])
    lik = paper_likelihood(s, top_k=7, rest=0.2, score_threshold=0.5, low_score=0.3)
    top7 = np.argsort(-s)[:7]
    rest = np.setdiff1d(np.arange(10), top7)
    assert np.allclose(lik[rest], 0.2)
    assert np.allclose(lik[top7], np.where(s[top7] < 0.5, 0.3, s[top7]))


def test_p_sum_window_is_truncated_at_the_ends():
    assert window_sum(np.array([1.0, 0, 0, 0, 0, 0, 0, 0]), 3).tolist() == [1, 1, 1, 1, 0, 0, 0, 0]
    nodes = [np.eye(10)[i : i + 1] for i in range(10)]
    for decision, first, last in (("p_sum", 3, 6), ("window_mode", 0, 9), ("posterior", 0, 9)):
        bf = BayesFilter(nodes, w=3, decision=decision)
        for _ in range(5):
            r = bf.step(np.eye(10)[0])
        # the paper's argmax p_sum can never report nodes 0..2 (its window is truncated there)
        assert r.node == first and r.accepted, decision
        bf.reset()
        for _ in range(5):
            r = bf.step(np.eye(10)[9])
        assert r.node == last, decision


def test_reject_rule_runs_prediction_only():
    nodes = [np.eye(4)[i : i + 1] for i in range(4)]
    reject = np.eye(4)[[3, 3, 3]] * 0 + np.array([0, 0, 0.8, 0.6])  # wall images
    bf = BayesFilter(nodes, reject / np.linalg.norm(reject, axis=1, keepdims=True), reject_k=3)
    prior = bf.posterior.copy()
    wall = np.array([0, 0, 0.8, 0.6])
    r = bf.step(wall)
    assert r.rejected and not r.accepted
    assert np.allclose(r.posterior, predict(prior, bf.alpha, bf.m))
    r = bf.step(np.eye(4)[0])
    assert not r.rejected


def _scripted(n_nodes=30, frames=150, seed=0):
    rng = np.random.default_rng(seed)
    d = 64
    basis = np.linalg.qr(rng.normal(size=(d, d)))[0][:n_nodes]
    nodes = [basis[i : i + 1] for i in range(n_nodes)]
    labels = np.array(["rectum", "sigmoid", "descending", "transverse", "ascending", "cecum"])[np.arange(n_nodes) // 5]
    true_node = np.minimum((np.arange(frames) * n_nodes) // frames, n_nodes - 1)
    q = basis[true_node] * 0.8 + rng.normal(0, 0.08, (frames, d))
    bad = rng.random(frames) < 0.3  # a third of the frames look strongly like a distant place
    far = (true_node + n_nodes // 2) % n_nodes
    q[bad] = basis[far[bad]] * 0.9 + basis[true_node[bad]] * 0.5 + rng.normal(0, 0.05, (bad.sum(), d))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return nodes, q, labels, labels[true_node]


@pytest.mark.parametrize("decision, accuracy", [("p_sum", 0.8), ("window_mode", 0.9), ("posterior", 0.9)])
def test_bayes_beats_single_image_on_a_scripted_case(decision, accuracy):
    nodes, q, node_labels, truth = _scripted()
    bf = BayesFilter(nodes, score_threshold=0.5, low_score=0.3, decision=decision)
    bayes_node, bayes_conf, si_node, si_conf = [], [], [], []
    for x in q:
        r = bf.step(x)
        bayes_node.append(r.node)
        bayes_conf.append(r.score)
        n, s, _ = single_image(r.node_scores, 0.55)
        si_node.append(n)
        si_conf.append(s)
    bayes = pr_curve(node_labels[bayes_node], np.array(bayes_conf), truth)
    si = pr_curve(node_labels[si_node], np.array(si_conf), truth)
    assert bayes["area"] > si["area"] + 0.1
    # p_sum cannot report the first or last w nodes: it loses the ends of the map
    assert np.mean(node_labels[bayes_node] == truth) > accuracy


def test_pr_definitions_hand_worked():
    pred = np.array(["a", "a", "b", "b", "c"])
    conf = np.array([0.9, 0.8, 0.7, 0.6, 0.5])
    true = np.array(["a", "b", "b", "none", "c"])  # the none frame is excluded from P and R
    c = pr_curve(pred, conf, true)
    # thresholds over the 4 labelled frames: TP 1,1,2,3 of accepted 1,2,3,4; recall /4
    assert np.allclose(c["recall"], [0.25, 0.25, 0.5, 0.75])
    assert np.allclose(c["precision"], [1, 0.5, 2 / 3, 0.75])
    assert c["area"] == pytest.approx(0.25 * 1 + 0 + 0.25 * 2 / 3 + 0.25 * 0.75)
    p, r = precision_recall_at(pred, np.array([1, 1, 0, 1, 0], bool), true)
    assert (p, r) == (0.5, 0.25)
    rej = pr_curve(pred, conf, true, rejected=np.array([0, 1, 0, 0, 0], bool))
    assert rej["recall"][-1] == pytest.approx(0.75) and rej["precision"][-1] == pytest.approx(1.0)


def test_near_counts():
    assert near_counts(6, 2).tolist() == [3, 4, 5, 5, 4, 3]


def test_map_then_localize_commands_on_a_phantom(tiny_phantom, tmp_path, run_cli):
    """The user's path: a checkpoint, `colonmapper map` on one withdrawal, `colonmapper localize` of the other
    exploration with the reject set; every output file, the four methods, and the model's skip threshold."""
    import csv
    import json

    import torch

    from colonmapper.mapping import load_map
    from colonmapper.models import DescriptorNet, save_checkpoint

    torch.manual_seed(0)
    ck = save_checkpoint(
        DescriptorNet({"arch": "resnet18", "aggregation": "gem", "input_size": [96, 96], "pretrained": "none"}),
        tmp_path / "m.pt",
    )

    def cli(*args):
        r = run_cli(*args)
        assert r.returncode == 0, r.stderr[-2000:]
        return r

    cli(
        "map",
        f"checkpoint={ck}",
        f"sequence={tiny_phantom / 'exploration_00'}",
        "frames=150:300",
        "mapping.n_skip=0",
        "mapping.min_matches=5",
        f"out={tmp_path / 'map'}",
    )
    topo = load_map(tmp_path / "map" / "map.npz")
    assert topo.params["s_skip"] == 0.92  # GeM checkpoint: the paper's GeM value
    assert topo.num_nodes >= 3 and (tmp_path / "map" / "map.png").is_file()
    stats = json.loads((tmp_path / "map" / "map_stats.json").read_text())
    assert stats["nodes"] == topo.num_nodes and stats["matcher"] == "sift"
    cli(
        "localize",
        f"checkpoint={ck}",
        f"map={tmp_path / 'map' / 'map.npz'}",
        f"sequence={tiny_phantom / 'exploration_01'}",
        "frames=150:300:5",
        f"reject={tiny_phantom / 'reject'}",
        f"out={tmp_path / 'loc'}",
    )
    summary = json.loads((tmp_path / "loc" / "summary.json").read_text())
    for method in ("SI", "SI+R", "Bayes", "Bayes+R"):
        assert 0.0 <= summary[method]["pr_auc"] <= 1.0
        assert 0.0 <= summary[method]["precision"] <= 1.0 and 0.0 <= summary[method]["recall"] <= 1.0
    with open(tmp_path / "loc" / "frames.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["frame"]) for r in rows] == list(range(150, 300, 5))
    for name in ("table.md", "pr.png", "probability.png"):
        assert (tmp_path / "loc" / name).is_file()
    assert summary["rules"]["index"] == "exact"  # a small map: below index.crossover
    # faiss's flat index, each frame's 70 best map images: the nodes the filter weighs are the same, so is every answer
    cli(
        "localize", f"checkpoint={ck}", f"map={tmp_path / 'map' / 'map.npz'}",
        f"sequence={tiny_phantom / 'exploration_01'}", "frames=150:300:5", f"reject={tiny_phantom / 'reject'}",
        "index.kind=flat", "index.k=70", f"out={tmp_path / 'loc_flat'}",
    )  # fmt: skip
    assert json.loads((tmp_path / "loc_flat" / "summary.json").read_text())["rules"]["index"] == "flat"
    with open(tmp_path / "loc_flat" / "frames.csv") as f:
        flat = list(csv.DictReader(f))
    assert len(flat) == len(rows)
    for a, b in zip(flat, rows):  # faiss's inner products and numpy's differ in the last float32 bit
        assert {k: v for k, v in a.items() if "score" not in k} == {k: v for k, v in b.items() if "score" not in k}
        assert all(abs(float(a[k]) - float(b[k])) < 1e-3 for k in a if "score" in k)
    again = run_cli("localize", f"checkpoint={ck}", f"map={tmp_path / 'map' / 'map.npz'}",
                    f"sequence={tiny_phantom / 'exploration_01'}", f"out={tmp_path / 'loc'}")  # fmt: skip
    assert again.returncode == 2 and "overwrite" in again.stderr  # never overwrites a result


def test_node_scores_one_or_many_descriptors():
    from colonmapper.localization import node_scores, reject_test

    image_desc = np.eye(5, dtype=np.float32)
    node_ptr = np.array([0, 2, 5])  # node 0: images 0-1, node 1: images 2-4
    q = np.array([[0.1, 0.9, 0, 0, 0], [0, 0, 0.2, 0.3, 0.8]], np.float32)
    assert node_scores(q, image_desc, node_ptr) == pytest.approx(np.array([[0.9, 0], [0, 0.8]]))
    assert node_scores(q[1], image_desc, node_ptr) == pytest.approx(np.array([0, 0.8]))
    assert reject_test(np.array([0.5, 0.4, 0.3]), np.array([0.9, 0.1, 0.1]), k=1)
    assert not reject_test(np.array([0.5, 0.4, 0.3]), np.array([0.9, 0.1, 0.1]), k=3)


def test_localization_imports_without_torch():
    # the filter, its runner and the map file are plain numpy: a Bayes filter runs where torch is not installed
    import subprocess
    import sys

    code = "import sys, colonmapper.localization, colonmapper.mapping.mapfile; print('torch' in sys.modules)"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "False"


def test_tempered_and_rank_likelihoods_keep_score_differences_and_need_their_parameters():
    from colonmapper.belief import rank_likelihood, tempered_likelihood
    from colonmapper.errors import ColonMapperError
    from colonmapper.localization.bayes import BayesFilter
    from colonmapper.thresholds import filter_params, paper_thresholds

    s = np.array([0.97, 0.99, 0.96, 0.5])
    lik = tempered_likelihood(s, 0.01, floor=1e-3)
    assert lik[1] == 1.0 and lik[0] == pytest.approx(np.exp(-2)) and lik[3] == 1e-3  # floored, never 0
    assert tempered_likelihood(s, 0.01, top_k=2)[2] == 1e-3  # outside the top 2
    assert rank_likelihood(s, [0.5, 0.2, 0.1]).tolist() == [0.2, 0.5, 0.1, 0.1]
    nodes = [np.eye(4, dtype=np.float32)[i : i + 1] for i in range(4)]
    with pytest.raises(ColonMapperError, match="likelihood=tempered needs a temperature"):
        BayesFilter(nodes, likelihood="tempered")
    with pytest.raises(ColonMapperError, match="likelihood=rank needs a calibrated checkpoint"):
        BayesFilter(nodes, likelihood="rank")
    th = {**paper_thresholds("gem"), "tau": 0.004, "rank_likelihood": [0.6, 0.1]}
    assert filter_params(th, {"likelihood": "tempered", "tau": None})["tau"] == 0.004  # the checkpoint's fit
    assert filter_params(th, {"likelihood": "tempered", "tau": 0.02})["tau"] == 0.02  # the user's value wins
    bf = BayesFilter(nodes, **filter_params(th, {"likelihood": "tempered", "tau": None, "m": 1, "alpha": 0.05}))
    r = None
    for _ in range(3):
        r = bf.step_scores(np.array([0.95, 0.96, 0.99, 0.94]))
    assert int(np.argmax(r.posterior)) == 2


def test_rank_likelihood_by_partition_equals_the_full_sort():
    from colonmapper.belief import rank_likelihood, tempered_likelihood

    rng = np.random.default_rng(1)
    table = list(np.linspace(0.5, 0.01, 30))
    for n in (5, 29, 30, 500):
        s = rng.random(n)
        ranks = np.empty(n, int)
        ranks[np.argsort(-s, kind="stable")] = np.arange(n)
        assert np.allclose(rank_likelihood(s, table), np.maximum(np.asarray(table)[np.minimum(ranks, 29)], 1e-3))
        full = np.maximum(np.exp((s - s.max()) / 0.01), 1e-3)
        full[ranks >= 7] = 1e-3
        assert np.allclose(tempered_likelihood(s, 0.01, top_k=7), full)


def test_localization_summary_gives_top1_accuracy_beside_pr_area():
    from types import SimpleNamespace

    from colonmapper.localization.run import evaluate_localization

    topo = SimpleNamespace(node_labels=np.array(["cecum", "ascending", "rectum"]))
    nodes = np.array([0, 1, 2, 2])
    methods = {m: {"node": nodes, "score": np.array([0.9, 0.8, 0.7, 0.6]), "accepted": np.ones(4, bool)}
               for m in ("SI", "SI+R", "Bayes", "Bayes+R")}  # fmt: skip
    result = {"methods": methods, "rejected": np.zeros(4, bool), "rejected_si": np.zeros(4, bool)}
    labels = {0: "cecum", 1: "cecum", 2: "rectum", 3: "none"}
    s = evaluate_localization(topo, result, np.arange(4), labels)
    assert s["Bayes+R"]["top1_accuracy"] == pytest.approx(2 / 3)  # 'none' frames left out
    assert np.isnan(evaluate_localization(topo, result, np.arange(4), {})["SI"]["top1_accuracy"])  # no labels


def test_the_lag_is_the_shift_at_which_reported_regions_agree_with_the_labels_best():
    from types import SimpleNamespace

    from colonmapper.evaluation.localization_pr import best_lag, shift_agreement
    from colonmapper.localization.run import evaluate_localization

    regions = ["cecum", "ascending", "transverse", "descending", "sigmoid", "rectum"]
    truth = np.repeat(np.arange(6), 4)  # 24 query steps through 6 regions
    late = np.r_[[0, 0], truth[:-2]]  # the answer trails the truth by 2 steps
    assert best_lag(*shift_agreement(late, truth, np.ones(24, bool)))["lag_query_steps"] == 2
    assert best_lag(*shift_agreement(truth, truth, np.ones(24, bool)))["lag_query_steps"] == 0
    topo = SimpleNamespace(node_labels=np.array(regions))
    methods = {m: {"node": late if m == "Bayes+R" else truth, "score": np.ones(24), "accepted": np.ones(24, bool)}
               for m in ("SI", "SI+R", "Bayes", "Bayes+R")}  # fmt: skip
    result = {"methods": methods, "rejected": np.zeros(24, bool), "rejected_si": np.zeros(24, bool)}
    s = evaluate_localization(topo, result, np.arange(24), {t: regions[r] for t, r in enumerate(truth)})
    assert s["Bayes+R"]["lag_query_steps"] == 2 and s["SI"]["lag_query_steps"] == 0
    assert evaluate_localization(topo, result, np.arange(24), {})["SI"]["lag_query_steps"] is None


def test_a_localization_validator_scores_descriptors_by_their_pr_area(tiny_phantom):
    """The validator train(data={"validators": ...}) takes: descriptors that know where each frame is localize the entry on
    SIFT nodes of the withdrawal far better than random ones; bad set-ups are refused before any epoch."""
    import csv

    import cv2

    from colonmapper.data import open_sequence, read_labels
    from colonmapper.errors import ColonMapperError
    from colonmapper.localization import localization_validator
    from colonmapper.mapping import canonical_nodes
    from colonmapper.thresholds import paper_thresholds

    seq = tiny_phantom / "exploration_00"
    labels = read_labels(seq / "labels.csv")
    mask = cv2.imread(str(seq / "mask.png"), cv2.IMREAD_GRAYSCALE)
    nodes, _ = canonical_nodes(open_sequence(seq, frames="150:300"), mask, labels, 6)
    assert nodes.num_nodes >= 3 and int(nodes.image_frames.min()) >= 150
    s_mm = {int(r["frame"]): float(r["s_mm"]) for r in csv.DictReader((seq / "nuisances.csv").open())}
    centres = np.linspace(0, 380, 64)
    rng = np.random.default_rng(0)

    def oracle(sequence: str, frames: list[int]) -> np.ndarray:
        if sequence != str(seq):  # the reject images: like nothing in the colon
            return rng.normal(size=(len(frames), 64)) * 0.05
        d = np.exp(-(((centres[None] - np.array([s_mm[f] for f in frames])[:, None]) / 15) ** 2))
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def random(sequence: str, frames: list[int]) -> np.ndarray:
        d = rng.normal(size=(len(frames), 64))
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    th = paper_thresholds("gem")
    validate = localization_validator(nodes, seq, list(range(0, 150, 5)), labels, th, reject=tiny_phantom / "reject")
    good, bad = validate(oracle), validate(random)
    assert 0.0 <= bad < good <= 1.0 and good > 0.5 and good - bad > 0.25
    with pytest.raises(ColonMapperError, match="needs reject images"):
        localization_validator(nodes, seq, list(range(0, 150, 5)), labels, th)
    with pytest.raises(ColonMapperError, match="none of the validation queries has a region label"):
        localization_validator(nodes, seq, list(range(0, 150, 5)), {}, th, reject=tiny_phantom / "reject")
