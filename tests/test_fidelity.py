"""The paper's rules by default, the authors' public code as a preset, and imports of the authors' files."""

from __future__ import annotations

import pickle
import re
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_module

from colonmapper.errors import ColonMapperError
from colonmapper.evaluation.localization_pr import pr_curve_public_grid
from colonmapper.localization import decide, initial_belief, single_image_rejected
from colonmapper.localization.run import localize_descriptors


def test_decisions_at_the_map_ends():
    post = np.array([0.5, 0.2, 0.1, 0.1, 0.05, 0.05, 0.0, 0.0])
    from colonmapper.localization import window_sum

    p_sum = window_sum(post, 3)  # [0.9, 0.95, 1.0, 1.0, 0.5, 0.3, 0.2, 0.1]
    assert decide(post, p_sum, 3, "p_sum") == (2, pytest.approx(1.0))  # first maximum of the summed probability
    assert decide(post, p_sum, 3, "posterior") == (0, pytest.approx(0.9))  # the mode, scored by its window
    assert decide(post, p_sum, 3, "window_mode") == (0, pytest.approx(1.0))  # mode inside the winning window
    with pytest.raises(ColonMapperError, match="decision='mode'"):
        decide(post, p_sum, 3, "mode")


def test_initial_belief_as_the_authors_scripts():
    p = initial_belief(5, "node:-1")
    assert np.allclose(p, np.array([0.2, 0.2, 0.2, 0.2, 0.9]) / 1.7)
    assert np.allclose(initial_belief(4, "uniform"), 0.25)
    for bad in ("node:x", "node:7", "first"):
        with pytest.raises(ColonMapperError, match="initial="):
            initial_belief(5, bad)


def test_single_image_reject_rules():
    scores = np.array([0.9, 0.5, 0.4, 0.3])
    reject = np.array([0.95, 0.2, 0.1])
    assert single_image_rejected(scores, reject, "max")  # the highest score is a reject image's
    assert not single_image_rejected(scores, reject, "top3")  # top-3 means: 0.6 vs 0.42
    with pytest.raises(ColonMapperError, match="si_reject='mean'"):
        single_image_rejected(scores, reject, "mean")


def _authors_trace(
    node_desc,
    queries,
    reject,
    initial_node=None,
    alpha_near=0.95,
    radius=2,
    top_k=7,
    threshold=0.5,
    low=0.3,
    threshold_probability=0.5,
):
    """The authors' published rules, written out as their scripts run them (loops, np.convolve 'same' with a
    kernel of 7, a reject test by top-3 means that skips the update): the reference for the preset."""
    n = len(node_desc)
    prob = np.full(n, 1.0 / n)
    if initial_node is not None:
        prob[initial_node] = 0.9
    prob = prob / prob.sum()
    out = []
    for q in queries:
        sims = np.array([np.max(d @ q) for d in node_desc])
        pred = np.zeros(n)
        for j in range(n):
            near = [i for i in range(n) if abs(i - j) <= radius]
            rest = [i for i in range(n) if i not in near]
            pred[near] += alpha_near / len(near) * prob[j]
            pred[rest] += (1 - alpha_near) / len(rest) * prob[j]
        rej_score = np.mean(np.sort(reject @ q)[::-1][:3])
        map_score = np.mean(np.sort(sims)[::-1][:3])
        if rej_score > map_score:
            prob = pred
            out.append(("N", None))
            continue
        lik = np.full(n, 0.2)
        ranks = np.argsort(-sims)[:top_k]
        lik[ranks] = np.where(sims[ranks] < threshold, low, sims[ranks])
        prob = pred * lik
        prob = prob / prob.sum()
        agg = np.convolve(prob, np.ones(7), "same")
        out.append(
            (int(np.argmax(agg)), float(np.max(agg)))
            if np.max(agg) > threshold_probability
            else ("N", float(np.max(agg)))
        )
    return out


class _Map:
    def __init__(self, nodes):
        self.image_desc = np.concatenate(nodes)
        self.node_ptr = np.r_[0, np.cumsum([len(x) for x in nodes])]
        self.num_nodes = len(nodes)

    def node_descriptors(self):
        return [self.image_desc[a:b] for a, b in zip(self.node_ptr[:-1], self.node_ptr[1:])]


