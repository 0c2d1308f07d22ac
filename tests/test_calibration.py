"""Thresholds fitted to a checkpoint: the fit itself, storage in the checkpoint, and the stages that use them."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from colonmapper.belief import calibrated_likelihood
from colonmapper.errors import ColonMapperError
from colonmapper.localization import BayesFilter
from colonmapper.models import DescriptorNet, load_descriptor, read_checkpoint, save_checkpoint
from colonmapper.thresholds import PAPER_THRESHOLDS, paper_thresholds, resolve_thresholds
from colonmapper.train.calibrate import (
    calibrate,
    isotonic_fit,
    pseudo_node_admissible,
    pseudo_node_matrix,
    pseudo_node_scores,
    thresholds_from_scores,
    youden_threshold,
)


def _synthetic(n=4000, mu_pos=0.72, mu_neg=0.48, sd=0.06, seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal(mu_pos, sd, n), rng.normal(mu_neg, sd, n), rng.normal(0.9, 0.02, n)


def test_calibration_recovers_the_threshold_built_into_a_synthetic_overlap():
    # equal spreads: the best separating score is midway, 0.60, where p(same | score) crosses 0.5
    pos, neg, consecutive = _synthetic()
    th = thresholds_from_scores(pos, neg, consecutive)
    assert th["si_threshold"] == pytest.approx(0.60, abs=0.01)
    assert th["score_threshold"] == th["si_threshold"]
    assert th["low_score"] == pytest.approx(0.48, abs=0.01)  # the median negative
    assert th["s_skip"] == pytest.approx(0.90, abs=0.005)  # the median consecutive similarity
    p = calibrated_likelihood(np.array([0.40, 0.60, 0.80]), th["likelihood"])
    assert p[0] < 0.05 and abs(p[1] - 0.5) < 0.15 and p[2] > 0.95
    assert th["stats"]["youden_j"] == pytest.approx(0.95, abs=0.02)  # 2 * Phi(0.12 / 0.06) - 1
    # a shifted negative distribution moves the threshold with it
    pos, neg, consecutive = _synthetic(mu_neg=0.32)
    assert thresholds_from_scores(pos, neg, consecutive)["si_threshold"] == pytest.approx(0.52, abs=0.01)


def test_youden_and_isotonic_by_hand():
    assert youden_threshold(np.array([0.8, 0.9]), np.array([0.1, 0.2])) == pytest.approx(0.5)
    kx, ky = isotonic_fit(np.array([0.1, 0.2, 0.3, 0.4]), np.array([0.0, 1.0, 0.0, 1.0]))
    assert np.all(np.diff(ky) >= 0)  # monotone
    assert np.interp(0.25, kx, ky) == pytest.approx(0.5)  # the violating pair pooled to its mean
    assert np.interp(0.1, kx, ky) == 0.0 and np.interp(0.4, kx, ky) == 1.0


def test_too_few_pairs_is_refused():
    with pytest.raises(ColonMapperError, match="at least 20 positive and negative node scores"):
        thresholds_from_scores(np.ones(5), np.zeros(100), np.ones(10))


def _node_scores(sim, positive, admissible, query_pos, node_size=2):
    seq_of = np.zeros(sim.shape[1], int)
    scores, pos = pseudo_node_matrix(sim, seq_of, positive, node_size, np.asarray(query_pos))
    return pseudo_node_scores(scores, pos, pseudo_node_admissible(admissible, seq_of, node_size))


def test_pseudo_node_scores_take_the_best_image():
    sim = np.array([[1.0, 0.9, 0.2, 0.3, 0.1, 0.4]])
    positive = np.array([[False, True, False, False, False, False]])
    admissible = np.array([[False, False, True, True, True, True]])
    pos, neg = _node_scores(sim, positive, admissible, [0])
    assert pos.tolist() == [] and neg.tolist() == [0.3, 0.4]  # the query's own node (0, 1) is skipped
    positive[0, 3] = True
    pos, neg = _node_scores(sim, positive, admissible, [0])
    assert pos.tolist() == [0.3] and neg.tolist() == [0.4]


def test_pseudo_node_scores_skip_the_own_node_of_a_query_after_unregistered_frames():
    # the only query is image 4 (images 0-3 precede it, as unregistered frames do): its own node is {4, 5}, whose
    # self-score 1.0 must not become a positive; node {0, 1} (that of image 0) is an ordinary negative
    sim = np.array([[0.2, 0.3, 0.9, 0.8, 1.0, 0.95]])
    positive = np.array([[False, False, True, False, False, True]])
    admissible = np.array([[True, True, False, False, False, False]])
    pos, neg = _node_scores(sim, positive, admissible, [4])
    assert pos.tolist() == [0.9] and neg.tolist() == [0.3]


def test_resolve_thresholds_choices():
    assert resolve_thresholds(None, "gem")["source"] == "paper"
    assert resolve_thresholds(None, "gem")["s_skip"] == PAPER_THRESHOLDS["gem"]["s_skip"]
    stored = {"source": "calibrated", "s_skip": 0.97, "score_threshold": 0.9, "low_score": 0.8, "si_threshold": 0.9}
    assert resolve_thresholds(stored, "gem")["s_skip"] == 0.97
    assert resolve_thresholds(stored, "gem", "paper")["s_skip"] == 0.92
    with pytest.raises(ColonMapperError, match="thresholds='mine'"):
        resolve_thresholds(stored, "gem", "mine")


def test_calibrated_likelihood_multiplies_probabilities():
    table = {"scores": [0.0, 0.5, 1.0], "p_same": [0.0, 0.5, 1.0], "floor": 0.01}
    nodes = [np.eye(4, dtype=np.float32)[i : i + 1] for i in range(4)]
    bf = BayesFilter(nodes, alpha=0.0, m=0, likelihood="calibrated", likelihood_table=table)
    r = bf.step_scores(np.array([0.9, 0.5, 0.0, 0.0]))
    assert r.posterior == pytest.approx(np.array([0.9, 0.5, 0.01, 0.01]) / 1.42)
    with pytest.raises(ColonMapperError, match="needs a calibrated checkpoint"):
        BayesFilter(nodes, likelihood="calibrated")
    with pytest.raises(ColonMapperError, match="likelihood='x'"):
        BayesFilter(nodes, likelihood="x")


@pytest.fixture(scope="module")
def calibrated(tiny_phantom, tmp_path_factory):
    from colonmapper.colmap_covis import groundtruth_covis, save_covis

    d = tmp_path_factory.mktemp("calib")
    e0 = tiny_phantom / "exploration_00"
    save_covis(d / "c0" / "covis.npz", groundtruth_covis(e0), str(e0), "groundtruth")
    torch.manual_seed(0)
    ck = save_checkpoint(
        DescriptorNet({"arch": "resnet18", "aggregation": "gem", "input_size": [64, 64], "pretrained": "none"}),
        d / "m.pt",
    )
    fp = load_descriptor(ck).fingerprint
    th = calibrate(ck, [d / "c0" / "covis.npz"], device="cpu")
    return d, ck, fp, th


def test_calibrate_stores_thresholds_in_the_checkpoint(calibrated):
    d, ck, fp, th = calibrated
    model = load_descriptor(ck)
    assert model.fingerprint == fp  # the weights and their fingerprint are untouched
    assert model.thresholds["source"] == "calibrated" and model.thresholds["s_skip"] == pytest.approx(th["s_skip"])
    prov = model.thresholds["provenance"]
    assert prov["fingerprint"] == fp and prov["covis"] == [str(d / "c0" / "covis.npz")]
    dist = model.thresholds["distributions"]
    assert sum(dist["positive"]) == th["stats"]["positives"] > 20 and sum(dist["negative"]) > 20
    assert (d / "calibration.png").stat().st_size > 10_000 and json.loads((d / "calibration.json").read_text())
    fit = model.thresholds["transition"]  # the tiny exploration's withdrawal revisits its entry
    assert fit["m"] in (1, 2, 3, 4, 5) and 0 < fit["alpha"] < 1 and fit["steps"] >= 5 and fit["node_frames"] == 12
    with pytest.raises(ColonMapperError, match="already calibrated"):
        calibrate(ck, [d / "c0" / "covis.npz"], device="cpu")


def test_calibration_caps_its_frames_over_all_sequences(calibrated, tmp_path):
    # its scores are a frames x frames matrix: 48 pretraining patients (76,800 frames) would need 24 GB
    d, ck, _, th = calibrated
    copy = tmp_path / "m.pt"
    shutil.copy(ck, copy)
    capped = calibrate(copy, [d / "c0" / "covis.npz"], conf={"max_total_frames": 120}, device="cpu", overwrite=True)
    assert capped["provenance"]["frames"] == 120 < th["provenance"]["frames"]


def test_calibration_fits_on_at_most_max_scores_node_scores(calibrated, tmp_path):
    # 25,600 frames give about 80 million negative node scores: all of them filled 24 GB
    d, ck, _, th = calibrated
    copy = tmp_path / "m.pt"
    shutil.copy(ck, copy)
    capped = calibrate(copy, [d / "c0" / "covis.npz"], conf={"max_scores": 50, "max_tau_queries": 10}, device="cpu",
                       overwrite=True)  # fmt: skip
    assert th["stats"]["negatives"] > 50 and capped["stats"]["negatives"] == 50
    assert capped["stats"]["positives"] == min(50, th["stats"]["positives"])
    assert capped["stats"]["tau_fit"]["queries"] <= 10 < th["stats"]["tau_fit"]["queries"]
    assert capped["provenance"]["frames"] == th["provenance"]["frames"]  # the same frames, fewer scores


def test_subsampled_scores_give_the_same_thresholds():
    from colonmapper.train.calibrate import subsample

    rng = np.random.default_rng(1)
    pos, neg = rng.normal(0.8, 0.05, 20_000), rng.normal(0.7, 0.05, 200_000)
    consecutive = rng.normal(0.95, 0.01, 1000)
    full = thresholds_from_scores(pos, neg, consecutive)
    sub = thresholds_from_scores(subsample(pos, 5000, rng), subsample(neg, 20_000, rng), consecutive)
    assert abs(sub["si_threshold"] - full["si_threshold"]) < 5e-3
    assert abs(sub["low_score"] - full["low_score"]) < 2e-3
    x = np.linspace(0.6, 0.9, 31)
    assert np.abs(np.interp(x, sub["likelihood"]["scores"], sub["likelihood"]["p_same"])
                  - np.interp(x, full["likelihood"]["scores"], full["likelihood"]["p_same"])).max() < 0.05  # fmt: skip
    small = np.arange(10.0)
    assert subsample(small, 10, rng) is small and np.all(np.diff(subsample(small, 4, rng)) > 0)


def test_converted_paper_checkpoint_carries_the_papers_thresholds(tmp_path):
    from colonmapper.models.checkpoint import convert_legacy

    torch.manual_seed(0)
    net = DescriptorNet(
        {"arch": "resnet18", "aggregation": "netvlad", "num_clusters": 8, "input_size": [64, 64], "pretrained": "none"}
    )
    state = {
        k: v
        for k, v in net.state_dict().items()
        if k.startswith(("backbone.", "aggregation.centroids", "aggregation.conv.weight"))
    }
    torch.save({"model_state_dict": state}, tmp_path / "best_model.pth")
    out = convert_legacy(tmp_path / "best_model.pth", tmp_path / "m.pt", arch="resnet18", input_size=(64, 64))
    th = read_checkpoint(out)["thresholds"]
    assert th == {**paper_thresholds("netvlad")}
    with pytest.raises(ColonMapperError, match="carries the paper's thresholds"):
        calibrate(out, [], device="cpu")


def test_map_and_localize_say_which_thresholds_they_use(calibrated, tiny_phantom, tmp_path, run_cli):
    d, ck, _, th = calibrated

    def cli(*args):
        r = run_cli(*args)
        assert r.returncode == 0, r.stderr[-2000:]
        return r.stdout

    seq = tiny_phantom / "exploration_00"
    out = cli(
        "map",
        f"checkpoint={ck}",
        f"sequence={seq}",
        "frames=150:300",
        "mapping.min_matches=5",
        f"out={tmp_path / 'map'}",
    )
    assert "thresholds: calibrated (s_skip " in out
    stats = json.loads((tmp_path / "map" / "map_stats.json").read_text())
    assert stats["thresholds"] == "calibrated" and stats["s_skip"] == pytest.approx(th["s_skip"])
    out = cli(
        "map",
        f"checkpoint={ck}",
        f"sequence={seq}",
        "frames=150:300",
        "mapping.min_matches=5",
        "thresholds=paper",
        f"out={tmp_path / 'map_paper'}",
    )
    assert "thresholds: paper (s_skip 0.920" in out
    out = cli(
        "localize",
        f"checkpoint={ck}",
        f"map={tmp_path / 'map' / 'map.npz'}",
        f"sequence={tiny_phantom / 'exploration_01'}",
        "frames=150:300:5",
        "filter.likelihood=calibrated",
        f"out={tmp_path / 'loc'}",
    )
    assert "thresholds: calibrated" in out
    summary = json.loads((tmp_path / "loc" / "summary.json").read_text())
    assert summary["thresholds"]["source"] == "calibrated" and summary["rules"]["likelihood"] == "calibrated"
    assert summary["rules"]["si_threshold"] == pytest.approx(th["si_threshold"])


def test_fit_tau_recovers_the_temperature_that_generated_the_true_nodes():
    from colonmapper.train.calibrate import fit_tau

    rng = np.random.default_rng(0)
    scores = rng.uniform(0.9, 1.0, size=(2000, 40))
    p = np.exp(scores / 0.01)
    p /= p.sum(1, keepdims=True)
    true = np.array([rng.choice(40, p=row) for row in p])
    positive = np.zeros_like(scores, bool)
    positive[np.arange(len(true)), true] = True
    fit = fit_tau(scores, positive)
    assert 0.008 < fit["tau"] < 0.0125 and fit["queries"] == 2000


def test_pseudo_node_matrix_masks_the_querys_own_node_and_ors_positives():
    from colonmapper.train.calibrate import fit_rank_table

    sim = np.array([[0.9, 0.8, 0.7, 0.6], [0.1, 0.2, 0.3, 0.4]])
    positive = np.array([[False, False, True, False], [True, False, False, False]])
    scores, pos = pseudo_node_matrix(sim, np.zeros(4, int), positive, 2, np.array([0, 3]))
    assert scores.tolist() == [[-np.inf, 0.7], [0.2, -np.inf]]  # nodes {0,1}, {2,3}; each query's own node masked
    assert pos.tolist() == [[False, True], [True, False]]
    table = fit_rank_table(scores, pos, ranks=2)
    assert table == [1.0, 0.0]  # the best-scoring node holds the positive in both queries


def _walk(rng, n_nodes=40, steps=150, move=1, jump=0.05, sharp=0.03):
    """A query walk whose true node moves by up to ``move`` per step (a jump anywhere with prob ``jump``); the true
    node's score stands ``sharp`` above noisy others."""
    node, scores, truth = n_nodes // 2, [], []
    for _ in range(steps):
        node = (
            int(rng.integers(n_nodes))
            if rng.random() < jump
            else int(np.clip(node + rng.integers(-move, move + 1), 0, n_nodes - 1))
        )
        s = rng.normal(0.9, 0.01, n_nodes)
        s[node] += sharp
        t = np.zeros(n_nodes, bool)
        t[node] = True
        scores.append(s), truth.append(t)
    return np.array(scores), np.array(truth)


