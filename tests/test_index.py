"""The database index (colonmapper.index): exact top-k equals a brute-force sort, faiss's indexes agree with it,
``auto`` switches at the crossover, bad options are one line, and node scores from retrieved images keep the
nodes the likelihood uses."""

from __future__ import annotations

import numpy as np
import pytest

from colonmapper.errors import ColonMapperError
from colonmapper.index import build_index, index_conf, ivf_lists, resolve_kind
from colonmapper.localization.bayes import node_scores, retrieved_node_scores


def _unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    centers = _unit(rng.standard_normal((50, 64)))
    db = _unit(np.repeat(centers, 60, 0) + 0.3 * rng.standard_normal((3000, 64)))  # places seen many times
    queries = _unit(db[rng.choice(len(db), 200, replace=False)] + 0.1 * rng.standard_normal((200, 64)))
    return db, queries


def test_exact_top_k_is_the_sorted_similarity(data):
    db, q = data
    scores, ids = build_index(db, {"kind": "exact"}).search(q, 10)
    sim = q @ db.T
    want = np.argsort(-sim, axis=1, kind="stable")[:, :10]
    np.testing.assert_allclose(scores, np.take_along_axis(sim, want, 1), rtol=1e-6)
    np.testing.assert_array_equal(scores, np.sort(scores, axis=1)[:, ::-1])  # best first
    assert (np.take_along_axis(sim, ids, 1) >= np.take_along_axis(sim, want, 1)[:, -1:] - 1e-6).all()
    small_scores, small_ids = build_index(db[:5], {"kind": "exact"}).search(q[:3], 8)  # k past the database
    assert (small_ids[:, 5:] == -1).all() and np.isneginf(small_scores[:, 5:]).all()
    assert sorted(small_ids[0, :5]) == list(range(5))


@pytest.mark.parametrize("kind, conf, agree", [("flat", {}, 1.0), ("ivf", {"ivf": {"nprobe": 8}}, 0.95),
                                               ("hnsw", {}, 0.95)])  # fmt: skip
def test_faiss_indexes_agree_with_exact_search(data, kind, conf, agree):
    db, q = data
    _, exact = build_index(db, {"kind": "exact"}).search(q, 5)
    index = build_index(db, {"kind": kind, **conf})
    assert index.kind == kind and index.size == len(db) and index.memory_bytes() >= db.nbytes
    scores, ids = index.search(q, 5)
    assert np.mean(ids[:, 0] == exact[:, 0]) >= agree
    np.testing.assert_allclose(scores[:, 0], np.sum(q * db[ids[:, 0]], 1), atol=1e-5)  # inner products


def test_ivf_with_every_list_probed_is_exact(data):
    db, q = data
    _, exact = build_index(db, {"kind": "exact"}).search(q, 5)
    _, ids = build_index(db, {"kind": "ivf", "ivf": {"nlist": 16, "nprobe": 16}}).search(q, 5)
    np.testing.assert_array_equal(ids, exact)


def test_auto_is_exact_below_the_crossover_and_ivf_from_it(data):
    db, _ = data
    assert resolve_kind(len(db), index_conf({"crossover": len(db) + 1})) == "exact"
    assert resolve_kind(len(db), index_conf({"crossover": len(db)})) == "ivf"
    assert build_index(db, {"crossover": 1000}).kind == "ivf"
    assert ivf_lists(1_000_000, "auto") == 1024 and ivf_lists(100, "auto") == 2 and ivf_lists(50, 64) == 50


@pytest.mark.parametrize(
    "conf, message",
    [
        ({"kind": "annoy"}, "index.kind='annoy': expected one of auto, exact, flat, ivf, hnsw"),
        ({"ivf": {"nprobe": 0}}, "index.ivf.nprobe=0: expected a positive integer"),
        ({"hnsw": {"m": -1}}, "index.hnsw.m=-1: expected a positive integer"),
        ({"k": 0}, "index.k=0: expected a positive integer"),
        ({"gpu": "maybe"}, "index.gpu='maybe': expected auto, true or false"),
    ],
)
def test_bad_index_options_are_one_line(conf, message):
    with pytest.raises(ColonMapperError) as e:
        index_conf(conf)
    assert str(e.value) == message


def test_a_required_gpu_that_is_not_there_is_refused_with_the_options():
    """index.gpu=true without a GPU faiss: refused when the options are checked (before localize describes a frame)."""
    import faiss

    if hasattr(faiss, "StandardGpuResources") and faiss.get_num_gpus() > 0:
        pytest.skip("faiss has a GPU here")
    with pytest.raises(ColonMapperError, match="index.gpu=true: faiss has no GPU here"):
        index_conf({"gpu": True})
    assert index_conf({"gpu": "auto"})["gpu"] == "auto"


def test_retrieved_node_scores_keep_the_best_nodes():
    rng = np.random.default_rng(1)
    sizes = rng.integers(3, 11, 40)
    ptr = np.concatenate([[0], np.cumsum(sizes)])
    images = _unit(rng.standard_normal((ptr[-1], 32)))
    q = _unit(images[rng.choice(len(images), 30)] + 0.2 * rng.standard_normal((30, 32)))
    full = node_scores(q, images, ptr)
    index = build_index(images, {"kind": "exact"})
    np.testing.assert_allclose(retrieved_node_scores(*index.search(q, len(images)), ptr), full, rtol=1e-6)
    part = retrieved_node_scores(*index.search(q, 70), ptr)  # 70 >= 7 x the largest node (10 images)
    for row_full, row_part in zip(full, part):
        top = np.argsort(-row_full)[:7]
        np.testing.assert_allclose(row_part[top], row_full[top], rtol=1e-6)  # the likelihood's 7 nodes, exact
        assert (row_part >= row_full - 1e-6).all()  # a node not retrieved gets a bound, never less than its score


def test_a_faiss_k_below_seven_times_the_largest_node_is_said(caplog):
    """index.k=1 on nodes of up to 10 images: the likelihood's top 7 nodes may then differ from exact search's."""
    from types import SimpleNamespace

    from colonmapper.localization.run import map_node_scores

    rng = np.random.default_rng(0)
    images = _unit(rng.standard_normal((60, 16)))
    topomap = SimpleNamespace(image_desc=images, node_ptr=np.arange(0, 61, 10), num_nodes=6)
    with caplog.at_level("WARNING"):
        map_node_scores(topomap, images[:3], {"kind": "flat", "k": 1})
    assert "index.k=1 is below 7 x the largest node's 10 images" in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING"):
        map_node_scores(topomap, images[:3], {"kind": "flat", "k": 60})
    assert "index.k" not in caplog.text
