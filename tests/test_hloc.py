"""hloc's files: global descriptors in HDF5 and pairs lists, read back the way hloc's own code reads them
(``hloc/pairs_from_retrieval.py``: ``list_h5_names`` then ``fd[name]["global_descriptor"]``;
``hloc/utils/parsers.py:parse_retrieval``: one ``name0 name1`` per line, split on whitespace)."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import h5py
import numpy as np
import pytest

from colonmapper.cli import main


def hloc_list_names(path: Path) -> list[str]:
    names = []
    with h5py.File(str(path), "r") as fd:

        def visit(_, obj):
            if isinstance(obj, h5py.Dataset):
                names.append(obj.parent.name.strip("/"))

        fd.visititems(visit)
    return list(set(names))


def hloc_descriptors(path: Path, names: list[str]) -> np.ndarray:
    with h5py.File(str(path), "r", libver="latest") as fd:
        return np.stack([fd[n]["global_descriptor"].__array__() for n in names])


def hloc_parse_retrieval(path: Path) -> dict[str, list[str]]:
    retrieval = defaultdict(list)
    for p in path.read_text().rstrip("\n").split("\n"):
        if p:
            q, r = p.split()
            retrieval[q].append(r)
    return dict(retrieval)


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    import torch

    from colonmapper.models import DescriptorNet, save_checkpoint

    torch.manual_seed(0)
    conf = {"arch": "resnet18", "aggregation": "gem", "input_size": [64, 64], "pretrained": "none"}
    return save_checkpoint(DescriptorNet(conf), tmp_path_factory.mktemp("hloc") / "m.pt")


def test_extract_writes_hlocs_global_descriptor_file(tiny_phantom, model, tmp_path):
    from colonmapper.models import load_store

    seq = tiny_phantom / "exploration_00"
    common = [f"checkpoint={model}", f"sequence={seq}", "frames=150:190", "device=cpu"]
    assert main(["extract", *common, f"out={tmp_path}/global-feats.h5"]) == 0
    assert main(["extract", *common, f"out={tmp_path}/s.npz"]) == 0
    names = sorted(hloc_list_names(tmp_path / "global-feats.h5"))
    assert names == [f"{i:04d}_color.png" for i in range(150, 190)]  # relative to the sequence root, as COLMAP's
    desc = hloc_descriptors(tmp_path / "global-feats.h5", names)
    ids, ref = load_store(tmp_path / "s.npz")
    assert desc.shape == ref.shape and desc.dtype == np.float32
    assert np.allclose(desc, ref, atol=1e-6)  # the same descriptors as the project's own store
    # an existing file is not replaced unasked
    assert main(["extract", *common, f"out={tmp_path}/global-feats.h5"]) == 2


def test_localize_writes_hloc_pairs_of_the_top_map_images(tiny_phantom, model, tmp_path):
    from colonmapper.data import open_sequence
    from colonmapper.mapping.mapfile import TopoMap
    from colonmapper.models import global_descriptors, load_descriptor

    net = load_descriptor(model)
    e0, e1 = tiny_phantom / "exploration_00", tiny_phantom / "exploration_01"
    ids, desc = global_descriptors(net, open_sequence(e0, frames="150:190"), store=tmp_path / "d.npz")
    paths = [f"{int(f):04d}_color.png" for f in ids]
    TopoMap(np.arange(0, 41, 4), ids, desc, np.array(["rectum"] * 10), np.zeros((0, 2)), net.fingerprint,
            str(e0), paths, {}).save(tmp_path / "map.npz")  # fmt: skip
    args = ["localize", f"checkpoint={model}", f"map={tmp_path}/map.npz", f"sequence={e1}", "frames=150:200:10",
            "hloc_pairs=3", f"out={tmp_path}/loc", "device=cpu"]  # fmt: skip
    assert main(args) == 0
    pairs = hloc_parse_retrieval(tmp_path / "loc" / "pairs-localize.txt")
    assert sorted(pairs) == [f"{i:04d}_color.png" for i in range(150, 200, 10)]
    q_ids, q = global_descriptors(net, open_sequence(e1, frames="150:200:10"), store=tmp_path / "q.npz")
    for f, d in zip(q_ids, q):
        best = np.argsort(-(desc @ d), kind="stable")[:3]
        assert pairs[f"{int(f):04d}_color.png"] == [paths[j] for j in best]
