"""The bad-input battery: every case is one clear line naming the file, exit code 2, and nothing overwritten.

Cases run in-process through the console script's ``main`` (one Python, one torch import) on a shared
workspace: a tiny phantom, a random ResNet-18 checkpoint, a map, a store and a benchmark built once.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest

from colonmapper.cli import main


@pytest.fixture(scope="module")
def ws(tiny_phantom, tmp_path_factory):
    """Workspace: ``seq`` (40 frames), ``ck``/``other`` checkpoints, a ``map``, a ``store``, a benchmark ``bench``."""
    import torch

    from colonmapper.data import open_sequence
    from colonmapper.evaluation import build_groundtruth_benchmark, save_benchmark
    from colonmapper.mapping.mapfile import TopoMap
    from colonmapper.models import DescriptorNet, global_descriptors, load_descriptor, save_checkpoint

    d = tmp_path_factory.mktemp("bad")
    seq = d / "seq"
    seq.mkdir()
    src = tiny_phantom / "exploration_00"
    for i, f in enumerate(sorted(src.glob("*_color.png"))[150:190]):
        shutil.copy(f, seq / f"{i:05d}{f.suffix}")
    conf = {"arch": "resnet18", "aggregation": "gem", "input_size": [64, 64], "pretrained": "none"}
    torch.manual_seed(0)
    ck = save_checkpoint(DescriptorNet(conf), d / "ck.pt")
    torch.manual_seed(1)
    other = save_checkpoint(DescriptorNet(conf), d / "other.pt")
    model = load_descriptor(ck)
    store, other_store = d / "store.npz", d / "other_store.npz"
    ids, desc = global_descriptors(model, open_sequence(seq), store=store, batch_size=16, num_workers=0)
    global_descriptors(load_descriptor(other), open_sequence(seq), store=other_store, batch_size=16, num_workers=0)
    ptr = np.arange(0, 41, 4)
    topo = TopoMap(
        ptr, ids, desc, np.array(["rectum"] * 10), np.stack([np.arange(9), np.arange(1, 10)], 1),
        model.fingerprint, str(seq), [], {"s_skip": 0.92},
    )  # fmt: skip
    topo.save(d / "map.npz")
    save_benchmark(
        d / "bench.json",
        build_groundtruth_benchmark(
            "intra", src, np.arange(150, 300, 30), src, np.arange(0, 150, 10), min_frame_gap=20
        ),
    )
    return {"dir": d, "seq": seq, "ck": ck, "other": other, "map": d / "map.npz", "store": store,
            "other_store": other_store, "bench": d / "bench.json", "topo": topo, "phantom": tiny_phantom}  # fmt: skip


def snapshot(root: Path) -> dict[str, str]:
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file():
            out[str(p.relative_to(root))] = hashlib.sha1(p.read_bytes()).hexdigest()
    return out


def bad_map(ws, path: Path, **change) -> Path:
    z = dict(np.load(ws["map"]))
    for k, v in change.items():
        if v is None:
            z.pop(k)
        else:
            z[k] = v
    np.savez(path, **z)
    return path


def pickled_npz(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, labels=np.array([{"a": 1}], dtype=object))
    return path


def bad_covis(ws, d: Path, frame_ids=None, cluster=None, pairs=None, links=None, drop=None) -> Path:
    """The tiny phantom's ground-truth covisibility with one thing broken."""
    from colonmapper.colmap_covis import groundtruth_covis, save_covis

    src = ws["phantom"] / "exploration_00"
    cv = groundtruth_covis(src)
    path = save_covis(d / "cv" / "covis.npz", cv, str(src), "groundtruth")
    z = dict(np.load(path))
    if frame_ids == "dup":
        z["frame_ids"] = np.r_[z["frame_ids"][:-1], z["frame_ids"][0]]
    if cluster == "short":
        z["cluster"] = z["cluster"][:-3]
    if drop:
        z.pop(drop)
    if pairs == "unknown":
        z["pairs"] = np.r_[z["pairs"], [[0, 123456]]]
        z["shared"] = np.r_[z["shared"], 50]
    np.savez(path, **z)
    if links is not None:
        write(path.parent / "cluster_links.csv", f"cluster_a,cluster_b\n0,{links}\n")
    return path


