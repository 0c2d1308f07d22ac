"""Mining rules on a hand-built index, a short training run, exact resume after a kill, DDP."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import scipy.sparse as sp
import torch

from colonmapper.errors import ColonMapperError
from colonmapper.mining import (
    TrainIndex,
    choose_positive,
    mine,
    negative_mask,
    positive_pools,
    restrict_positives,
    sample_queries,
    top_up_pool,
)


def hand_index() -> TrainIndex:
    """Two sequences: seq 0 has clusters 0 (frames 0-4), 1 (5-9), 2 (10-14); seq 1 cluster 3 (15-19); frame 20
    unregistered. Covisible: consecutive frames within a cluster. Clusters 0 and 2 are manually linked."""
    n = 21
    seq = np.r_[np.zeros(15, int), np.ones(6, int)]
    cluster = np.r_[np.repeat([0, 1, 2], 5), np.full(5, 3), -1]
    rows = [(i, i + 1) for i in range(19) if cluster[i] == cluster[i + 1] and cluster[i] >= 0]
    r, c = np.array(rows).T
    m = sp.csr_matrix((np.ones(2 * len(r), bool), (np.r_[r, c], np.r_[c, r])), shape=(n, n))
    return TrainIndex(["a", "b"], seq, np.arange(n), cluster, m, m.copy(), {}, {0: {0, 2}, 2: {0, 2}})


def test_negatives_never_covisible_linked_or_unregistered():
    idx = hand_index()
    pool = np.arange(21)
    ok = negative_mask(idx, np.array([2]), pool, "same")[0]
    assert np.flatnonzero(ok).tolist() == [5, 6, 7, 8, 9]  # only cluster 1: cluster 2 is linked, seq 1 is other
    ok = negative_mask(idx, np.array([2]), pool, "other")[0]
    assert np.flatnonzero(ok).tolist() == [15, 16, 17, 18, 19]  # never the unregistered frame 20
    ok = negative_mask(idx, np.array([7]), pool, "both")[0]
    assert not ok[5:10].any() and ok[:5].all() and ok[10:20].all() and not ok[20]


def test_positives_come_from_the_covisible_pool():
    idx = hand_index()
    rng = np.random.default_rng(0)
    q = sample_queries(idx, 50, rng)
    assert (idx.cluster[q] >= 0).all()
    for qq, pool in zip(q, positive_pools(idx, q, 10, rng)):
        assert set(pool) <= set(idx.covisible[qq].indices)
    idx.manual[3] = 12
    assert positive_pools(idx, np.array([3]), 10, rng)[0].tolist() == [12]


def test_labelled_share_of_the_queries():
    idx = hand_index()
    rng = np.random.default_rng(0)
    with pytest.raises(ColonMapperError, match="no frame has a labelled positive"):
        sample_queries(idx, 10, rng, labelled_share=0.5)
    idx.manual.update({3: 12, 12: 3, 20: 1})  # 20 is unregistered: never a query
    q = sample_queries(idx, 200, rng, labelled_share=0.5)
    assert len(q) == 200 and (np.isin(q, [3, 12])).sum() == 100 and 20 not in q
    assert np.isin(q[:40], [3, 12]).any() and (~np.isin(q[:40], [3, 12])).any()  # shuffled: both kinds early
    uniform = sample_queries(idx, 2000, np.random.default_rng(1))
    assert np.isin(uniform, [3, 12]).mean() < 0.2  # without it, 2 of the candidates
    assert np.isin(sample_queries(idx, 30, rng, labelled_share=1.0), [3, 12]).all()
    with pytest.raises(ColonMapperError, match=r"labelled_share=1.5"):
        sample_queries(idx, 10, rng, labelled_share=1.5)


def test_easy_semihard_hard_choice():
    sims = np.array([0.3, 0.9, 0.1, 0.5, 0.7])
    assert choose_positive(sims, "easy") == 1
    assert choose_positive(sims, "hard") == 2
    assert choose_positive(sims, "semihard") == 3  # the median


def test_mine_takes_hardest_admissible_negatives():
    idx = hand_index()
    bank = np.eye(21, 8)[np.arange(21) % 8].astype(np.float32)
    bank[5] = bank[2] * 0.9 + 0.1  # frame 5 (cluster 1) looks most like query 2
    bank /= np.linalg.norm(bank, axis=1, keepdims=True)
    t = mine(idx, np.array([2]), lambda ids: bank[ids], np.random.default_rng(0), "easy", 10, 21, 3, "same")
    assert t.negatives[0][0] == 5 and set(t.negatives[0]) <= {5, 6, 7, 8, 9}
    assert t.positives[0] in (1, 3)


def test_a_query_short_of_negatives_draws_more_from_what_it_admits():
    idx = hand_index()
    bank = np.eye(21, 8)[np.arange(21) % 8].astype(np.float32)
    queries = np.array([2, 7])
    pool = np.array([0, 1, 3, 15, 16])  # no frame of cluster 1: query 2 has no same-sequence negative, 7 has 3
    ok = negative_mask(idx, queries, pool, "same")
    assert ok.sum(1).tolist() == [0, 3]
    grown, grown_ok, keep = top_up_pool(idx, queries, pool, ok, 3, 4, "same", np.random.default_rng(0))
    assert keep.tolist() == [True, True]
    assert grown[: len(pool)].tolist() == pool.tolist()  # the pool as drawn, then the additions
    assert set(grown[grown_ok[0]]) <= {5, 6, 7, 8, 9} and grown_ok[0].sum() == 4
    assert grown_ok[1].tolist() == ok[1].tolist() + [False] * 4  # query 7 needed none: its negatives are unchanged
    # mining no longer stops: every negative is admissible for its query
    t = mine(idx, np.array([2, 7]), lambda ids: bank[ids], np.random.default_rng(1), "easy", 10, 2, 3, "same")
    assert set(t.negatives[0]) <= {5, 6, 7, 8, 9} and set(t.negatives[1]) <= {0, 1, 2, 3, 4}
    # seq 1 is one cluster: query 17 has no same-sequence negative anywhere, and is left out, not the refresh
    t = mine(idx, np.array([2, 17, 7]), lambda ids: bank[ids], np.random.default_rng(1), "easy", 10, 2, 3, "same")
    assert t.queries.tolist() == [2, 7] and len(t.negatives) == len(t.positives) == 2
    assert set(t.positives[1:]) <= {6, 8}
    with pytest.raises(ColonMapperError, match="query image 2: fewer than 6 admissible negatives in the whole index"):
        mine(idx, np.array([2]), lambda ids: bank[ids], np.random.default_rng(0), "easy", 10, 21, 6, "same")


@pytest.fixture(scope="module")
def train_data(tiny_phantom, tmp_path_factory):
    from colonmapper.colmap_covis import groundtruth_covis, save_covis
    from colonmapper.evaluation import build_groundtruth_benchmark, save_benchmark

    d = tmp_path_factory.mktemp("train")
    e0 = tiny_phantom / "exploration_00"
    save_covis(d / "c0" / "covis.npz", groundtruth_covis(e0), str(e0), "groundtruth")
    b = build_groundtruth_benchmark("val", e0, np.arange(150, 300, 6), e0, np.arange(0, 150, 2), min_frame_gap=20)
    save_benchmark(d / "val.json", b)
    return d


MODEL = {"arch": "resnet18", "aggregation": "gem", "input_size": [64, 64], "pretrained": "none", "freeze": "layer1"}
CONF = {
    "mining": {"queries_per_epoch": 32, "remine_every": 16, "neg_pool": 120},
    "optim": {"lr": 3e-4},
    "train": {"epochs": 3, "batch_size": 4},
}


def test_short_training_lowers_loss_and_improves_val_map(train_data, tmp_path):
    from colonmapper.data import FrameCache
    from colonmapper.evaluation.benchmark import load_benchmark
    from colonmapper.evaluation.retrieval import evaluate_benchmark
    from colonmapper.evaluation.run import model_describer
    from colonmapper.models import DescriptorNet, load_descriptor
    from colonmapper.train import train

    torch.manual_seed(0)
    untrained = DescriptorNet(MODEL).eval()
    bench = load_benchmark(train_data / "val.json")
    before = evaluate_benchmark(bench, model_describer(untrained, FrameCache(None)))["mAP"]
    res = train(
        MODEL,
        [str(train_data / "c0" / "covis.npz")],
        tmp_path,
        conf=CONF,
        data={"val_benchmark": str(train_data / "val.json")},
        device="cpu",
    )
    start, h = res["history"][0], res["history"][1:]
    # the start is validated before the first epoch: the same random weights (train seeds them as above)
    assert start["epoch"] == -1 and start["loss"] is None and start["val_map"] == pytest.approx(before)
    assert [r["epoch"] for r in h] == [0, 1, 2] and res["epochs"] == 3
    assert {r["step_layout"] for r in h} == {"channels_last"}  # train.cpu_layout's default on a CPU, recorded
    assert h[-1]["loss"] < h[0]["loss"]
    assert res["best_val_map"] > before and res["best_epoch"] >= 0 and not res["start_kept"]
    best = load_descriptor(tmp_path / "best.pt")
    assert best.provenance["val_map"] == pytest.approx(res["best_val_map"])
    assert (tmp_path / "last.pt").is_file() and list((tmp_path / "tb").glob("events.*"))
    assert best.thresholds["source"] == "calibrated"  # fitted at the end of training, from its covisibility
    assert (tmp_path / "calibration.png").is_file() and (tmp_path / "calibration.json").is_file()


def test_training_that_never_beats_its_start_keeps_the_start(train_data, tmp_path, caplog):
    """The start is validated first (epoch -1) and is best.pt until an epoch beats it: a step size that wrecks the
    shipped phantom start leaves best.pt the start, says so, and reports epoch -1."""
    import logging

    from colonmapper.models import DescriptorNet, read_checkpoint
    from colonmapper.train import train

    model = {"arch": "resnet18", "crop": "layer3", "aggregation": "gem", "freeze": "layer1", "input_size": [64, 64],
             "pretrained": "phantom", "views": 1}  # fmt: skip
    conf = {**CONF, "optim": {"lr": 0.05}, "train": {"epochs": 1, "batch_size": 4, "cpu_layout": "contiguous"}}
    with caplog.at_level(logging.WARNING, logger="colonmapper.train.trainer"):
        res = train(model, [str(train_data / "c0" / "covis.npz")], tmp_path, conf=conf,
                    data={"val_benchmark": str(train_data / "val.json")}, device="cpu", calibrate=False)  # fmt: skip
    start, epoch0 = res["history"]
    assert start["epoch"] == -1 and epoch0["val_map"] < start["val_map"]
    assert epoch0["step_layout"] == "contiguous"  # train.cpu_layout=contiguous: the default layout, recorded
    assert res["start_kept"] and res["best_epoch"] == -1 and res["best_val_map"] == pytest.approx(start["val_map"])
    assert "no epoch beat the start" in caplog.text
    best = read_checkpoint(tmp_path / "best.pt")
    assert best["provenance"]["epoch"] == -1 and best["provenance"]["start"] is True
    fresh = DescriptorNet(model).state_dict()  # the start as built from its weights
    assert all(torch.equal(fresh[k], best["state_dict"][k]) for k in fresh)
    last = read_checkpoint(tmp_path / "last.pt")["state_dict"]
    assert not torch.equal(last["backbone.6.0.conv1.weight"], best["state_dict"]["backbone.6.0.conv1.weight"])


def _train_cmd(train_data, out, epochs=3):
    return [
        sys.executable,
        "-m",
        "colonmapper.cli",
        "train",
        "model=r18_gem",
        "model.input_size=[64,64]",
        f"data.covis=[{train_data / 'c0' / 'covis.npz'}]",
        f"data.val_benchmark={train_data / 'val.json'}",
        "mining.queries_per_epoch=32",
        "mining.remine_every=16",
        "mining.neg_pool=120",
        "optim.lr=3e-4",
        f"train.epochs={epochs}",
        "calibrate=false",  # these tests are about the run itself (calibration has its own tests)
        "device=cpu",
        f"out={out}",
    ]


def test_train_cli_takes_cross_covis_and_trains_on_cross_pairs_alone(train_data, tiny_phantom, tmp_path, run_cli):
    """data.cross_covis reaches the training from the command line, and so does mining.positive_source (which
    positives it keeps: test_positive_source_other_keeps_only_cross_sequence_positives_and_their_queries)."""
    from colonmapper.colmap_covis import groundtruth_covis, groundtruth_cross_covis, save_covis, save_cross_covis
    from colonmapper.models import read_checkpoint

    e0, e1 = tiny_phantom / "exploration_00", tiny_phantom / "exploration_01"
    save_covis(tmp_path / "c1" / "covis.npz", groundtruth_covis(e1), str(e1), "groundtruth")
    save_cross_covis(tmp_path / "x.npz", groundtruth_cross_covis(e0, e1), "groundtruth")
    cmd = _train_cmd(train_data, tmp_path / "run", epochs=1)
    cmd = [c.replace("covis.npz]", f"covis.npz,{tmp_path / 'c1' / 'covis.npz'}]") for c in cmd]
    missing = run_cli(*(cmd + [f"data.cross_covis=[{tmp_path / 'none.npz'}]"])[3:])
    assert missing.returncode == 2 and f"{tmp_path / 'none.npz'}: file not found" in missing.stderr
    bad = run_cli(*(cmd + ["mining.positive_source=cross"])[3:])
    assert bad.returncode == 2 and "mining.positive_source='cross': expected one of any, other" in bad.stderr
    share = run_cli(*(cmd + ["mining.labelled_share=1.5"])[3:])
    assert share.returncode == 2 and "mining.labelled_share" in share.stderr and not (tmp_path / "run").exists()
    unlabelled = run_cli(*(cmd + ["mining.labelled_share=0.5"])[3:])
    assert unlabelled.returncode == 2 and "no frame has a labelled positive" in unlabelled.stderr
    assert len(unlabelled.stderr.strip().splitlines()) == 1
    shutil.rmtree(tmp_path / "run", ignore_errors=True)
    run = run_cli(
        *(cmd + [f"data.cross_covis=[{tmp_path / 'x.npz'}]", "mining.positive_source=other", "verbose=true"])[3:]
    )
    assert run.returncode == 0, run.stderr
    assert "positives from other sequences only" in run.stderr
    settings = read_checkpoint(tmp_path / "run" / "last.pt")["extra"]["training"]["run"]
    assert settings["cross_covis"] == [str(tmp_path / "x.npz")] and settings["mining"]["positive_source"] == "other"


def test_resume_after_kill_equals_uninterrupted(train_data, tmp_path, run_cli):
    """Killed inside an epoch (after its first mining round): the resumed run ends bitwise equal to an
    uninterrupted one, with the same history, and TensorBoard holds each step once. The finished run resumed with
    other settings is refused with nothing overwritten; with more epochs it goes on."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from colonmapper.models import read_checkpoint

    env = {**os.environ, "COLONMAPPER_NO_PROGRESS": "1"}

    def cmd(run: str, epochs: int = 2) -> list[str]:
        # two mining rounds of 8 queries an epoch (a kill between them is inside the epoch), 4 steps an epoch
        small = {"mining.queries_per_epoch=32": "mining.queries_per_epoch=16", "mining.remine_every=16":
                 "mining.remine_every=8", "mining.neg_pool=120": "mining.neg_pool=60"}  # fmt: skip
        return [small.get(a, a) for a in _train_cmd(train_data, tmp_path / run, epochs=epochs)] + ["train.log_every=1"]

    def finish(command: list[str]):
        """A run to its end, in this process (only the killed run needs one of its own)."""
        return run_cli(*command[3:])

    full = finish(cmd("full"))
    assert full.returncode == 0, full.stderr
    p = subprocess.Popen(
        cmd("killed"),
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    state = tmp_path / "killed" / "state.json"

    def inside_epoch_1() -> bool:
        try:
            st = json.loads(state.read_text())
        except (OSError, ValueError):
            return False
        return st["epoch"] == 1 and st["next_chunk"] == 1

    t0 = time.time()
    while not inside_epoch_1() and time.time() - t0 < 300:
        assert p.poll() is None, "the run finished before it could be killed"
        time.sleep(0.05)
    p.send_signal(signal.SIGKILL)
    p.wait()
    hist = tmp_path / "killed" / "history.json"
    assert [h["epoch"] for h in json.loads(hist.read_text())] == [-1, 0]  # killed in the middle of the second epoch
    resumed = finish(cmd("killed"))
    assert resumed.returncode == 0, resumed.stderr
    assert "resuming" in resumed.stderr and "in epoch 1 after 1 of its mining rounds" in resumed.stderr
    a = read_checkpoint(tmp_path / "full" / "last.pt")["state_dict"]
    b = read_checkpoint(tmp_path / "killed" / "last.pt")["state_dict"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    timing = ("seconds", "mining_seconds", "train_seconds")
    ha, hb = (
        [{k: v for k, v in h.items() if k not in timing} for h in json.loads((d / "history.json").read_text())]
        for d in (tmp_path / "full", tmp_path / "killed")
    )
    assert ha == hb and [h["epoch"] for h in hb] == [-1, 0, 1]

    def loss_steps(d):
        acc = EventAccumulator(str(d / "tb"))
        acc.Reload()
        return [e.step for e in acc.Scalars("train/loss")]

    assert loss_steps(tmp_path / "killed") == loss_steps(tmp_path / "full") == list(range(1, 9))

    # a finished run resumed with other settings is refused, nothing overwritten; more epochs of it is no change
    before = (tmp_path / "full" / "best.pt").read_bytes()
    changed = cmd("full", epochs=3)
    changed[changed.index("optim.lr=3e-4")] = "optim.lr=1e-2"
    r = finish(changed)
    assert r.returncode == 2 and "other settings (optim.lr)" in r.stderr and "last.pt" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert (tmp_path / "full" / "best.pt").read_bytes() == before
    longer = finish(cmd("full", epochs=3))
    assert longer.returncode == 0, longer.stderr
    assert [h["epoch"] for h in json.loads((tmp_path / "full" / "history.json").read_text())] == [-1, 0, 1, 2]


@pytest.mark.slow
def test_ddp_two_nodes_gloo(train_data, tmp_path):
    """The README's multi-node command, as two one-process "nodes" on this machine: two torchrun agents, static
    rendezvous at node 0's address, the same ``-m colonmapper.cli train`` entry point; rank 0 writes the run."""
    import socket

    with socket.socket() as s:  # a free port for node 0's store
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    agents = []
    for node in range(2):
        cmd = [sys.executable, "-m", "torch.distributed.run", "--nnodes=2", f"--node_rank={node}",
               "--nproc_per_node=1", "--master_addr=127.0.0.1", f"--master_port={port}", "-m", "colonmapper.cli"]  # fmt: skip
        cmd += _train_cmd(train_data, tmp_path / "ddp", epochs=1)[3:]
        env = {**os.environ, "COLONMAPPER_NO_PROGRESS": "1"}
        agents.append(subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env))
    try:
        results = [(a.communicate(timeout=600), a.returncode) for a in agents]
    finally:
        for a in agents:
            a.kill()
    for (_, err), code in results:
        assert code == 0, err[-3000:]
    hist = json.loads((tmp_path / "ddp" / "history.json").read_text())
    assert (
        [h["epoch"] for h in hist] == [-1, 0]
        and np.isfinite(hist[-1]["loss"])
        and (tmp_path / "ddp" / "best.pt").is_file()
    )
    assert "world size 2" in results[0][0][1], results[0][0][1][-2000:]  # both nodes took part


def test_recipe_options_monitor_and_validation_overlap_warning(train_data, tmp_path, caplog):
    import logging

    from colonmapper.models import read_checkpoint
    from colonmapper.train import train
    from colonmapper.train.trainer import lr_factor

    covis, val = [str(train_data / "c0" / "covis.npz")], str(train_data / "val.json")
    conf = {
        **CONF,
        "train": {"epochs": 1, "batch_size": 4},
        "optim": {"lr": 3e-4, "schedule": "cosine", "warmup_steps": 4},
        "augment": {"enabled": True, "roll_deg": 90.0, "brightness": 0.2, "blur_p": 0.5},
    }
    with caplog.at_level(logging.INFO, logger="colonmapper.train.trainer"):
        res = train(
            MODEL,
            covis,
            tmp_path / "a",
            conf=conf,
            data={"val_benchmark": val, "monitor": {"held_out": val}},
            device="cpu",
        )
    # the validation benchmark of this fixture is drawn from the training exploration: said so
    assert "shares" in caplog.text and "validate on held-out sequences" in caplog.text
    assert "nothing frozen: freeze=layer1 applies to pretrained weights" in caplog.text
    h = res["history"][-1]
    assert h["monitor"]["held_out"]["mAP"] == pytest.approx(h["val_map"])  # the same file, evaluated the same way
    assert h["lr"] == pytest.approx(3e-4 * lr_factor(h["steps"] - 1, h["steps"], "cosine", 4, 0.01))
    caplog.clear()
    start = tmp_path / "a" / "best.pt"
    with caplog.at_level(logging.INFO, logger="colonmapper.train.trainer"):
        train(
            {**MODEL, "pretrained": str(start)},
            covis,
            tmp_path / "b",
            conf={**conf, "augment": {}},
            data={"val_benchmark": val},
            device="cpu",
        )
    assert "frozen up to layer1: it holds pretrained weights" in caplog.text
    a, b = read_checkpoint(start)["state_dict"], read_checkpoint(tmp_path / "b" / "last.pt")["state_dict"]
    assert torch.equal(a["backbone.4.0.conv1.weight"], b["backbone.4.0.conv1.weight"])  # layer1 frozen
    assert not torch.equal(a["backbone.6.0.conv1.weight"], b["backbone.6.0.conv1.weight"])  # layer3 trained


def test_pretrain_command_renders_a_cohort_and_trains(tmp_path, run_cli):
    cmd = [
        "pretrain",
        f"out={tmp_path / 'pre'}",
        "patients=1",
        "phantom.image_size=64",
        "phantom.frames_per_phase=30",
        "+phantom.patient.length_mm=380",
        "model.input_size=[48,48]",
        "training.mining.queries_per_epoch=16",
        "training.mining.remine_every=16",
        "training.mining.neg_pool=40",
        "training.train.epochs=1",
        "device=cpu",
    ]
    r = run_cli(*cmd)
    assert r.returncode == 0, r.stderr[-2000:]
    best = tmp_path / "pre" / "train" / "best.pt"
    assert best.is_file() and f"model.pretrained={best}" in r.stdout
    # two patients: seed 1000 trains, 1001 validates
    assert sorted(p.name for p in (tmp_path / "pre" / "phantom").iterdir()) == ["patient_1000", "patient_1001"]


def test_an_option_added_after_a_run_started_blocks_its_resume_only_when_changed():
    from colonmapper.train.trainer import run_differences

    saved = {"mining": {"positive": "easy", "neg_pool": 100}, "optim": {"lr": 1e-4}}
    now = {"mining": {"positive": "easy", "neg_pool": 100, "positive_source": "any"}, "optim": {"lr": 1e-4}}
    assert run_differences(saved, now) == []  # the new option at its default: the run's own behaviour
    now["mining"]["positive_source"] = "other"
    assert run_differences(saved, now) == ["mining.positive_source"]
    now["mining"]["positive_source"], now["optim"]["lr"] = "any", 1e-3
    assert run_differences(saved, now) == ["optim.lr"]
    assert run_differences({**saved, "extra": 1}, saved) == ["extra"]  # a key that has no default still counts


def test_positive_source_other_keeps_only_cross_sequence_positives_and_their_queries():
    idx = hand_index()
    assert restrict_positives(idx, "any") is idx
    with pytest.raises(ColonMapperError, match="positive_source=other: no training image has a covisible image in"):
        restrict_positives(idx, "other")  # only within-sequence pairs
    cross = idx.covisible.tolil()
    cross[2, 16] = cross[16, 2] = True  # one place seen in both sequences
    idx.covisible = idx.not_negative = cross.tocsr()
    idx.manual = {3: 4, 7: 17}
    other = restrict_positives(idx, "other")
    assert other.covisible.nnz == 2 and other.covisible[2, 16] and other.covisible[16, 2]
    assert other.manual == {7: 17}  # a labelled pair within one sequence is not a cross-sequence positive
    assert other.not_negative[2, 3]  # a dropped positive is still never a negative
    rng = np.random.default_rng(0)
    q = sample_queries(other, 40, rng)
    assert set(q.tolist()) == {2, 16}
    assert all(p.tolist() == [16 if qq == 2 else 2] for qq, p in zip(q, positive_pools(other, q, 10, rng)))
    with pytest.raises(ColonMapperError, match="mining.positive_source='cross': expected one of any, other"):
        restrict_positives(idx, "cross")


def test_cross_sequence_pairs_are_positives_and_never_negatives(tmp_path):
    from colonmapper.colmap_covis import save_covis, save_cross_covis
    from colonmapper.mining import build_index

    for name in ("a", "b"):
        covis = {
            "frame_ids": np.arange(6),
            "cluster": np.arange(6),
            "pairs": np.array([[0, 1]]),
            "shared": np.array([80]),
        }
        save_covis(tmp_path / name / "covis.npz", covis, str(tmp_path / name), "groundtruth")
    save_cross_covis(
        tmp_path / "x.npz",
        {
            "sequences": [str(tmp_path / "a"), str(tmp_path / "b")],
            "pairs": np.array([[2, 3], [4, 5]]),
            "shared": np.array([60, 10]),
        },
        "groundtruth",
    )
    idx = build_index(
        [tmp_path / "a" / "covis.npz", tmp_path / "b" / "covis.npz"],
        gt_min_overlap=30,
        cross_files=[tmp_path / "x.npz"],
    )
    assert idx.covisible[2, 6 + 3] and idx.covisible[6 + 3, 2]  # 60 % overlap: a positive across sequences
    assert not idx.covisible[4, 6 + 5] and idx.not_negative[4, 6 + 5]  # 10 %: too weak, but never a negative
    ok = negative_mask(idx, np.array([4]), np.arange(12), "other")[0]
    assert not ok[6 + 5] and ok[6 + 4]
    save_cross_covis(
        tmp_path / "y.npz",
        {
            "sequences": [str(tmp_path / "a"), str(tmp_path / "c")],
            "pairs": np.array([[2, 3]]),
            "shared": np.array([60]),
        },
        "groundtruth",
    )
    with pytest.raises(ColonMapperError, match=r"y.npz: sequence .*c is not among the training sequences"):
        build_index([tmp_path / "a" / "covis.npz"], cross_files=[tmp_path / "y.npz"])


def test_a_calibration_that_cannot_be_fitted_does_not_fail_the_training(train_data, tmp_path, monkeypatch, caplog):
    import logging

    from colonmapper.errors import ColonMapperError
    from colonmapper.models import load_descriptor
    from colonmapper.train import trainer

    def too_few(*args, **kwargs):
        raise ColonMapperError("calibration needs at least 20 positive and negative node scores (got 3 and 0)")

    monkeypatch.setattr(trainer, "fit_thresholds", too_few)
    conf = {**CONF, "train": {"epochs": 1, "batch_size": 4}}
    with caplog.at_level(logging.WARNING):
        res = trainer.train(MODEL, [str(train_data / "c0" / "covis.npz")], tmp_path, conf=conf, data=None, device="cpu")
    assert res["epochs"] == 1 and load_descriptor(tmp_path / "best.pt").thresholds is None
    assert "not calibrated (calibration needs at least 20" in caplog.text and "paper's thresholds" in caplog.text
    # one video, no validation: said, and no training loss reported as an mAP
    assert "no validation benchmark" in caplog.text and "lowest training loss" in caplog.text
    assert res["best_val_map"] is None and res["chosen_by"] == "training loss"
    assert res["history"][0]["val_map"] is None
    assert load_descriptor(tmp_path / "best.pt").provenance["chosen_by"] == "training loss"


def test_training_image_bank_is_bounded_and_returns_the_same_pixels(train_data):
    from colonmapper.mining import build_index
    from colonmapper.train.trainer import ImageBank

    index = build_index([str(train_data / "c0" / "covis.npz")])
    ids = np.arange(0, 60)
    per_image = 3 * 32 * 32
    free = ImageBank(index, (32, 32))
    capped = ImageBank(index, (32, 32), max_bytes=10 * per_image)
    a = free.get(ids)
    b = capped.get(ids)
    assert torch.equal(a, b) and len(capped.frames.data) == 10 and capped.frames.nbytes <= 10 * per_image
    assert torch.equal(capped.get(ids[:5]), a[:5])  # evicted images are decoded again, the same pixels
    assert len(free.frames.data) == 60


def test_pretrain_on_two_explorations_trains_on_cross_pairs_and_fits_tau(tmp_path):
    from colonmapper.models import load_descriptor
    from colonmapper.train.pretrain import pretrain

    conf = {
        "patients": 1,
        "explorations": 2,
        "val_step": 2,
        "phantom": {"image_size": 96, "frames_per_phase": 50, "patient": {"length_mm": 380.0}},
        "model": {"input_size": [64, 64], "pretrained": "phantom"},
        "training": {
            "mining": {"queries_per_epoch": 16, "remine_every": 16, "neg_pool": 60, "negatives": {"source": "both"}},
            "train": {"epochs": 1},
        },
    }
    best = pretrain(conf, tmp_path, device="cpu")
    model = load_descriptor(best, "cpu")
    covis = model.provenance["covis"]
    assert len(covis) == 2 and sum("exploration_01" in c for c in covis) == 1  # both explorations of the patient
    state = json.loads((tmp_path / "train" / "history.json").read_text())
    assert [h["epoch"] for h in state] == [-1, 0]  # the random start validated, then the one epoch
    val = json.loads((tmp_path / "val.json").read_text())
    assert val["kind"] == "mixed" and len(val["queries"]) >= 30  # intra and cross queries of the validation patient
    th = model.thresholds
    assert th["source"] == "calibrated" and 1e-3 < th["tau"] < 0.2 and 2 <= len(th["rank_likelihood"]) <= 30


def test_tuple_pairs_index_each_querys_positive_and_negatives():
    from colonmapper.train.trainer import tuple_pairs

    a1, p, a2, n = (t.tolist() for t in tuple_pairs(2, 3))
    assert (a1, p) == ([0, 5], [1, 6])  # rows of 2 + 3: query, positive, 3 negatives
    assert (a2, n) == ([0, 0, 0, 5, 5, 5], [2, 3, 4, 7, 8, 9])


def test_multisimilarity_loss_trains_and_is_recorded(train_data, tmp_path):
    from pytorch_metric_learning.losses import MultiSimilarityLoss

    from colonmapper.models import read_checkpoint
    from colonmapper.train import train
    from colonmapper.train.trainer import tuple_loss, tuple_pairs

    ms = tuple_loss({"loss": "multisimilarity", "ms_alpha": 2.0, "ms_beta": 50.0, "ms_base": 0.5})
    assert isinstance(ms, MultiSimilarityLoss) and tuple_loss({"loss": "triplet"}) is None
    e = torch.nn.functional.normalize(torch.tensor([[1.0, 0], [1, 0.1], [0, 1], [0.9, 0.4]]), dim=1)
    hard = ms(e, None, tuple_pairs(1, 2))  # a negative (row 3) close to the query costs more than a far one
    e2 = e.clone()
    e2[3] = torch.tensor([0.0, -1.0])
    assert float(hard) > float(ms(e2, None, tuple_pairs(1, 2))) > 0
    conf = {**CONF, "train": {"epochs": 2, "batch_size": 4, "loss": "multisimilarity"}}
    res = train(MODEL, [str(train_data / "c0" / "covis.npz")], tmp_path, conf=conf, data={"val_benchmark": str(train_data / "val.json")}, device="cpu",
                resume=False)  # fmt: skip
    h = res["history"][1:]  # after the start's validation
    assert all(np.isfinite(r["loss"]) and r["loss"] > 0 for r in h) and h[-1]["loss"] < h[0]["loss"]
    assert read_checkpoint(tmp_path / "best.pt")["provenance"]["loss"] == "multisimilarity"
    with pytest.raises(ColonMapperError, match="train.loss=contrastive"):
        tuple_loss({"loss": "contrastive"})


def test_validators_choose_best_pt_with_the_validation_map(train_data, tmp_path):
    """A validator's score joins the validation mAP in choosing best.pt (their mean): a score that falls after the
    start keeps the start even where retrieval alone would have taken an epoch; the history records both."""
    from colonmapper.train import train

    calls = []

    def falling(describe) -> float:  # 0.9 for the start, then 0.0: what a localization that training wrecks gives
        assert callable(describe)  # the model as it is now: describe(sequence, frames)
        calls.append(len(calls))
        return 0.9 if len(calls) == 1 else 0.0

    torch.manual_seed(0)
    res = train(MODEL, [str(train_data / "c0" / "covis.npz")], tmp_path, conf={**CONF, "train": {"epochs": 2, "batch_size": 4}},
                data={"val_benchmark": str(train_data / "val.json"), "validators": {"falling": falling}},
                device="cpu", calibrate=False)  # fmt: skip
    start, *epochs = res["history"]
    assert len(calls) == 3 and start["validation_scores"] == {"falling": 0.9}
    assert all(h["validation_scores"] == {"falling": 0.0} for h in epochs)
    assert start["selection_score"] == pytest.approx((start["val_map"] + 0.9) / 2)
    assert max(h["val_map"] for h in epochs) > start["val_map"]  # retrieval alone would have taken an epoch
    assert res["best_epoch"] == -1 and res["start_kept"]
    assert res["chosen_by"] == "validation mAP and validation falling"
    assert res["best_val_map"] == pytest.approx(start["val_map"])
