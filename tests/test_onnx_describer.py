"""Inference without torch: an ONNX export describes for extract, map, localize and eval, as the checkpoint does."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from colonmapper.cli import main

pytest.importorskip("onnxruntime")  # the test extra installs it; the package itself works without


@pytest.fixture(autouse=True)
def float32_describing(monkeypatch):
    """The checkpoint describes in float32 here: these tests compare its descriptors with the ONNX export's to 1e-5
    (bfloat16, auto's choice on a processor with it, is compared with float32 in test_models)."""
    from colonmapper import runtime

    monkeypatch.setattr(runtime, "_precision", ["float32"])


# a child Python in which importing torch fails: map and localize must not need it
NO_TORCH = """
import sys
class NoTorch:
    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch."):
            raise ImportError("torch is not installed here")
sys.meta_path.insert(0, NoTorch())
from colonmapper.cli import main
code = main(sys.argv[1:])
assert not any(m == "torch" or m.startswith("torch.") for m in sys.modules), "torch was imported"
sys.exit(code)
"""


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    import torch

    from colonmapper.models import DescriptorNet, save_checkpoint

    d = tmp_path_factory.mktemp("onnx")
    torch.manual_seed(0)
    conf = {"arch": "resnet18", "aggregation": "gem", "input_size": [64, 64], "pretrained": "none"}
    ck = save_checkpoint(DescriptorNet(conf), d / "m.pt")
    assert main(["export", f"checkpoint={ck}", f"out={d}/m.onnx"]) == 0
    return ck, d / "m.onnx"


def test_onnx_describer_gives_the_checkpoints_descriptors(exported, tiny_phantom, tmp_path):
    from colonmapper.models import load_descriptor, load_store
    from colonmapper.models.describer import open_describer

    ck, onnx = exported
    seq = tiny_phantom / "exploration_00"
    for src, name in ((ck, "pt"), (onnx, "onnx")):
        assert (
            main(
                [
                    "extract",
                    f"checkpoint={src}",
                    f"sequence={seq}",
                    "frames=150:200",
                    f"out={tmp_path}/{name}.npz",
                    "precision=float32",
                ]
            )
            == 0
        )
    ids_a, a = load_store(tmp_path / "pt.npz")
    ids_b, b = load_store(tmp_path / "onnx.npz")
    assert ids_a.tolist() == ids_b.tolist() and np.abs(a - b).max() < 1e-5
    described = open_describer(onnx)
    model = load_descriptor(ck)
    assert described.fingerprint == model.fingerprint and described.dim == model.dim  # maps interchangeable
    assert described.config["aggregation"] == "gem"


def test_map_and_localize_from_onnx_without_torch(exported, tiny_phantom, tmp_path):
    from colonmapper.mapping import load_map
    from colonmapper.models import load_descriptor

    ck, onnx = exported

    def no_torch(*args):
        r = subprocess.run([sys.executable, "-c", NO_TORCH, *args], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr[-3000:]

    no_torch("map", f"checkpoint={onnx}", f"sequence={tiny_phantom / 'exploration_00'}", "frames=150:300",
             "mapping.n_skip=0", "mapping.min_matches=5", f"out={tmp_path / 'map'}")  # fmt: skip
    topo = load_map(tmp_path / "map" / "map.npz", fingerprint=load_descriptor(ck).fingerprint)
    assert topo.num_nodes >= 3
    no_torch("localize", f"checkpoint={onnx}", f"map={tmp_path / 'map' / 'map.npz'}",
             f"sequence={tiny_phantom / 'exploration_01'}", "frames=150:300:5", f"reject={tiny_phantom / 'reject'}",
             f"out={tmp_path / 'loc'}")  # fmt: skip
    summary = json.loads((tmp_path / "loc" / "summary.json").read_text())
    assert 0 <= summary["Bayes"]["pr_auc"] <= 1


def test_eval_ranks_an_onnx_file_as_its_checkpoint(exported, tiny_phantom, tmp_path):
    from colonmapper.evaluation import build_groundtruth_benchmark, save_benchmark
    from colonmapper.evaluation.run import evaluate

    ck, onnx = exported
    e0 = tiny_phantom / "exploration_00"
    bench = build_groundtruth_benchmark("b", e0, np.arange(150, 300, 15), e0, np.arange(0, 150, 5), min_frame_gap=20)
    save_benchmark(tmp_path / "b.json", bench)
    rows = evaluate(
        [str(tmp_path / "b.json")],
        tmp_path / "ev",
        {"checkpoints": [str(ck), str(onnx)], "baselines": [], "device": "cpu", "names": ["pt", "onnx"]},
    )
    # a random network's similarities nearly tie, so float-precision differences may swap a few ranks
    assert rows[0]["mAP"] == pytest.approx(rows[1]["mAP"], abs=5e-3)
    # eval hands raw frames to the describer: the ONNX path resizes them as the torch model does inside
    from colonmapper.data import open_sequence
    from colonmapper.models import load_descriptor
    from colonmapper.models.describer import global_descriptors, open_describer

    frames = np.stack([img for _, img in open_sequence(e0, frames="150:170")])  # 128 px, the model's input 64
    a = global_descriptors(load_descriptor(ck), frames)
    b = global_descriptors(open_describer(onnx), frames)
    assert np.abs(a - b).max() < 1e-5