def bench_with_positive(ws, d: Path, value) -> Path:
    """The benchmark with its first query's first positive replaced (JSON NaN, a float, a string)."""
    b = json.loads(ws["bench"].read_text())
    b["positives"][0] = [value] + b["positives"][0][1:]
    return write(d / "b.json", json.dumps(b))


def bench_with_query(ws, d: Path, entry: list[int]) -> Path:
    b = json.loads(ws["bench"].read_text())
    b["queries"][0] = entry
    return write(d / "b.json", json.dumps(b))


def write(path: Path, data: bytes | str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data.encode() if isinstance(data, str) else data)
    return path


def bad_cross_covis(ws, d: Path, **change) -> Path:
    """A cross-exploration covisibility file between the workspace's sequence and itself, with one thing broken."""
    bad_covis(ws, d)
    z = {"sequences": np.array([str(ws["seq"]), str(ws["seq"])]), "pairs": np.array([[0, 1], [2, 3], [4, 5]]),
         "shared": np.array([40.0, 50.0, 60.0]), "source": np.array("groundtruth")}  # fmt: skip
    z.update(change)
    np.savez(d / "cross.npz", **z)
    return d / "cross.npz"


def tiny_video(path: Path, frames: int = 6) -> Path:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10, (32, 32))
    for i in range(frames):
        w.write(np.full((32, 32, 3), 20 * i, np.uint8))
    w.release()
    return path


def folder_of_frames_and_notes(d: Path) -> Path:
    """A folder an earlier `frames` wrote into, where the user also keeps a file of their own."""
    tiny_video(d / "v.mp4")
    write(d / "keepme" / "000000.png", "x")
    write(d / "keepme" / "notes.txt", "mine")
    return d / "keepme"


def calibration_beside(ws, d: Path, existing: str) -> Path:
    """A copy of the checkpoint, a valid covis.npz, and ``existing`` (another model's calibration, or a file)."""
    shutil.copy(ws["ck"], d / "ck.pt")
    bad_covis(ws, d)
    return write(d / existing, "another model's")


def truncated_frame(ws, d: Path) -> Path:
    seq = d / "trunc"
    shutil.copytree(ws["seq"], seq)
    f = sorted(seq.iterdir())[5]
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    return f


def mixed_sizes(ws, d: Path, folder: str) -> Path:
    seq = d / folder
    shutil.copytree(ws["seq"], seq)
    f = sorted(seq.iterdir())[3]
    cv2.imwrite(str(f), np.zeros((100, 80, 3), np.uint8))
    return f


def reject_mixed(ws, d: Path) -> Path:
    rej = d / "reject"
    rej.mkdir()
    cv2.imwrite(str(rej / "a.png"), np.zeros((128, 128, 3), np.uint8))
    cv2.imwrite(str(rej / "b.png"), np.zeros((90, 70, 3), np.uint8))
    return rej / "b.png"


def inconsistent_checkpoint(ws, d: Path) -> Path:
    import torch

    payload = torch.load(ws["ck"], weights_only=False)
    payload["config"]["aggregation"] = "netvlad"
    torch.save(payload, d / "mixed.pt")
    return d / "mixed.pt"


class Foreign:  # a class torch's safe loader refuses: the "weights_only" wall of text
    pass


def pickled_checkpoint(ws, d: Path) -> Path:
    import torch

    torch.save({"model": Foreign()}, d / "pickle.pt")
    return d / "pickle.pt"


def corrupt_intrinsics(ws, d: Path) -> Path:
    seq = d / "c3vd"
    shutil.copytree(ws["seq"], seq)
    return write(seq / "intrinsics.json", b"\xff\xfe{not json")


def existing_file(ws, d: Path) -> Path:
    return write(d / "taken", "precious")


def readonly_dir(ws, d: Path) -> Path:
    if os.geteuid() == 0:  # root writes through permission bits: sysfs refuses everyone
        return Path("/sys/colonmapper-readonly")
    ro = d / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    return ro


