"""colonmapper link: automatic cluster links, their parts, the files training reads, and their evaluation."""

from __future__ import annotations

import json

import numpy as np
import pytest

from colonmapper.cli import main
from colonmapper.colmap_covis import read_cluster_links
from colonmapper.colmap_covis.covisibility import cluster_links_from_groundtruth, load_covis
from colonmapper.linking.link import (
    aggregate_similarity,
    alignment_prior,
    anchor_frames,
    confidence,
    default_conf,
    densify_matches,
    link,
    link_curve,
    mirror_prior,
    phase_map,
    temporal_prior,
    verified_positives,
    verify_pairs,
)
from colonmapper.mining import build_index


def test_priors_and_aggregation_are_what_they_say():
    a, b = np.arange(0, 20), np.arange(25, 45)
    assert temporal_prior(a, b, 10) == 1.0 and temporal_prior(a, b, 4) == 0.0 and temporal_prior(b, a, 10) == 1.0
    assert temporal_prior(np.r_[0:5, 90:99], np.arange(40, 60), 10) == 0.0  # a cluster spanning it is not near
    # graded: sure within `full` frames (6 apart here), falling linearly to 0 at `gap`
    assert temporal_prior(a, b, 10, 6) == 1.0 and temporal_prior(a, b, 10, 3) == pytest.approx(4 / 7)
    assert temporal_prior(a, b, 6, 3) == 0.0 and temporal_prior(b, a, 10, 3) == pytest.approx(4 / 7)
    # turn at 150 of 0..299: 10% into the entry (frames 120-140, centre 130 -> 0.13) mirrors 10% of the withdrawal
    entry, mirrored, elsewhere = np.arange(120, 141), np.arange(160, 181), np.arange(250, 271)
    assert mirror_prior(entry, mirrored, 150, 0, 299, 0.12) > 0.95
    assert mirror_prior(entry, elsewhere, 150, 0, 299, 0.12) < 0.01
    assert mirror_prior(entry, entry + 1, 150, 0, 299, 0.12) == 0.0  # both before the turn
    assert mirror_prior(np.r_[entry, 290, 291], elsewhere, 150, 0, 299, 0.12) < 0.01  # runs scored apart
    d = np.eye(4, dtype=np.float32)
    s, best = aggregate_similarity(d[:2], d[1:3], top=1)
    assert s == pytest.approx(1.0) and best == (1, 0)
    assert aggregate_similarity(d[:2], d[1:3], top=4)[0] == pytest.approx(0.5)  # one shared image of two
    assert confidence({"descriptor": 1.0, "verification": 0.0, "temporal": None, "mirror": None},
                      {"descriptor": 1, "verification": 1, "temporal": 1, "mirror": 1}) == 0.5  # fmt: skip
    pr = link_curve(np.array([0.9, 0.8, 0.1]), np.array([True, False, True]))
    assert pr["precision"] == [1.0, 0.5, 2 / 3] and pr["recall"] == [0.5, 0.5, 1.0]
    assert pr["ap"] == pytest.approx((1.0 + 2 / 3) / 2)


def test_alignment_places_the_entry_where_the_anchors_say():
    # turn at 150 of 0..299; without anchors the map is the linear mirror through the turn and the ends
    linear = phase_map([], 150, 0, 299)
    assert linear(150) == pytest.approx(150) and linear(0) == pytest.approx(299)
    assert linear(75) == pytest.approx(224.5)
    # the withdrawal paused: the place of entry frame 100 is met at 260, not 200; two matched frames pin it
    anchored = phase_map([(100, 260), (101, 259)], 150, 0, 299)
    assert anchored(100) == pytest.approx(260, abs=1.5) and anchored(125) == pytest.approx(205, abs=2)
    # a wrong anchor bends the map but never folds it: it stays decreasing
    bent = phase_map([(100, 260), (101, 259), (120, 290)], 150, 0, 299)
    assert np.all(np.diff(bent(np.arange(0, 151))) <= 1e-9)
    entry, met = np.arange(95, 106), np.arange(255, 266)
    assert alignment_prior(entry, met, anchored, 150, 299, 0.035) == pytest.approx(1.0)
    assert alignment_prior(entry, met, linear, 150, 299, 0.035) < 0.01  # the mirror alone puts them 50 frames apart
    assert alignment_prior(met, entry, anchored, 150, 299, 0.035) == pytest.approx(1.0)  # either order
    assert alignment_prior(entry, entry + 20, anchored, 150, 299, 0.035) == 0.0  # both before the turn
    # anchors: the matched frames across the turn of the pairs the first pass is sure of
    pairs = [{"matched_frames": [[100, 260, 30], [20, 40, 25]]}, {"matched_frames": [[110, 250, 40]]}]
    assert anchor_frames(pairs, [0.9, 0.3], 150, 0.65) == [(100, 260)]


