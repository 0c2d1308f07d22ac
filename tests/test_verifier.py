"""The learned link verifier (linking/verifier.py): fitted on pairs, stored as JSON, read back the same, refused when
it is not one, its threshold the lowest reaching the precision asked, and link deciding by it."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from colonmapper.errors import ColonMapperError
from colonmapper.linking.link import link
from colonmapper.linking.verifier import (
    FEATURES,
    choose_threshold,
    fit_verifier,
    load_verifier,
    probability,
    save_verifier,
)


def _pairs(n: int = 400, seed: int = 0) -> tuple[list[dict], np.ndarray]:
    """Candidate pairs whose truth shows in their inlier counts and descriptor similarity, with noise."""
    rng = np.random.default_rng(seed)
    truth = rng.random(n) < 0.2
    pairs = []
    for t in truth:
        inl = int(rng.poisson(40 if t else 6))
        pairs.append({"descriptor": float(np.clip(rng.normal(0.7 if t else 0.4, 0.2), 0, 1)), "rank": int(rng.integers(1, 10)),
                      "verification": min(1.0, inl / 50), "inliers": inl, "inliers_best": inl + 5,
                      "matched_frames": [[0, 0, inl]] * int(t) * 3, "temporal": float(rng.random() < 0.3),
                      "mirror": float(rng.random()), "size_a": 30, "size_b": 50})  # fmt: skip
    return pairs, truth


def test_a_fitted_verifier_separates_links_and_survives_its_json(tmp_path):
    pairs, truth = _pairs()
    v = fit_verifier(pairs, truth)
    p = probability(v, pairs)
    assert p[truth].mean() > 0.8 and p[~truth].mean() < 0.2
    test_pairs, test_truth = _pairs(seed=1)  # pairs it was not fitted on
    pt = probability(v, test_pairs)
    assert np.mean((pt >= 0.5) == test_truth) > 0.9
    path = save_verifier(v, tmp_path / "v.json")
    back = load_verifier(path)
    np.testing.assert_array_equal(probability(back, test_pairs), pt)
    assert json.loads(path.read_text())["features"] == list(FEATURES)  # a JSON a person can read, no pickle


def test_an_unbalanced_fit_is_calibrated_to_the_share_of_links():
    rng = np.random.default_rng(2)  # links only partly told apart: the fit must hedge
    truth = rng.random(600) < 0.2
    pairs = [{"inliers": int(rng.poisson(12 if t else 8)), "descriptor": float(rng.random())} for t in truth]
    calibrated = probability(fit_verifier(pairs, truth), pairs)  # the default
    balanced = probability(fit_verifier(pairs, truth, balanced=True), pairs)
    # logistic regression's fitted probabilities average to the share of links it was fitted on; weighing both
    # kinds the same inflates them (what a threshold chosen on them must know)
    assert abs(calibrated.mean() - truth.mean()) < 0.01
    assert balanced.mean() > truth.mean() + 0.03
    assert fit_verifier(pairs, truth, c=0.1, balanced=False)["fitted_on"] | {"pairs": 0} == {
        "pairs": 0, "links": int(truth.sum()), "c": 0.1, "balanced": False, "without": []}  # fmt: skip


def test_a_feature_left_out_weighs_nothing_and_a_wrong_name_is_refused():
    pairs, truth = _pairs()
    v = fit_verifier(pairs, truth, without=("inliers", "sequence"))
    coef = dict(zip(v["features"], v["coef"]))
    assert coef["inliers"] == coef["sequence"] == 0.0 and coef["inliers_best"] != 0.0
    np.testing.assert_array_equal(probability(v, pairs), probability(v, [{**p, "inliers": 999} for p in pairs]))
    with pytest.raises(ColonMapperError, match="no feature 'sequnce' to leave out"):
        fit_verifier(pairs, truth, without=("sequnce",))


def test_the_threshold_is_the_lowest_reaching_the_precision():
    scores = np.array([0.9, 0.8, 0.7, 0.6, 0.5, 0.4])
    truth = np.array([1, 1, 0, 1, 0, 0], bool)
    assert choose_threshold(scores, truth, 0.95) == (0.8, pytest.approx(2 / 3))
    assert choose_threshold(scores, truth, 0.7) == (0.6, 1.0)
    thr, recall = choose_threshold(np.array([0.5, 0.5]), np.array([0, 1], bool), 0.95)  # ties kept together
    assert recall == 0.0 and thr > 0.5


@pytest.mark.parametrize(
    "edit, message",
    [
        ({"format": "other"}, "not a link verifier"),
        ({"version": 9}, "link verifier version 9"),
        ({"features": ["descriptor"]}, "are not this colonmapper's"),
        ({"coef": [1.0]}, "must each hold"),
        ({"threshold": 2.0}, "threshold must be a number in [0, 1]"),
        ({"threshold": "high"}, "threshold must be a number in [0, 1] (it is 'high')"),
        ({"intercept": None}, "intercept must be a finite number"),
        ("coef strings", "finite numbers"),
        ("coef nan", "finite numbers"),
        ("scale zero", "scale is 0"),
    ],
)
def test_a_broken_verifier_is_refused_in_one_line(tmp_path, edit, message):
    pairs, truth = _pairs()
    path = tmp_path / "v.json"
    v = fit_verifier(pairs, truth)
    if isinstance(edit, str):  # a list edited in place: strings, NaN, a zero
        key, how = edit.split()
        v[key] = [{"strings": "1.0", "nan": float("nan"), "zero": 0.0}[how]] + v[key][1:]
    else:
        v.update(edit)
    path.write_text(json.dumps(v))
    with pytest.raises(ColonMapperError, match=re.escape(message)):
        load_verifier(path)


def test_fitting_needs_both_kinds_of_pair():
    pairs, truth = _pairs()
    with pytest.raises(ColonMapperError, match="linked and unlinked"):
        fit_verifier(pairs, np.zeros(len(pairs), bool))


def test_link_decides_by_the_verifier_and_refuses_a_missing_one_before_work(chunked_covis, tmp_path):
    pairs, truth = _pairs()
    v = {**fit_verifier(pairs, truth), "threshold": 0.3}
    path = save_verifier(v, tmp_path / "v.json")
    out = tmp_path / "links"
    link([str(chunked_covis)], out, conf={"matcher": {"min_matches": 6}, "verifier": str(path)}, device="cpu")
    res = json.loads((out / "exploration_00" / "links.json").read_text())
    got = np.array([p["confidence"] for p in res["pairs"]])
    np.testing.assert_allclose(got, probability(v, res["pairs"]), rtol=1e-9)
    assert [p["linked"] for p in res["pairs"]] == list(got >= 0.3)
    with pytest.raises(ColonMapperError, match="link verifier not found"):
        link([str(chunked_covis)], tmp_path / "l2", conf={"verifier": str(tmp_path / "none.json")}, device="cpu")
    assert not (tmp_path / "l2").exists()


def test_sequence_run_counts_matches_ordered_in_both_clusters_either_way():
    from colonmapper.linking.verifier import sequence_run

    withdrawal = [(10, 90, 30), (12, 86, 25), (15, 80, 40), (18, 77, 20)]  # entry forward, withdrawal backward
    assert sequence_run(withdrawal) == 4
    assert sequence_run([(10, 20, 30), (12, 24, 25), (15, 29, 40)]) == 3  # a break between neighbouring views
    assert sequence_run([(10, 50, 30), (12, 20, 25), (15, 70, 40), (18, 30, 20)]) == 2  # scattered: chance
    assert sequence_run([(10, 50, 30), (10, 51, 30)]) == 1 and sequence_run([]) == 0  # one image twice is no run