M = "map={map}"
CK = "checkpoint={ck}"
SEQ = "sequence={seq}"
TRAIN_ON_FILE = ["train", "data.covis=[{file}]", "out={tmp}/t"]  # training on the broken covis file

# (case id, setup(ws, tmp) -> the file the message must name (or None: the argv's first {file}), argv, message)
CASES = [
    # cross-exploration pairs, checked like covis
    (
        "cross_covis with fewer shared values than pairs",
        lambda w, d: bad_cross_covis(w, d, shared=np.array([40.0])),
        ["train", "data.covis=[{tmp}/cv/covis.npz]", "data.cross_covis=[{file}]", "out={tmp}/o"],
        "1 shared values for 3 pairs",
    ),
    (
        "cross_covis pairs of shape (2, 4)",
        lambda w, d: bad_cross_covis(w, d, pairs=np.arange(8).reshape(2, 4)),
        ["train", "data.covis=[{tmp}/cv/covis.npz]", "data.cross_covis=[{file}]", "out={tmp}/o"],
        "(n, 2) integer array",
    ),
    (
        "cross_covis whose shared is all NaN",
        lambda w, d: bad_cross_covis(w, d, shared=np.full(3, np.nan)),
        ["train", "data.covis=[{tmp}/cv/covis.npz]", "data.cross_covis=[{file}]", "out={tmp}/o"],
        "NaN",
    ),
    (
        "cross_covis that is a text file",
        lambda w, d: (bad_covis(w, d), write(d / "cross.npz", "frame,frame\n1,2\n"))[1],
        ["train", "data.covis=[{tmp}/cv/covis.npz]", "data.cross_covis=[{file}]", "out={tmp}/o"],
        "not a zip archive",
    ),
    (
        "benchmark with a NaN positive",
        lambda w, d: bench_with_positive(w, d, float("nan")),
        ["eval", "benchmark={file}", "checkpoints=[{ck}]", "baselines=[]", "out={tmp}/e"],
        "not a list of database indices",
    ),
    (
        "benchmark with a fractional positive",
        lambda w, d: bench_with_positive(w, d, 1.5),
        ["eval", "benchmark={file}", "checkpoints=[{ck}]", "baselines=[]", "out={tmp}/e"],
        "not a list of database indices",
    ),
    # filter options refused before any frame is described
    (
        "localize with a start node the map lacks",
        lambda w, d: w["map"],
        ["localize", CK, "map={file}", SEQ, "out={tmp}/o", "filter.initial=node:999"],
        "the map has 10 nodes",
    ),
    (
        "localize with a fitted transition the checkpoint lacks",
        lambda w, d: w["ck"],
        ["localize", "checkpoint={file}", M, SEQ, "out={tmp}/o", "filter.transition=fitted"],
        "needs a checkpoint calibrated",
    ),
    (
        "live growing a map from a start node",
        lambda w, d: w["seq"],
        ["live", CK, "source={file}", "out={tmp}/o", "filter.initial=node:3"],
        "starts empty",
    ),
    (
        "map of a one-frame video",
        lambda w, d: tiny_video(d / "one.mp4", frames=1),
        ["map", CK, "sequence={file}", "out={tmp}/m"],
        "a node needs at least mapping.min_images=3",
    ),
    # outputs that are not the command's to replace
    (
        "frames overwrite of the folder holding the video",
        lambda w, d: tiny_video(d / "vid" / "v.mp4"),
        ["frames", "video={file}", "out={file.parent}", "overwrite=true"],
        "holds the video",
    ),
    (
        "frames overwrite of a folder with files that are not frames",
        lambda w, d: folder_of_frames_and_notes(d),
        ["frames", "video={tmp}/v.mp4", "out={file}", "overwrite=true"],
        "not frames",
    ),
    (
        "calibrate beside another model's calibration.json",
        lambda w, d: calibration_beside(w, d, "calibration.json"),
        ["calibrate", "checkpoint={tmp}/ck.pt", "covis=[{tmp}/cv/covis.npz]"],
        "overwrite",
    ),
    (
        "calibrate out= an existing file",
        lambda w, d: calibration_beside(w, d, "existing.txt"),
        ["calibrate", "checkpoint={tmp}/ck.pt", "covis=[{tmp}/cv/covis.npz]", "out={file}"],
        "not a folder",
    ),
    # maps that are not what they claim
    (
        "map without node_ptr",
        lambda w, d: bad_map(w, d / "m.npz", node_ptr=None),
        ["localize", CK, "map={file}", SEQ, "out={tmp}/o"],
        "node_ptr",
    ),
    (
        "map node_ptr inconsistent",
        lambda w, d: bad_map(w, d / "m.npz", node_ptr=np.array([0, 4, 3, 50])),
        ["localize", CK, "map={file}", SEQ, "out={tmp}/o"],
        "node_ptr",
    ),
    (
        "map with NaN descriptors",
        lambda w, d: bad_map(w, d / "m.npz", image_desc=np.full_like(w["topo"].image_desc, np.nan)),
        ["localize", CK, "map={file}", SEQ, "out={tmp}/o"],
        "NaN",
    ),
    (
        "map with all-zero descriptors",
        lambda w, d: bad_map(w, d / "m.npz", image_desc=np.zeros_like(w["topo"].image_desc)),
        ["localize", CK, "map={file}", SEQ, "out={tmp}/o"],
        "zero",
    ),
    (
        "map of another descriptor dimension",
        lambda w, d: bad_map(w, d / "m.npz", image_desc=np.eye(40, 64, dtype=np.float32)),
        ["localize", "descriptors={store}", "map={file}", SEQ, "aggregation=gem", "out={tmp}/o"],
        "dimension",
    ),
    (
        "map that is not a zip",
        lambda w, d: write(d / "m.npz", "hello"),
        ["localize", CK, "map={file}", SEQ, "out={tmp}/o"],
        "npz",
    ),
    (
        "map of another model",
        lambda w, d: w["map"],
        ["localize", "checkpoint={other}", "map={file}", SEQ, "out={tmp}/o"],
        "descriptor model",
    ),
    (
        "descriptor store of another model",
        lambda w, d: w["other_store"],
        ["localize", "descriptors={file}", "map={map}", SEQ, "aggregation=gem", "out={tmp}/o"],
        "",
    ),
    # checkpoints
    (
        "checkpoint config disagrees with its weights",
        inconsistent_checkpoint,
        ["extract", "checkpoint={file}", SEQ, "out={tmp}/s.npz"],
        "weights",
    ),
    (
        "checkpoint that is a foreign pickle",
        pickled_checkpoint,
        ["extract", "checkpoint={file}", SEQ, "out={tmp}/s.npz"],
        "checkpoint",
    ),
    (
        "checkpoint that is text",
        lambda w, d: write(d / "t.pt", "not a checkpoint"),
        ["extract", "checkpoint={file}", SEQ, "out={tmp}/s.npz"],
        "checkpoint",
    ),
    # images
    (
        "truncated JPEG or PNG frame",
        truncated_frame,
        ["extract", CK, "sequence={file.parent}", "out={tmp}/s.npz"],
        "truncated",
    ),
    (
        "mixed image sizes in a map sequence",
        lambda w, d: mixed_sizes(w, d, "mixed"),
        ["map", CK, "sequence={file.parent}", "out={tmp}/m"],
        "size",
    ),
    (
        "mixed image sizes in a reject folder",
        reject_mixed,
        ["localize", CK, M, SEQ, "reject={file.parent}", "out={tmp}/o"],
        "size",
    ),
    (
        "video that is not a video",
        lambda w, d: write(d / "v.mp4", b"\x00\x00\x00\x18ftypmp42" + b"\x00" * 64),
        ["extract", CK, "sequence={file}", "out={tmp}/s.npz"],
        "video",
    ),
    (
        "corrupt intrinsics file",
        corrupt_intrinsics,
        ["extract", CK, "sequence={file.parent}", "out={tmp}/s.npz"],
        "intrinsics",
    ),
    # labels
    (
        "labels not UTF-8",
        lambda w, d: write(d / "l.csv", b"frame,label\n\xff\xfe1,cecum\n"),
        ["localize", CK, M, SEQ, "labels={file}", "out={tmp}/o"],
        "UTF-8",
    ),
    (
        "labels of frames not in the sequence",
        lambda w, d: write(d / "l.csv", "frame,label\n9000,cecum\n9001,rectum\n"),
        ["localize", CK, M, SEQ, "labels={file}", "out={tmp}/o"],
        "frame",
    ),
    (
        "labels with duplicate frames",
        lambda w, d: write(d / "l.csv", "frame,label\n1,cecum\n1,rectum\n"),
        ["localize", CK, M, SEQ, "labels={file}", "out={tmp}/o"],
        "twice",
    ),
    # benchmarks
    (
        "benchmark that is a list",
        lambda w, d: write(d / "b.json", "[1, 2]"),
        ["eval", "benchmark={file}", "checkpoints=[{ck}]", "baselines=[]", "out={tmp}/e"],
        "benchmark",
    ),
    (
        "benchmark that is not JSON",
        lambda w, d: write(d / "b.json", "{oops"),
        ["eval", "benchmark={file}", "checkpoints=[{ck}]", "baselines=[]", "out={tmp}/e"],
        "JSON",
    ),
    (
        "benchmark naming a frame its sequence lacks",
        lambda w, d: bench_with_query(w, d, [0, 99999]),
        ["eval", "benchmark={file}", "checkpoints=[{ck}]", "baselines=[]", "out={tmp}/e"],
        "frame 99999 is not in",
    ),
    # covisibility files and the links beside them
    (
        "covis with a frame listed twice",
        lambda w, d: bad_covis(w, d, frame_ids="dup"),
        TRAIN_ON_FILE,
        "listed twice",
    ),
    (
        "covis with fewer clusters than frames",
        lambda w, d: bad_covis(w, d, cluster="short"),
        TRAIN_ON_FILE,
        "cluster entries",
    ),
    (
        "covis pair naming an unknown frame",
        lambda w, d: bad_covis(w, d, pairs="unknown"),
        TRAIN_ON_FILE,
        "not in frame_ids",
    ),
    (
        "cluster link to a cluster that does not exist",
        lambda w, d: bad_covis(w, d, links="99999"),
        TRAIN_ON_FILE,
        "cluster_links.csv: link 0,99999",
    ),
    (
        "cluster link to a negative cluster",
        lambda w, d: bad_covis(w, d, links="-5"),
        TRAIN_ON_FILE,
        "cluster_links.csv: link 0,-5",
    ),
    (
        "covis without its sequence entry",
        lambda w, d: bad_covis(w, d, drop="sequence"),
        TRAIN_ON_FILE,
        "no 'sequence' entry",
    ),
    (
        "a foreign .npz of pickled objects as the map",
        lambda w, d: pickled_npz(d / "map.npz"),
        ["localize", CK, "map={file}", SEQ, "out={tmp}/o"],
        "never loaded",
    ),
    # outputs: an existing file, a read-only folder, an existing result
    ("map out= an existing file", existing_file, ["map", CK, SEQ, "out={file}"], "not a folder"),
    ("localize out= an existing file", existing_file, ["localize", CK, M, SEQ, "out={file}"], "not a folder"),
    (
        "eval out= an existing file",
        existing_file,
        ["eval", "benchmark={bench}", "checkpoints=[{ck}]", "baselines=[]", "out={file}"],
        "not a folder",
    ),
    ("train out= an existing file", existing_file, ["train", "data.covis=[{tmp}/none]", "out={file}"], "not a folder"),
    ("phantom out= an existing file", existing_file, ["phantom", "out={file}"], "not a folder"),
    ("extract into a read-only folder", readonly_dir, ["extract", CK, SEQ, "out={file}/s.npz"], "writable"),
    ("map into a read-only folder", readonly_dir, ["map", CK, SEQ, "out={file}/m"], "writable"),
    (
        "extract over another model's store",
        lambda w, d: w["store"],
        ["extract", "checkpoint={other}", SEQ, "out={file}"],
        "overwrite",
    ),
    (
        "eval into an existing table",
        lambda w, d: write(d / "e" / "table.md", "precious"),
        ["eval", "benchmark={bench}", "checkpoints=[{ck}]", "baselines=[]", "out={file.parent}"],
        "overwrite",
    ),
    (
        "eval with nothing to evaluate",
        lambda w, d: w["bench"],
        ["eval", "benchmark=[{file}]", "checkpoints=[]", "baselines=[]", "out={tmp}/e"],
        "nothing to evaluate",
    ),
    (
        "map over an existing map",
        lambda w, d: write(d / "m" / "map.npz", "precious"),
        ["map", CK, SEQ, "out={file.parent}"],
        "overwrite",
    ),
    (
        "localize over an existing result",
        lambda w, d: write(d / "o" / "summary.json", "{}"),
        ["localize", CK, M, SEQ, "out={file.parent}"],
        "overwrite",
    ),
]


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_one_line_naming_the_file(case, ws, tmp_path, capfd):
    _, setup, argv, message = case
    named = setup(ws, tmp_path)
    fields = {k: v for k, v in ws.items() if isinstance(v, Path)} | {"tmp": tmp_path, "file": named}
    args = [a.format(**fields) for a in argv]
    before_ws, before_tmp = snapshot(ws["dir"]), snapshot(tmp_path)
    capfd.readouterr()
    try:
        code = main(args)
    finally:
        for p in tmp_path.rglob("*"):  # let pytest clean read-only folders
            if p.is_dir():
                p.chmod(0o755)
    err = capfd.readouterr().err
    errors = [line for line in err.splitlines() if ": error: " in line]
    assert code == 2, err[-3000:]
    assert "Traceback" not in err and len(errors) == 1, err[-3000:]
    assert named.name in errors[0], errors[0]
    assert message.lower() in errors[0].lower(), errors[0]
    # raw library chatter is reported by the error line, not printed beside it
    others = "\n".join(line for line in err.splitlines() if ": error: " not in line)
    for raw in ("libpng error", "Premature end of JPEG", "moov atom not found", "weights_only"):
        assert raw not in others and raw not in errors[0] or raw == "moov atom not found", err[-3000:]
    assert snapshot(ws["dir"]) == before_ws  # the shared workspace is untouched
    after = snapshot(tmp_path)
    assert {k: v for k, v in after.items() if k in before_tmp} == before_tmp  # nothing overwritten