def test_verification_needs_more_than_one_lucky_image_pair():
    samples = {0: np.arange(0, 4), 1: np.arange(10, 14), 2: np.arange(20, 24)}
    images = {c: [np.full((2, 2), f, np.uint8) for f in fs] for c, fs in samples.items()}
    inliers = {(1, 12): 60, (2, 21): 20, (3, 22): 20, (11, 20): 15, (12, 21): 15}  # every other image pair: 0
    calls = []

    def matcher(x, y):
        calls.append((int(x[0, 0]), int(y[0, 0])))
        return inliers.get(calls[-1], 0)

    pairs = [{"cluster_a": a, "cluster_b": b, "similarity": s} for a, b, s in [(0, 1, 0.9), (0, 2, 0.8), (1, 2, 0.5)]]
    conf = {**default_conf, "candidates": 1, "verify_rank": 2, "verify_floor": 10, "matcher": {"min_matches": 10}}
    verify_pairs(pairs, samples, images, matcher, conf)
    lucky, agreed, unchosen = pairs
    assert lucky["inliers_best"] == 60 and lucky["inliers"] == 0 and lucky["verification"] == 0.0
    assert agreed["inliers"] == 20 and agreed["verification"] == 1.0 and agreed["verified_frames"] == [2, 21]
    # (1, 2) is no cluster's best candidate: never matched, no evidence
    assert "inliers" not in unchosen and unchosen["verification"] == 0.0 and len(calls) == 2 * 16
    verify_pairs(pairs, samples, images, matcher, {**conf, "candidates": 2})
    assert pairs[2]["inliers"] == 15 and pairs[2]["verification"] == 0.5  # halfway from the floor to 2 x min_matches
    # each image's best partner above the floor, from both sides
    assert [tuple(m) for m in lucky["matched_frames"]] == [(1, 12, 60)]
    assert [tuple(m) for m in agreed["matched_frames"]] == [(2, 21, 20), (3, 22, 20)]
    for p, linked in zip(pairs, (True, True, False)):
        p["linked"] = linked
    # only linked pairs give positives, both ways, above min_inliers; a frame keeps its strongest partner
    assert verified_positives(pairs, 20) == [(1, 12), (2, 21), (3, 22), (12, 1), (21, 2), (22, 3)]
    assert verified_positives(pairs, 21) == [(1, 12), (12, 1)]
    assert verified_positives(pairs, 0) == []
    pairs[2]["linked"] = True  # (11, 20) and (12, 21) at 15: frame 12 keeps 1 (60 inliers), 21 keeps 2 (20)
    assert dict(verified_positives(pairs, 15))[12] == 1 and dict(verified_positives(pairs, 15))[21] == 2
    assert dict(verified_positives(pairs, 15))[11] == 20


def test_matches_around_verified_pairs_add_positives():
    class Frames:  # what densify reads: one image per frame id
        def read(self, f):
            return np.full((2, 2), f, np.int64)

    def matcher(x, y):  # frames 5 + k and 25 + k see the same tissue; 9 never matches
        a, b = int(x[0, 0]), int(y[0, 0])
        return 20 if b - a == 20 and a != 9 else 3

    clusters = {0: np.arange(0, 10), 1: np.arange(20, 30), 2: np.arange(40, 50)}
    pairs = [
        {"cluster_a": 0, "cluster_b": 1, "linked": True, "matched_frames": [(5, 25, 30), (0, 20, 12)]},
        {"cluster_a": 0, "cluster_b": 2, "linked": False, "matched_frames": [(5, 45, 40)]},  # no link: untouched
    ]
    densify_matches(pairs, clusters, Frames(), matcher, radius=4, min_inliers=15)
    got = [tuple(m) for m in pairs[0]["matched_frames"]]
    # the weak anchor (12 < 15) is kept but not grown; around (5, 25) every true neighbour pair, never 9
    assert got == [(0, 20, 12), (1, 21, 20), (2, 22, 20), (3, 23, 20), (4, 24, 20), (5, 25, 30), (6, 26, 20),
                   (7, 27, 20), (8, 28, 20)]  # fmt: skip
    assert pairs[1]["matched_frames"] == [(5, 45, 40)]
    assert verified_positives(pairs, 15)[:2] == [(1, 21), (2, 22)] and len(verified_positives(pairs, 15)) == 16


