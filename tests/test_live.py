"""``colonmapper live``: a stream localized as it plays equals the offline localize frame for frame, is paced by the
source, drops (never queues) frames when behind, grows a map with loop closures, serves a live page, and answers bad
input with one line."""

from __future__ import annotations

import csv
import importlib
import json
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import cv2
import numpy as np
import pytest

from colonmapper.cli import main
from colonmapper.errors import ColonMapperError
from colonmapper.evaluation import loop_closure_scores
from colonmapper.localization.live import FrameSlot, StreamSource, live
from colonmapper.mapping import load_map

# the module (the package exports its step function under the same name)
live_module = importlib.import_module("colonmapper.localization.live")

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")


@pytest.fixture(scope="module")
def ws(tiny_phantom, tmp_path_factory):
    """A map of exploration 0's withdrawal by the shipped backbone, and what localizes in it."""
    d = tmp_path_factory.mktemp("live")
    e0, e1 = tiny_phantom / "exploration_00", tiny_phantom / "exploration_01"
    assert main(["map", "checkpoint=phantom", f"sequence={e0}", "frames=150:300", "mapping.n_skip=0",
                 "mapping.min_matches=6", f"out={d / 'map'}", "device=cpu"]) == 0  # fmt: skip
    return {"dir": d, "map": d / "map" / "map.npz", "e0": e0, "e1": e1, "reject": tiny_phantom / "reject"}