def test_an_internal_error_is_a_traceback_exit_1_and_says_it_is_a_bug(monkeypatch, tmp_path, capfd):
    import colonmapper.phantom.cli

    def broken(cfg):
        raise ZeroDivisionError("division by zero")

    monkeypatch.setattr(colonmapper.phantom.cli, "run", broken)
    capfd.readouterr()
    code = main(["phantom", f"out={tmp_path}/p"])
    err = capfd.readouterr().err
    assert code == 1
    assert "Traceback" in err and "ZeroDivisionError" in err
    assert "internal error: this is a bug" in err.splitlines()[-1]


def test_a_failing_sweep_job_is_reported_and_the_others_run(ws, tmp_path, monkeypatch, capfd):
    src = ws["phantom"] / "exploration_00"
    monkeypatch.chdir(tmp_path)
    capfd.readouterr()
    code = main(
        ["benchmark", "-m", "protocol=groundtruth", f"query={tmp_path}/missing,{src}", f"database={src}",
         "query_frames=150:300:30", "database_frames=0:150:10", "min_frame_gap=20", "out=b_${hydra:job.num}.json"]
    )  # fmt: skip
    err = capfd.readouterr().err
    assert code == 2, err[-2000:]
    assert "sweep job 0" in err and "1 sweep job(s) failed" in err.splitlines()[-1]
    assert (tmp_path / "b_1.json").is_file() and not (tmp_path / "b_0.json").exists()  # job 1 ran after job 0 failed
    # the sweep's record, and no empty multirun/N/ folder per job
    files = sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*") if p.is_file())
    assert len(files) == 2 and files[0] == "b_1.json" and re.fullmatch(r"multirun/[\d_-]+/multirun.yaml", files[1])