def test_verification_detects_each_image_once():
    from colonmapper.mapping.matchers import SiftMatcher

    rng = np.random.default_rng(0)
    samples = {0: np.arange(6), 1: np.arange(10, 16), 2: np.arange(20, 26)}
    images = {c: rng.integers(0, 255, (6, 64, 64, 3), dtype=np.uint8) for c in samples}  # stacked, as link reads
    matcher = SiftMatcher()
    detect, detections = matcher.sift.detectAndCompute, []

    class CountingSift:
        def detectAndCompute(self, img, mask):
            detections.append(1)
            return detect(img, mask)

    matcher.sift = CountingSift()
    pairs = [{"cluster_a": a, "cluster_b": b, "similarity": 1.0} for a, b in [(0, 1), (0, 2), (1, 2)]]
    verify_pairs(pairs, samples, images, matcher, {**default_conf, "candidates": 2})
    assert all("inliers" in p for p in pairs) and len(detections) == 18  # 3 x 36 matches, 18 images


@pytest.fixture(scope="module")
def verified(tiny_phantom, tmp_path_factory):
    """One verified linking of the chunked exploration, as the CLI runs it (into the covis folder, with the
    verified positives): what two tests read, verified once (the SIFT grid is most of link's time)."""
    import contextlib
    import io

    from conftest import make_chunked_covis

    d = tmp_path_factory.mktemp("verified")
    covis = make_chunked_covis(tiny_phantom, d)
    args = ["link", f"covis=[{covis}]", f"out={d / 'l'}", "into_covis=true", "link.positive_inliers=8",
            "link.matcher.min_matches=6"]  # fmt: skip
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        assert main(args) == 0
    return {"covis": covis, "out": d / "l", "args": args, "stdout": stdout.getvalue()}


def test_link_writes_what_training_reads_and_is_evaluated(verified):
    out, chunked_covis = verified["out"], verified["covis"]
    s = json.loads((out / "summary.json").read_text())
    csv = out / "exploration_00" / "cluster_links.csv"
    assert csv.read_text().startswith("cluster_a,cluster_b,confidence\n")
    res = json.loads((out / "exploration_00" / "links.json").read_text())
    assert len(res["pairs"]) == 15 * 14 // 2 and res["turn"] == pytest.approx(149.5, abs=15)  # the labelled cecum
    linked = {(p["cluster_a"], p["cluster_b"]) for p in res["pairs"] if p["linked"]}
    assert set(read_cluster_links(csv)) == linked and linked
    truth = set(cluster_links_from_groundtruth(load_covis(chunked_covis), load_covis(chunked_covis)["sequence"]))
    assert {(p["cluster_a"], p["cluster_b"]) for p in res["pairs"] if p["truth"]} == truth
    for p in res["pairs"]:  # every part in [0, 1]; neighbours in time carry the temporal prior
        assert all(0.0 <= p[k] <= 1.0 for k in ("descriptor", "verification", "temporal", "mirror"))
        assert p["temporal"] == (1.0 if p["cluster_b"] == p["cluster_a"] + 1 else 0.0)
    ev = s["evaluation"]
    kept = [p for p in res["pairs"] if p["linked"]]
    assert ev["links"] == len(kept) and ev["true_links"] == len(truth)
    assert ev["precision"] == pytest.approx(sum(p["truth"] for p in kept) / len(kept))
    assert ev["ap"] > len(truth) / len(res["pairs"])  # better than chance
    assert (out / "pr.png").stat().st_size > 1000


def test_each_part_can_be_switched_off(chunked_covis, tmp_path):
    conf = {"verify": False, "temporal_prior": False, "mirror_prior": False, "alignment": False}
    link([str(chunked_covis)], tmp_path / "d", checkpoint=None, conf=conf, device="cpu")
    res = json.loads((tmp_path / "d" / "exploration_00" / "links.json").read_text())
    assert all(p["confidence"] == pytest.approx(p["descriptor"]) for p in res["pairs"])
    assert all(p["temporal"] is None and p["mirror"] is None and "inliers" not in p for p in res["pairs"])
    assert all(p["alignment"] is None for p in res["pairs"])
    # alignment on, with weight: a part in [0, 1] of every pair, and it moves the confidence
    conf = {**conf, "alignment": True, "weights": {**default_conf["weights"], "alignment": 1.0}}
    link([str(chunked_covis)], tmp_path / "e", checkpoint=None, conf=conf, device="cpu")
    aligned = json.loads((tmp_path / "e" / "exploration_00" / "links.json").read_text())["pairs"]
    assert all(0.0 <= p["alignment"] <= 1.0 for p in aligned) and any(p["alignment"] > 0.5 for p in aligned)
    assert all(q["confidence"] == pytest.approx((q["descriptor"] + q["alignment"]) / 2) for q in aligned)


