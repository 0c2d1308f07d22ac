"""The README's "pipeline on your data" on generated mp4 videos in no known layout: frames, covis, link, train,
map (on the video itself), localize without labels or reject images, view. Each step's outputs are checked, so the
recipe cannot rot."""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import pytest
import torch

from colonmapper.cli import main


def write_video(frames: list[Path], path: Path, margin: int = 16) -> Path:
    """An mp4 of the frames inside black margins (as a real endoscope's screen capture has)."""
    first = cv2.imread(str(frames[0]))
    h, w = first.shape[:2]
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 25.0, (w + 2 * margin, h))
    for f in frames:
        img = cv2.copyMakeBorder(cv2.imread(str(f)), 0, 0, margin, margin, cv2.BORDER_CONSTANT, value=0)
        out.write(img)
    out.release()
    return path


@dataclass
class Ran:
    stdout: str
    stderr: str


@pytest.fixture()
def cm(capfd, monkeypatch):
    """``colonmapper ARGS device=cpu`` run in the test's process from ``cwd`` (the CLI's own entry point: the same
    composition, checks and output as the console command, without a fresh interpreter importing torch each time)."""

    def run(*args: str, cwd: Path) -> Ran:
        monkeypatch.chdir(cwd)
        capfd.readouterr()
        code = main([*args, "device=cpu"])
        out, err = capfd.readouterr()
        assert code == 0, f"colonmapper {args[0]} failed:\n{err[-3000:]}"
        return Ran(out, err)

    return run


@pytest.mark.slow
def test_the_readme_recipe_runs_on_two_videos(tiny_phantom, tmp_path, cm):
    e0 = sorted((tiny_phantom / "exploration_00").glob("*_color.png"), key=lambda p: int(p.name.split("_")[0]))
    e1 = sorted((tiny_phantom / "exploration_01").glob("*_color.png"), key=lambda p: int(p.name.split("_")[0]))
    train_video = write_video(e0[150:200], tmp_path / "withdrawal.mp4")
    write_video(e1[150:250], tmp_path / "next_exploration.mp4")

    r = cm("frames", f"video={train_video}", "out=frames/withdrawal", cwd=tmp_path)
    names = sorted(p.name for p in (tmp_path / "frames" / "withdrawal").iterdir())
    assert names[0] == "000000.png" and names[-1] == "000049.png" and len(names) == 50
    assert "wrote 50 frames of 160x128" in r.stdout

    r = cm("covis", "sequences=[frames/withdrawal]", "out=covis", "workers=1", cwd=tmp_path)
    assert "no camera calibration found (calibration=FILE): COLMAP will estimate a SIMPLE_RADIAL camera" in r.stderr
    covis = tmp_path / "covis" / "withdrawal" / "covis.npz"
    assert covis.is_file()

    cm("link", f"covis=[{covis}]", "checkpoint=phantom", "into_covis=true", "out=links", cwd=tmp_path)
    assert (tmp_path / "links" / "summary.json").is_file()

    cm("train", f"data.covis=[{covis}]", "model=r18_gem", "model.pretrained=phantom", "model.views=2",
       "model.input_size=[64,64]", "mining=easy", "mining.queries_per_epoch=16", "mining.remine_every=16", "mining.neg_pool=40",
       "mining.num_negatives=3", "train.epochs=1", "train.batch_size=4", "out=runs/mine", cwd=tmp_path)  # fmt: skip
    best = tmp_path / "runs" / "mine" / "best.pt"
    assert torch.load(best, weights_only=True)["config"]["views"] == 2  # describes at 0 and 180 degrees

    # the map straight from the video file: its figure reads the video, not a folder beside it
    r = cm("map", f"checkpoint={best}", "sequence=next_exploration.mp4", "mapping.n_skip=0",
           "mapping.min_matches=6", "matcher=sift", "out=map", cwd=tmp_path)  # fmt: skip
    assert (tmp_path / "map" / "map.npz").is_file() and (tmp_path / "map" / "map.png").is_file()

    r = cm("localize", f"checkpoint={best}", "map=map/map.npz", "sequence=next_exploration.mp4", "out=loc",
           cwd=tmp_path)  # fmt: skip
    assert "no reject images" in r.stderr and "no query frame has a region label" in r.stderr
    assert "frames of 160x128 are resized to the model's input 64x64: their aspect ratio changes" in r.stderr
    summary = json.loads((tmp_path / "loc" / "summary.json").read_text())  # strict JSON: no NaN
    assert summary["labelled_frames"] == 0 and summary["Bayes+R"]["pr_auc"] is None
    rows = list(csv.DictReader((tmp_path / "loc" / "frames.csv").open()))
    assert len(rows) == 20 and {r["label"] for r in rows} == {"unlabelled"}
    lo, hi = (int(v) for v in rows[0]["Bayes+R_map_frames"].split("-"))
    assert 0 <= lo <= hi < 100  # the matched node's frames of the mapped video

    cm("view", "dir=loc", cwd=tmp_path)
    assert (tmp_path / "loc" / "viewer.html").stat().st_size > 10_000