def test_a_full_disk_is_one_line_and_the_rerun_is_not_refused(ws, tmp_path, monkeypatch, capfd):
    import errno

    args = ["map", f"checkpoint={ws['ck']}", f"sequence={ws['seq']}", "mapping.n_skip=0", "mapping.min_matches=5",
            f"out={tmp_path}/m", "device=cpu"]  # fmt: skip
    real = Path.write_text

    def full(self, *a, **k):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(Path, "write_text", full)
    capfd.readouterr()
    code = main(args)
    err = capfd.readouterr().err
    monkeypatch.setattr(Path, "write_text", real)
    errors = [line for line in err.splitlines() if ": error: " in line]
    assert code == 2 and len(errors) == 1 and "Traceback" not in err, err[-2000:]
    assert "map_stats.json: cannot be written (No space left on device)" in errors[0]
    assert not (tmp_path / "m" / "map.npz").exists()  # the file a rerun checks is written last
    assert main(args) == 0 and (tmp_path / "m" / "map.npz").is_file()


def test_a_checkpoint_that_cannot_be_written_names_the_file(ws, tmp_path, monkeypatch):
    import torch

    from colonmapper.errors import ColonMapperError
    from colonmapper.models import DescriptorNet, save_checkpoint

    model = DescriptorNet({"arch": "resnet18", "aggregation": "gem", "input_size": [64, 64], "pretrained": "none"})

    def full(*a, **k):
        raise RuntimeError("basic_ios::clear: iostream error")

    monkeypatch.setattr(torch, "save", full)
    with pytest.raises(ColonMapperError, match=r"last.pt: checkpoint could not be written \(is the disk full\?"):
        save_checkpoint(model, tmp_path / "last.pt")
    assert list(tmp_path.iterdir()) == []  # no half-written file left