def records(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_live_without_drops_equals_offline_localize_frame_for_frame(ws):
    d = ws["dir"]
    assert main(["localize", "checkpoint=phantom", f"map={ws['map']}", f"sequence={ws['e1']}", "frames=::5",
                 f"reject={ws['reject']}", f"out={d / 'offline'}", "device=cpu"]) == 0  # fmt: skip
    assert main(["live", "checkpoint=phantom", f"map={ws['map']}", f"source={ws['e1']}", "every=5", "realtime=false",
                 f"reject={ws['reject']}", f"out={d / 'online'}", "device=cpu"]) == 0  # fmt: skip
    offline = list(csv.DictReader((d / "offline" / "frames.csv").open()))
    online = records(d / "online" / "frames.jsonl")
    assert len(online) == len(offline) == 60
    for a, b in zip(online, offline):
        assert a["frame"] == int(b["frame"])
        assert a["node"] == int(b["Bayes+R_node"]) and a["accepted"] == bool(int(b["Bayes+R_accepted"]))
        assert a["rejected"] == bool(int(b["rejected"]))
        assert a["p_sum"] == pytest.approx(float(b["Bayes+R_score"]), abs=2e-4)
    summary = json.loads((d / "online" / "summary.json").read_text())
    assert summary["dropped"] == 0 and summary["processed"] == 60 and summary["realtime_factor"] > 0
    assert {r["region"] for r in online} <= {"cecum", "ascending", "transverse", "descending", "sigmoid", "rectum",
                                             "retroflexure", "none"}  # fmt: skip


def test_a_file_plays_at_its_rate(ws, tmp_path):
    out = tmp_path / "paced"
    t0 = time.monotonic()
    s = live(str(ws["e1"]), out, {"checkpoint": "phantom", "map": str(ws["map"]), "every": 5, "realtime": True,
                                  "source_fps": 25.0, "max_frames": 8, "device": "cpu"})  # fmt: skip
    wall = time.monotonic() - t0
    recs = records(out / "frames.jsonl")
    # frame k*5 is due k*5/25 s after the first: 8 frames span 1.4 s of video, and none is answered before it is due
    assert [r["frame"] for r in recs] == list(range(0, 40, 5))
    assert [r["capture_s"] - recs[0]["capture_s"] for r in recs] == pytest.approx([k * 0.2 for k in range(8)], abs=0.02)
    assert all(r["answer_s"] >= r["capture_s"] for r in recs)
    assert wall >= 1.4 and s["dropped"] == 0 and s["latency_ms"]["p95"] < 1000


def test_behind_the_source_frames_are_dropped_not_queued(ws, tmp_path, caplog):
    out = tmp_path / "behind"
    s = live(str(ws["e1"]), out, {"checkpoint": "phantom", "map": str(ws["map"]), "every": 1, "realtime": True,
                                  "source_fps": 3000.0, "device": "cpu"})  # fmt: skip
    assert "of due frames were dropped" in caplog.text  # said on the console, not only in summary.json
    frames = [r["frame"] for r in records(out / "frames.jsonl")]
    # 300 frames due in 0.1 s: most are dropped; each answered frame is the newest, so the skipped ones are the drops
    assert s["due"] == 300 and s["processed"] + s["dropped"] == 300 and s["dropped"] > 150
    assert all(b > a for a, b in zip(frames, frames[1:]))
    assert sum(b - a - 1 for a, b in zip(frames, frames[1:])) + frames[0] + (299 - frames[-1]) == s["dropped"]
    assert s["drop_rate"] == pytest.approx(s["dropped"] / 300)


def test_the_slot_holds_one_frame():
    slot, stop = FrameSlot(), __import__("threading").Event()
    for k in range(5):
        slot.put(live_module.StreamFrame(k, 0.0, np.zeros(1)), wait=False, stop=stop)
    assert slot.dropped == 4 and slot.get(1.0, "s").index == 4
    slot.finish()
    assert slot.get(1.0, "s") is None


def test_growing_the_map_matches_the_offline_mapper_and_closes_loops(ws, tmp_path):
    out = tmp_path / "slam"
    assert main(["live", "checkpoint=phantom", f"source={ws['e0']}", "every=1", "realtime=false", "mapping.n_skip=0",
                 "mapping.min_matches=6", "loop.min_gap=5", "loop.min_matches=10", "loop.candidates=0", "loop.run=1",
                 "loop.window=1", "loop.radius=0", f"out={out}", "device=cpu"]) == 0  # fmt: skip
    grown = load_map(out / "map.npz")
    assert main(["map", "checkpoint=phantom", f"sequence={ws['e0']}", "mapping.n_skip=0", "mapping.min_matches=6",
                 f"out={tmp_path / 'offline'}", "device=cpu"]) == 0  # fmt: skip
    offline = load_map(tmp_path / "offline" / "map.npz")
    # the same node rules on the same frames: the same nodes, image for image
    assert np.array_equal(grown.node_ptr, offline.node_ptr)
    assert np.array_equal(grown.image_frames, offline.image_frames)
    assert np.allclose(grown.image_desc, offline.image_desc, atol=1e-5)
    loops = [tuple(e) for e in grown.params["loop_closures"]]
    path = {(i, i + 1) for i in range(grown.num_nodes - 1)}
    assert {tuple(e) for e in grown.edges.tolist()} == path | set(loops)
    assert loops and all(b - a >= 5 for a, b in loops)  # the withdrawal passes the entry's places again
    scores = loop_closure_scores(grown, loops, ws["e0"], min_gap=5)
    assert scores["precision"] >= 0.9 and scores["recall"] > 0
    recs = records(out / "frames.jsonl")
    summary = json.loads((out / "summary.json").read_text())
    # the node open at the end closes after the last answer
    assert recs[0]["node"] is None and recs[-1]["nodes"] <= summary["nodes"] == grown.num_nodes
    assert sum(r["loop"] is not None for r in recs) >= len(loops)
    # the recorded checks give the run's own edges back (other settings are scored from them without a rerun)
    from colonmapper.localization import loop_edges

    assert loop_edges(summary["loop_candidates"], 10, 1, 1, 0) == sorted(loops)
    # more candidates and a run of frames: the checks of rank 0 are the filter's answers, the one-candidate run's
    # checks; the map's loops are what its records give at its settings
    wide = ["loop.candidates=2", "loop.run=2", "loop.window=3", "loop.radius=1"]
    assert main(["live", "checkpoint=phantom", f"source={ws['e0']}", "every=1", "realtime=false", "mapping.n_skip=0",
                 "mapping.min_matches=6", "loop.min_gap=5", "loop.min_matches=10", *wide, f"out={tmp_path / 'wide'}",
                 "device=cpu"]) == 0  # fmt: skip
    checks = json.loads((tmp_path / "wide" / "summary.json").read_text())["loop_candidates"]
    assert [c[:3] + c[4:] for c in checks if c[5] == 0] == [c[:3] + c[4:] for c in summary["loop_candidates"]]
    assert {c[5] for c in checks} == {0, 1, 2} and len(checks) > 2 * len(summary["loop_candidates"])
    wide_loops = [tuple(e) for e in load_map(tmp_path / "wide" / "map.npz").params["loop_closures"]]
    assert loop_edges(checks, 10, 2, 3, 1) == sorted(wide_loops) and wide_loops


def _video(frames: list[Path], path: Path, fourcc: str = "mp4v", fps: float = 50.0) -> Path:
    first = cv2.imread(str(frames[0]))
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (first.shape[1], first.shape[0]))
    for f in frames:
        w.write(cv2.imread(str(f)))
    w.release()
    return path