def test_fit_transition_follows_how_far_the_true_node_moves():
    from colonmapper.train.calibrate import fit_rank_table, fit_transition

    rng = np.random.default_rng(0)
    slow = [_walk(rng, move=1) for _ in range(4)]
    fast = [_walk(rng, move=4) for _ in range(4)]
    fits = {}
    for name, walks in (("slow", slow), ("fast", fast)):
        table = fit_rank_table(np.concatenate([s for s, _ in walks]), np.concatenate([t for _, t in walks]))
        fits[name] = fit_transition(walks, table)
    assert fits["slow"]["m"] <= 2 < 4 <= fits["fast"]["m"]
    assert fits["slow"]["steps"] == 600 and len(fits["slow"]["grid"]) == 25
    best = max(g["mean_log_posterior"] for g in fits["slow"]["grid"])
    assert fits["slow"]["mean_log_posterior"] == best


def test_fit_transition_refuses_walks_without_revisits():
    from colonmapper.train.calibrate import fit_transition

    with pytest.raises(ColonMapperError, match="revisits"):
        fit_transition([(np.zeros((10, 5)), np.zeros((10, 5), bool))], [0.5, 0.1])


def test_revisit_walks_mask_the_querys_own_passage():
    from colonmapper.train.calibrate import revisit_walks

    n = 30
    sim = np.tile(np.linspace(0, 1, n), (n, 1))
    positive = np.eye(n, dtype=bool)
    positive[0, 29] = True  # image 0 revisits the place of image 29
    ((scores, truth),) = revisit_walks(sim, np.zeros(n, int), positive, np.arange(n), 5, 10, 4)
    assert scores.shape == (3, 6)  # queries 0, 10, 20; nodes of 5 images
    masked = np.isneginf(scores)  # nodes with an image within 4 of the query's
    assert masked.tolist() == [
        [i == 0 for i in range(6)],
        [i in (1, 2) for i in range(6)],
        [i in (3, 4) for i in range(6)],
    ]
    assert truth[0].tolist() == [False] * 5 + [True] and not truth[1:].any()  # own passage is never true


def test_fitted_transition_reaches_the_filter_and_is_refused_without_a_fit():
    from colonmapper.thresholds import filter_params

    th = {**paper_thresholds("gem"), "transition": {"m": 4, "alpha": 0.1}}
    p = filter_params(th, {"transition": "fitted", "m": 2, "alpha": 0.05})
    assert (p["m"], p["alpha"], p["transition"]) == (4, 0.1, "fixed")  # resolved: the filter takes numbers
    assert filter_params(th, {"transition": "fixed", "m": 2})["m"] == 2
    with pytest.raises(ColonMapperError, match="transition=fitted needs"):
        filter_params(paper_thresholds("gem"), {"transition": "fitted"})
    with pytest.raises(ColonMapperError, match="transition='fitted'"):  # unresolved, the filter refuses it
        BayesFilter([np.eye(4, dtype=np.float32)], transition="fitted")