def _localize(ws, out) -> list[str]:
    return ["localize", f"checkpoint={ws['ck']}", f"map={ws['map']}", f"sequence={ws['seq']}", f"out={out}",
            "device=cpu"]  # fmt: skip


def test_a_folder_another_command_writes_into_is_refused(ws, tmp_path, capfd):
    out = tmp_path / "busy"
    out.mkdir()
    writer = subprocess.Popen(["sleep", "60"])
    try:
        (out / ".colonmapper.lock").write_text(str(writer.pid))
        capfd.readouterr()
        assert main(_localize(ws, out)) == 2
        err = capfd.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"another colonmapper command (pid {writer.pid}) is writing" in err[0]
        assert sorted(p.name for p in out.iterdir()) == [".colonmapper.lock"]  # nothing written beside it
    finally:
        writer.kill()
        writer.wait()
    # its writer is gone (killed): the folder is free again, and the partial files of that run are replaced
    (out / "table.md").write_text("partial")
    assert main(_localize(ws, out)) == 0 and (out / "summary.json").is_file()
    assert (out / "table.md").read_text().startswith("| method |") and not (out / ".colonmapper.lock").exists()


def test_a_command_that_fails_before_writing_never_marks_another_commands_folder(ws, tmp_path, capfd):
    """A map folder, then a label command refused in it (its mask is missing): the folder is left as it was, so the next
    map into it without overwrite=true is refused whole instead of replacing part of the old map."""
    out = tmp_path / "F"
    assert main(["map", f"checkpoint={ws['ck']}", f"sequence={ws['seq']}", f"out={out}", "mapping.n_skip=0",
                 "device=cpu"]) == 0  # fmt: skip
    before = snapshot(out)
    from colonmapper.colmap_covis import groundtruth_covis, save_covis

    src = ws["phantom"] / "exploration_00"
    covis = save_covis(tmp_path / "cv" / "covis.npz", groundtruth_covis(src), str(src), "groundtruth")
    capfd.readouterr()
    assert main(["label", f"covis={covis}", f"checkpoint={ws['ck']}", "page=false", "mask=/nonexistent/mask.png",
                 f"out={out}", "device=cpu"]) == 2  # fmt: skip
    assert not (out / ".colonmapper.lock").exists() and snapshot(out) == before
    assert main(["map", f"checkpoint={ws['ck']}", f"sequence={ws['seq']}", f"out={out}", "device=cpu"]) == 2
    assert "overwrite" in capfd.readouterr().err and snapshot(out) == before