def _frames(seq: Path, lo: int, hi: int) -> list[Path]:
    return [seq / f"{k:04d}_color.png" for k in range(lo, hi)]


def test_ctrl_c_writes_the_summary(ws, tmp_path):
    cmd = [sys.executable, "-m", "colonmapper.cli", "live", "checkpoint=phantom", f"map={ws['map']}",
           f"source={ws['e1']}", "every=1", "source_fps=10", "device=cpu"]  # fmt: skip
    from conftest import ctrl_c_default

    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=ctrl_c_default)
    first = json.loads(p.stdout.readline())  # one frame answered: the stream runs
    p.send_signal(signal.SIGINT)
    rest, err = p.communicate(timeout=60)
    lines = [json.loads(line) for line in rest.splitlines()]
    assert p.returncode == 130, err[-2000:]
    assert first["frame"] == 0 and "summary" in lines[-1]
    s = lines[-1]["summary"]
    assert s["interrupted"] is True and s["processed"] == 1 + len(lines) - 1 and s["processed"] < 300


@pytest.mark.parametrize(
    "make, args, message",
    [
        (lambda d, ws: d / "nothing.mp4", [], "source not found"),
        (lambda d, ws: "9", [], "camera 9: cannot be opened"),
        (lambda d, ws: ws["e1"], ["every=0"], "every=0: expected an integer >= 1"),
        (lambda d, ws: ws["e1"], ["serve=70000"], "serve=70000"),
    ],
)
def test_bad_input_is_one_line(ws, tmp_path, capsys, make, args, message):
    src = make(tmp_path, ws)
    assert main(["live", "checkpoint=phantom", f"map={ws['map']}", f"source={src}", *args, "device=cpu"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err


def test_a_video_that_ends_early_and_frames_that_change_size(ws, tmp_path, capsys):
    avi = _video(_frames(ws["e1"], 0, 40), tmp_path / "clip.avi", "MJPG")
    data = avi.read_bytes()
    avi.write_bytes(data[: len(data) // 2])  # the header still declares 40 frames
    assert main(["live", "checkpoint=phantom", f"map={ws['map']}", f"source={avi}", "every=1", "realtime=false",
                 "device=cpu"]) == 2  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "the video ends early" in err and str(avi) in err

    folder = tmp_path / "sizes"
    folder.mkdir()
    for k, f in enumerate(_frames(ws["e1"], 0, 6)):
        img = cv2.imread(str(f))
        cv2.imwrite(str(folder / f"{k:03d}.png"), img if k < 4 else cv2.resize(img, (96, 96)))
    assert main(["live", "checkpoint=phantom", f"map={ws['map']}", f"source={folder}", "every=1", "realtime=false",
                 "device=cpu"]) == 2  # fmt: skip
    assert "differs from the sequence's (128x128)" in capsys.readouterr().err

    wide = tmp_path / "wide"
    wide.mkdir()
    for k, f in enumerate(_frames(ws["e1"], 0, 3)):
        cv2.imwrite(str(wide / f"{k:03d}.png"), cv2.resize(cv2.imread(str(f)), (256, 128)))
    assert main(["live", "checkpoint=phantom", f"map={ws['map']}", f"source={wide}", "device=cpu"]) == 2
    assert "allow_stretch=true" in capsys.readouterr().err


def test_a_run_that_fails_at_its_first_frame_leaves_the_previous_run_whole(ws, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["live", "checkpoint=phantom", f"map={ws['map']}", f"source={ws['e1']}", "every=50", "realtime=false",
                 f"out={out}", "device=cpu"]) == 0  # fmt: skip
    before = {n: (out / n).read_bytes() for n in ("frames.jsonl", "summary.json")}
    assert len(before["frames.jsonl"].splitlines()) == 6  # the tiny phantom: 300 frames, 1 of 50
    wide = tmp_path / "wide"
    wide.mkdir()
    for k, f in enumerate(_frames(ws["e1"], 0, 3)):
        cv2.imwrite(str(wide / f"{k:03d}.png"), cv2.resize(cv2.imread(str(f)), (256, 128)))
    assert main(["live", "checkpoint=phantom", f"map={ws['map']}", f"source={wide}", f"out={out}", "overwrite=true",
                 "device=cpu"]) == 2  # fmt: skip
    assert "allow_stretch=true" in capsys.readouterr().err
    assert {n: (out / n).read_bytes() for n in ("frames.jsonl", "summary.json")} == before
    assert not [p.name for p in out.iterdir() if p.name.startswith(".frames")]  # no partial file left


def test_a_stalled_source_and_a_map_of_another_model(ws, tmp_path, monkeypatch):
    def stalling(every):
        yield 0, 0.0, np.zeros((128, 128, 3), np.uint8)
        time.sleep(3)
        yield 1, 0.02, np.zeros((128, 128, 3), np.uint8)

    monkeypatch.setattr(live_module, "open_source", lambda *a: StreamSource("pipe", "camera", 50.0, None, stalling))
    with pytest.raises(ColonMapperError, match="pipe: no frame for 0.5 s: the source stalled"):
        live("pipe", tmp_path / "stall", {"checkpoint": "phantom", "map": str(ws["map"]), "stall_timeout": 0.5,
                                           "device": "cpu"})  # fmt: skip
    s = json.loads((tmp_path / "stall" / "summary.json").read_text())  # the summary is still written
    assert s["processed"] == 1 and "stalled" in s["error"]
    monkeypatch.undo()
    with pytest.raises(ColonMapperError, match="map was built with descriptor model"):
        live(str(ws["e1"]), None, {"checkpoint": "phantom_v2", "map": str(ws["map"]), "device": "cpu"}, emit=print)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_the_live_page_serves_the_stream(ws, tmp_path):
    port, out = _free_port(), tmp_path / "page"
    cmd = [sys.executable, "-m", "colonmapper.cli", "live", "checkpoint=phantom", f"map={ws['map']}",
           f"source={ws['e1']}", "every=5", "source_fps=100", f"serve={port}", "linger=60", f"out={out}",
           "device=cpu"]  # fmt: skip
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not (out / "summary.json").is_file():
            assert p.poll() is None and time.monotonic() < deadline, p.stderr.read() if p.poll() is not None else ""
            time.sleep(0.2)
        last = records(out / "frames.jsonl")[-1]
        state = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/state", timeout=10).read())
        assert state["frame"] == last["frame"] and state["image"].startswith("data:image/jpeg;base64,")
        assert len(state["belief"]) == load_map(ws["map"]).num_nodes and state["labels"][0] != ""
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/events", timeout=10) as ev:
            head = [ev.readline().decode() for _ in range(2)]
        assert head[0] == "event: frame\n" and json.loads(head[1][len("data: ") :])["frame"] == last["frame"]
        page = urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10).read().decode()
        assert "EventSource" in page and "http" not in page.split("<script>")[1]  # no internet assets
        if CHROMIUM is None:
            pytest.skip("no Chromium here (apt-get install chromium): the page's script was not run")
        r = subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--virtual-time-budget=5000",
                            "--dump-dom", f"http://127.0.0.1:{port}/"], capture_output=True, text=True, timeout=120)  # fmt: skip
        dom = r.stdout
        assert f'<b id="frame-no">{last["frame"]}</b>' in dom, dom[-3000:]
        assert f'<b id="region">{last["region"]}</b>' in dom and "stream ended" in dom
    finally:
        p.terminate()
        p.wait(timeout=30)


def test_threads_sets_torch_for_the_run_and_restores_it(ws, tmp_path, monkeypatch):
    import torch

    before = torch.get_num_threads()
    seen = []
    real = live_module.global_descriptors
    monkeypatch.setattr(
        live_module, "global_descriptors", lambda m, img: (seen.append(torch.get_num_threads()), real(m, img))[1]
    )
    s = live(str(ws["e1"]), None, {"checkpoint": "phantom", "map": str(ws["map"]), "every": 100, "realtime": False,
                                   "device": "cpu", "threads": 1})  # fmt: skip
    assert s["processed"] == 3 and seen == [1, 1, 1]  # every frame described on one thread
    assert torch.get_num_threads() == before


def test_loop_min_matches_is_taken_as_given_and_derived_only_when_null():
    from colonmapper.conf import load_conf
    from colonmapper.localization.live import loop_settings

    block = load_conf("live", "loop")
    derived = loop_settings({**block, "min_matches": None, "match_factor": 1.2}, 10)
    assert derived == {**{k: v for k, v in block.items() if k != "match_factor"}, "min_matches": 12}
    assert loop_settings({**block, "min_matches": 0}, 10)["min_matches"] == 0  # 0 is a setting, not "unset"
    assert loop_settings({**block, "min_matches": 25}, 10)["min_matches"] == 25


def test_revisit_candidates_are_the_confident_answer_then_the_best_old_nodes():
    from colonmapper.localization.online import revisit_candidates

    scores = np.array([0.2, 0.9, 0.5, 0.8, 0.95, 0.99])  # nodes 4 and 5 are too new to be revisits (oldest 4)
    assert revisit_candidates(scores, 2, 4, 0) == [(2, 0)]  # the filter's answer alone: the paper's rule
    assert revisit_candidates(scores, 2, 4, 2) == [(2, 0), (1, 1), (3, 2)]
    assert revisit_candidates(scores, 1, 4, 2) == [(1, 0), (3, 1), (2, 2)]  # the answer is not checked twice
    assert revisit_candidates(scores, None, 4, 2) == [(1, 1), (3, 2)]  # no confident answer: the best old scores
    assert revisit_candidates(scores, 5, 4, 0) == []  # an answer among the new nodes is no revisit
    assert revisit_candidates(scores, 2, 0, 3) == []


def test_a_revisit_needs_a_run_of_frames_meeting_neighbouring_old_places():
    from colonmapper.localization.online import confirmed_nodes, loop_edges

    # [frame, old node, inliers, the node it joined, step, rank]: steps 0-2 meet old nodes 3, 4, 4 (a revisit walked
    # in order); step 5 meets node 20 alone (a chance match); step 6 fails the inlier floor
    checks = [[0, 3, 30, 40, 0, 0], [1, 4, 25, 40, 1, 0], [2, 4, 40, 41, 2, 1], [5, 20, 50, 42, 5, 0],
              [6, 21, 5, 42, 6, 0]]  # fmt: skip
    assert confirmed_nodes(checks, 2, 10, 1, 1, 0) == {4}  # one check: the old rule
    assert confirmed_nodes(checks, 2, 10, 3, 3, 1) == {4}  # three steps within one node of each other
    assert confirmed_nodes(checks, 2, 10, 3, 3, 0) == set()  # node 3 is not node 4 at radius 0
    assert confirmed_nodes(checks, 2, 35, 2, 3, 1) == set()  # at 35 inliers only step 2 passes
    assert loop_edges(checks, 10, 1, 1, 0) == [(3, 40), (4, 40), (4, 41), (20, 42)]
    assert loop_edges(checks, 10, 1, 1, 0, candidates=0) == [(3, 40), (4, 40), (20, 42)]  # the filter's answers
    assert loop_edges(checks, 10, 2, 3, 1) == [(4, 40), (4, 41)]  # the lone match is gone
    assert loop_edges([[0, 3, 30, None, 0, 0], [1, 3, 30, None, 1, 0]], 10, 2, 2, 0) == []  # joined none: no edge


def test_a_run_longer_than_its_window_is_refused(tmp_path, ws, capsys):
    code = main(["live", "checkpoint=phantom", f"source={ws['e0']}", "loop.run=3", "loop.window=2",
                 f"out={tmp_path / 'o'}", "device=cpu"])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "loop.run=3 > loop.window=2" in err[0], err
    assert not (tmp_path / "o" / "frames.jsonl").exists()