def test_public_code_preset_reproduces_the_authors_trace():
    rng = np.random.default_rng(3)
    d, n = 32, 14
    basis = np.linalg.qr(rng.normal(size=(d, d)))[0]
    nodes = [np.stack([basis[i] + rng.normal(0, 0.1, d) for _ in range(2)]) for i in range(n)]
    nodes = [x / np.linalg.norm(x, axis=1, keepdims=True) for x in nodes]
    true = np.r_[np.arange(n), np.arange(n)[::-1]]
    q = basis[true] * 0.9 + rng.normal(0, 0.15, (len(true), d))
    q[5] = basis[20]  # a wall: like the reject images, unlike the map
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    reject = np.stack([basis[20] + rng.normal(0, 0.05, d) for _ in range(5)])
    reject /= np.linalg.norm(reject, axis=1, keepdims=True)
    with initialize_config_module(version_base=None, config_module="colonmapper.conf"):
        cfg = compose(
            "localize", overrides=["preset=public_code", "map=m", "sequence=s", "out=o", "filter.initial=node:0"]
        )
    params = {k: v for k, v in cfg.filter.items()}
    params.update(score_threshold=0.5, low_score=0.3)
    assert cfg.si_reject == "max" and cfg.pr_public_grid and params["decision"] == "p_sum"
    res = localize_descriptors(
        _Map(nodes), q.astype(np.float32), reject.astype(np.float32), params, 0.55, cfg.si_reject
    )
    ref = _authors_trace(nodes, q, reject, initial_node=0)
    br = res["methods"]["Bayes+R"]
    for t, (node, score) in enumerate(ref):
        if node == "N":
            assert not br["accepted"][t], t
        else:
            assert br["accepted"][t] and br["node"][t] == node and br["score"][t] == pytest.approx(score), t
    assert res["rejected"][5] and sum(a for a in br["accepted"]) > len(true) // 2


def test_public_grid_pr_sweep():
    pred = np.array(["a", "a", "b", "b"])
    conf = np.array([0.9004, 0.8996, 0.5, 0.2])
    true = np.array(["a", "b", "b", "b"])
    c = pr_curve_public_grid(pred, conf, true)
    # 0.9004 and 0.8996 both round to 0.9 (one bin); at t = 0.9 TP 1 of 2 accepted
    i = list(np.round(c["thresholds"], 2)).index(0.9)
    assert c["recall"][i] == pytest.approx(0.25) and c["precision"][i] == pytest.approx(0.5)
    assert c["recall"][-1] == pytest.approx(0.75)
    # truncation: frames not accepted at run time never count
    c = pr_curve_public_grid(pred, conf, true, eligible=np.array([1, 1, 0, 0], bool))
    assert c["recall"][-1] == pytest.approx(0.25)


def test_map_preset_composes_the_public_rules():
    with initialize_config_module(version_base=None, config_module="colonmapper.conf"):
        paper = compose("map", overrides=["checkpoint=c", "out=o"])
        public = compose("map", overrides=["checkpoint=c", "out=o", "preset=public_code"])
    assert paper.mapping.on_failed_match == "drop" and paper.mapping.keep_last_node
    assert paper.mapping.n_skip_count == "paper" and paper.mapping.compare == "last"
    assert public.mapping.n_skip_count == "public" and public.mapping.min_gap_rule == "close"
    assert public.mapping.min_frame_gap == 4 and not public.mapping.keep_last_node and public.mapping.compare == "all"


def _canonical_map(tmp_path: Path, n=4, k=3, d=16) -> Path:
    rng = np.random.default_rng(0)
    images, descs = [], []
    for i in range(n):
        images.append([f"/data/endomapper/Seq_027/images/{10 * i + j:05d}.png" for j in range(k)])
        x = torch.from_numpy(rng.normal(size=(d, k)).astype(np.float32))
        descs.append(x / x.norm(dim=0))
    data = {
        "node_ids": list(range(n)),
        "n_frames": [f"{10 * i:05d}" for i in range(n)],
        "images": images,
        "descriptors": descs,
    }
    path = tmp_path / "graph.pkl"
    path.write_bytes(pickle.dumps(data))  # as their save_graph writes it
    return path