def test_every_file_a_command_writes_is_checked_not_only_the_last(ws, tmp_path, capfd):
    out = tmp_path / "theirs"
    out.mkdir()
    (out / "frames.csv").write_text("somebody's table")
    capfd.readouterr()
    assert main(_localize(ws, out)) == 2
    assert "frames.csv: output exists; pass overwrite=true" in capfd.readouterr().err
    assert (out / "frames.csv").read_text() == "somebody's table" and not (out / "summary.json").exists()
    assert main(_localize(ws, "")) == 2
    assert "out= must name a folder" in capfd.readouterr().err


@pytest.mark.parametrize(
    "header, message",
    [
        ("{not json", "map header is not JSON"),
        ("[1, 2]", "not a colonmapper map"),
        ('{"format": "colonmapper-map", "version": "abc", "fingerprint": "x"}', "map version 'abc' is not an integer"),
        ('{"format": "colonmapper-map", "version": 1}', "names no descriptor model"),
        ('{"format": "colonmapper-map", "version": 1, "fingerprint": "x", "params": [1]}', "params is not a dict"),
    ],
)
def test_a_map_header_that_is_not_a_map_header_is_one_line(ws, tmp_path, capfd, header, message):
    z = dict(np.load(ws["map"]))
    z["header"] = np.array(header)
    np.savez(tmp_path / "map.npz", **z)
    capfd.readouterr()
    assert main(["view", f"dir={tmp_path}"]) == 2
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0] and str(tmp_path / "map.npz") in err[0], err