def test_link_cli_never_overwrites_a_persons_links(chunked_covis, tmp_path, capsys):
    mine = chunked_covis.parent / "cluster_links.csv"
    mine.write_text("cluster_a,cluster_b\n0,7\n")
    args = ["link", f"covis=[{chunked_covis}]", f"out={tmp_path / 'l'}", "into_covis=true", "link.verify=false"]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(mine) in err[0] and mine.read_text() == "cluster_a,cluster_b\n0,7\n"
    assert not (tmp_path / "l").exists()
    assert main(args + ["overwrite=true"]) == 0
    assert read_cluster_links(mine) == read_cluster_links(tmp_path / "l" / "exploration_00" / "cluster_links.csv")
    assert "precision" in capsys.readouterr().out
    assert main(args[:-2] + ["link.verify=false"]) == 2  # the finished output is not redone silently
    assert "exists" in capsys.readouterr().err


def test_with_a_checkpoint_the_exploration_becomes_a_map_localize_and_view_use(chunked_covis, tiny_phantom, tmp_path):
    import torch

    from colonmapper.mapping import load_map
    from colonmapper.models import DescriptorNet, save_checkpoint

    torch.manual_seed(0)
    net = DescriptorNet({"arch": "resnet18", "aggregation": "gem", "input_size": [64, 64], "pretrained": "none"})
    ck = save_checkpoint(net, tmp_path / "m.pt")
    out = tmp_path / "l"
    # a strict threshold: chained links of neighbouring chunks would merge the whole exploration into one node
    args = ["link", f"covis=[{chunked_covis}]", f"checkpoint={ck}", f"out={out}", "device=cpu", "link.threshold=0.8"]
    assert main(args) == 0
    res = json.loads((out / "exploration_00" / "links.json").read_text())
    topo = load_map(out / "exploration_00" / "map.npz", load_map(out / "exploration_00" / "map.npz").fingerprint)
    linked = [(p["cluster_a"], p["cluster_b"]) for p in res["pairs"] if p["linked"]]
    from colonmapper.colmap_covis import linked_clusters

    groups = {frozenset(v) for v in linked_clusters(linked).values()}
    singles = 15 - sum(len(g) for g in groups)
    assert 1 < topo.num_nodes == len(groups) + singles == res["map_nodes"]
    per_cluster = min(20, default_conf["images_per_cluster"])  # clusters of 20 frames
    assert len(topo.image_frames) == 15 * per_cluster and np.all(np.diff(topo.node_ptr) >= per_cluster)
    first = [int(topo.node_frames(i).min()) for i in range(topo.num_nodes)]
    assert first == sorted(first)  # nodes in order of first appearance
    assert len(topo.edges) and all(a < b for a, b in topo.edges)
    assert (out / "exploration_00" / "graph.png").stat().st_size > 1000
    e1 = tiny_phantom / "exploration_01"
    args = ["localize", f"checkpoint={ck}", f"map={out}/exploration_00/map.npz", f"sequence={e1}",
            "frames=150:300:10", f"out={tmp_path}/loc", "device=cpu"]  # fmt: skip
    assert main(args) == 0 and main(["view", f"dir={tmp_path}/loc"]) == 0
    assert (tmp_path / "loc" / "viewer.html").is_file()


def test_link_writes_verified_positives_training_takes(verified, tmp_path, capsys):
    chunked_covis, args, out = verified["covis"], verified["args"], verified["stdout"]
    res = json.loads((verified["out"] / "exploration_00" / "links.json").read_text())
    beside = chunked_covis.parent / "positives.csv"
    written = (verified["out"] / "exploration_00" / "positives.csv").read_text()
    assert beside.read_text() == written and written.startswith("query_frame,positive_frame\n")
    rows = [tuple(map(int, line.split(","))) for line in written.splitlines()[1:]]
    assert rows == [tuple(p) for p in res["positives"]] and rows, "chunks of one colon: some pairs verify"
    cluster = load_covis(chunked_covis)["cluster"]
    linked = {(p["cluster_a"], p["cluster_b"]) for p in res["pairs"] if p["linked"]}
    assert all(tuple(sorted((int(cluster[q]), int(cluster[p])))) in linked for q, p in rows)  # linked clusters only
    assert f"{len(rows)} matcher-verified positive frame pairs" in out and "true by ground truth" in out
    assert 0.0 <= res["positives_precision"] <= 1.0
    index = build_index([chunked_covis])  # training reads them: each query's single labelled positive
    assert len(index.manual) == len(rows)
    # a second run never overwrites them: the file may be a person's
    assert main(args[:2] + [f"out={tmp_path / 'm'}"] + args[3:]) == 2
    assert beside.read_text() == written
    assert main(["link", f"covis=[{chunked_covis}]", f"out={tmp_path / 'n'}", "link.positive_inliers=-1"]) == 2