def test_convert_canonical_map_and_refuse_code(tmp_path, run_cli):
    from colonmapper.mapping import load_map

    src = _canonical_map(tmp_path)
    r = run_cli("convert", f"src={src}", f"out={tmp_path / 'map.npz'}")
    assert r.returncode == 0, r.stderr
    m = load_map(tmp_path / "map.npz")
    assert m.num_nodes == 4 and m.image_frames.tolist()[:4] == [0, 1, 2, 10]
    data = pickle.loads(src.read_bytes())
    assert np.allclose(m.image_desc[:3], data["descriptors"][0].numpy().T, atol=1e-6)
    assert m.image_paths[0] == "00000.png" and m.sequence_root == "/data/endomapper/Seq_027/images"

    class Evil:
        def __reduce__(self):
            return (subprocess.call, (["touch", str(tmp_path / "pwned")],))

    evil = tmp_path / "evil.pkl"
    evil.write_bytes(pickle.dumps({"node_ids": [0], "images": [["0.png"]], "descriptors": [Evil()]}))
    r = run_cli("convert", f"src={evil}", f"out={tmp_path / 'evil.npz'}")
    assert r.returncode == 2 and "refusing to load 'subprocess.call'" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "evil.pkl" in r.stderr
    assert not (tmp_path / "pwned").exists() and not (tmp_path / "evil.npz").exists()
    cut = tmp_path / "cut.pkl"
    cut.write_bytes(src.read_bytes()[:200])
    r = run_cli("convert", f"src={cut}", f"out={tmp_path / 'cut.npz'}")
    assert r.returncode == 2 and "cut.pkl: not a readable canonical map" in r.stderr


def test_cirtorch_checkpoint_parity(tmp_path, run_cli):
    import torch.nn.functional as F
    import torchvision

    from colonmapper.models import load_descriptor

    torch.manual_seed(0)
    ref = torchvision.models.resnet18()
    ref.eval()
    features = torch.nn.Sequential(*list(ref.children())[:-2])
    sd = {f"features.{k}": v for k, v in features.state_dict().items()}
    sd["pool.p"] = torch.tensor([2.7])
    meta = {
        "architecture": "resnet18",
        "pooling": "gem",
        "local_whitening": False,
        "regional": False,
        "whitening": False,
        "mean": [0.485, 0.456, 0.406],
        "std": [0.229, 0.224, 0.225],
        "outputdim": 512,
    }
    torch.save({"epoch": 30, "meta": meta, "state_dict": sd, "min_loss": 0.1}, tmp_path / "midl.pth")
    r = run_cli("convert", f"src={tmp_path / 'midl.pth'}", f"out={tmp_path / 'midl.pt'}", "input_size=[64,64]")
    assert r.returncode == 0 and "cirtorch layout" in r.stdout, r.stderr
    model = load_descriptor(tmp_path / "midl.pt")
    x = torch.rand(2, 3, 64, 64)
    with torch.no_grad():
        f = features((x - torch.tensor(meta["mean"]).view(1, 3, 1, 1)) / torch.tensor(meta["std"]).view(1, 3, 1, 1))
        want = F.normalize(f.clamp(min=1e-6).pow(2.7).mean((-2, -1)).pow(1 / 2.7), dim=1)  # GeM, then L2
        assert torch.allclose(model(x), want, atol=1e-5)
    sd["whiten.weight"] = torch.zeros(512, 512)
    torch.save({"meta": {**meta, "whitening": True}, "state_dict": sd}, tmp_path / "wh.pth")
    r = run_cli("convert", f"src={tmp_path / 'wh.pth'}", f"out={tmp_path / 'wh.pt'}")
    assert r.returncode == 2 and "wh.pth: whitening" in r.stderr