def test_descriptors_that_are_not_unit_rows_are_refused(ws, tmp_path, capfd):
    z = dict(np.load(ws["map"]))
    z["image_desc"] = z["image_desc"] * 1e30
    np.savez(tmp_path / "map.npz", **z)
    args = [a if not a.startswith("map=") else f"map={tmp_path / 'map.npz'}" for a in _localize(ws, tmp_path / "loc")]
    assert main(args) == 2
    assert "image descriptors are not L2-normalised (norm 1e+30)" in capfd.readouterr().err


def test_os_level_path_errors_and_huge_messages_are_one_short_line(ws, tmp_path, capfd):
    capfd.readouterr()
    assert main(_localize(ws, tmp_path / ("x" * 300))) == 2  # a file name longer than the OS takes
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "File name too long" in err[0] and "Traceback" not in err[0]
    assert main(["localize", f"checkpoint={ws['ck']}", f"map={ws['map']}", f"sequence={'/y' * 3000}",
                 f"out={tmp_path / 'o'}", "device=cpu"]) == 2  # fmt: skip
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and len(err[0]) <= 450 and "characters)" in err[0]


def test_link_into_a_covis_folder_it_cannot_write_is_refused_before_work(ws, tmp_path, monkeypatch, capfd):
    import errno
    import importlib
    import tempfile

    link_module = importlib.import_module("colonmapper.linking.link")  # the module (the package exports a function)
    covis = bad_covis(ws, tmp_path)
    real = tempfile.TemporaryFile

    def read_only(*a, dir=None, **k):  # a read-only mount, as even root meets it
        if dir is not None and Path(dir) == covis.parent:
            raise OSError(errno.EROFS, os.strerror(errno.EROFS))
        return real(*a, dir=dir, **k)

    monkeypatch.setattr("colonmapper.outputs.tempfile.TemporaryFile", read_only)
    monkeypatch.setattr(link_module, "link_sequence", lambda *a, **k: pytest.fail("linking ran before the check"))
    capfd.readouterr()
    code = main(["link", f"covis=[{covis}]", "into_covis=true", f"out={tmp_path}/links", "device=cpu"])
    err = capfd.readouterr().err
    assert code == 2 and "cluster_links.csv: output not writable" in err and "Read-only file system" in err, err