def test_paper_protocol_positives_are_labelled_pairs(tmp_path):
    from colonmapper.colmap_covis import save_covis, write_pairs_csv
    from colonmapper.evaluation import build_paper_benchmark

    covis = {
        "frame_ids": np.arange(12),
        "cluster": np.repeat([0, 1, 2], 4),
        "pairs": np.zeros((0, 2), np.int64),
        "shared": np.zeros(0, np.int32),
    }
    save_covis(tmp_path / "c" / "covis.npz", covis, "seq", "colmap")
    write_pairs_csv(tmp_path / "c" / "cluster_links.csv", [(0, 2)], ("cluster_a", "cluster_b"))
    with pytest.raises(ColonMapperError, match="no query has a labelled positive"):
        build_paper_benchmark("b", tmp_path / "c" / "covis.npz")  # a link alone makes no positive
    coarse = build_paper_benchmark("b", tmp_path / "c" / "covis.npz", link_positives=True)
    assert all(sorted(p) == [8, 9, 10, 11] or sorted(p) == [0, 1, 2, 3] for p in coarse["positives"])
    write_pairs_csv(tmp_path / "pos.csv", [(1, 9), (2, 10)], ("query_frame", "positive_frame"))
    fine = build_paper_benchmark("b", tmp_path / "c" / "covis.npz", positives_csv=tmp_path / "pos.csv")
    assert [q[1] for q in fine["queries"]] in ([1, 2], [2, 1])
    for q, pos, ign in zip(fine["queries"], fine["positives"], fine["ignore"]):
        assert pos == [{1: 9, 2: 10}[q[1]]]
        assert set(ign) == set(range(4)) | (set(range(8, 12)) - set(pos))  # linked, unlabelled: left out


def test_a_positives_csv_is_read_as_a_spreadsheet_writes_it_and_never_loses_a_row(tmp_path):
    """A BOM is read; UTF-16, binary bytes, negative numbers and frames the sequences lack are one line each."""
    from colonmapper.colmap_covis import save_covis
    from colonmapper.evaluation import build_paper_benchmark

    covis = {"frame_ids": np.arange(12), "cluster": np.repeat([0, 1, 2], 4), "pairs": np.zeros((0, 2), np.int64),
             "shared": np.zeros(0, np.int32)}  # fmt: skip
    c = save_covis(tmp_path / "c" / "covis.npz", covis, "seq", "colmap")
    csv = tmp_path / "pos.csv"
    csv.write_bytes("\ufeffquery_frame,positive_frame\r\n1,9\r\n2,10\r\n".encode("utf-8"))
    assert len(build_paper_benchmark("b", c, positives_csv=csv)["queries"]) == 2
    for content, message in (
        ("query_frame,positive_frame\n1,9\n".encode("utf-16"), "not UTF-8 text"),
        (b"query_frame,positive_frame\n\xff\xfe\x00\x81,9\n", "not UTF-8 text"),
        (b"query_frame,positive_frame\n-3,15\n", "row -3,15: query frame -3 is not a frame of"),
        (b"query_frame,positive_frame\n1,9\n14,999\n", "row 14,999: query frame 14 is not a frame of"),
        (b"query_frame,positive_frame\n1,999\n", "row 1,999: positive frame 999 is not a frame of"),
    ):
        csv.write_bytes(content)
        with pytest.raises(ColonMapperError, match=re.escape(message)):
            build_paper_benchmark("b", c, positives_csv=csv)
    with pytest.raises(ColonMapperError, match=re.escape(f"{tmp_path / 'none.csv'}: file not found")):
        build_paper_benchmark("b", c, positives_csv=tmp_path / "none.csv")  # not an error about covis.npz


def test_paper_preset_composes_the_papers_rules_whatever_the_defaults():
    with initialize_config_module(version_base=None, config_module="colonmapper.conf"):
        cfg = compose("localize", overrides=["preset=paper", "map=m", "sequence=s", "out=o"])
        suite = compose("suite", overrides=["preset=paper", "out=o"])
    for c in (cfg, suite):
        f = c.filter
        assert (f.alpha, f.m, f.top_k, f.rest, f.w, f.p_sum_threshold) == (0.05, 2, 7, 0.2, 3, 0.5)
        assert f.likelihood == "paper" and f.decision == "p_sum" and f.initial == "uniform"
        assert c.thresholds == "paper" and c.si_reject == "max"
