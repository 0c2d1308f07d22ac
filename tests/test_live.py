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
import urllib.error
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


class _SlowLocalizer:
    """A localizer whose answer takes ``seconds`` (sleeping, as native matching does, frees the GIL)."""

    labels_now: list = []
    overlaps = True

    def __init__(self, seconds: float):
        self.seconds, self.seen = seconds, []

    def prepare(self, image: np.ndarray) -> None:
        return None

    def locate(self, index: int, desc: np.ndarray, image: np.ndarray, prepared=None):
        time.sleep(self.seconds)
        self.seen.append((index, float(desc[0])))
        return None, None, {}


def test_the_pipeline_describes_the_next_frame_while_this_one_is_localized(monkeypatch):
    def describe(model, image):  # as torch does, describing frees the GIL
        time.sleep(0.04)
        return np.array([float(image[0, 0, 0])])

    monkeypatch.setattr(live_module, "global_descriptors", describe)

    def frames(every):
        for k in range(0, 20, every):
            yield k, k / 10.0, np.full((8, 8, 3), k, np.uint8)

    c = {"every": 1, "realtime": False, "max_frames": None, "threads": None, "stall_timeout": 5.0,
         "allow_stretch": True}  # fmt: skip
    model = type("Model", (), {"input_size": None})()
    measured = {}
    for pipeline in (False, True):
        loc = _SlowLocalizer(0.04)
        source = StreamSource("fake", "folder", 10.0, 20, frames)
        run, dropped = live_module.run_stream({**c, "pipeline": pipeline}, model, source, loc, None, None, None)
        assert loc.seen == [(k, float(k)) for k in range(20)] and dropped == 0 and run.error is None
        measured[pipeline] = run.busy / run.records
    # describing (40 ms) and localizing (40 ms) one after the other: 80 ms a frame; overlapped: about 40
    assert measured[False] > 0.075 and measured[True] < 0.65 * measured[False], measured
    # stopped at max_frames, the frame described ahead is neither answered nor counted as dropped
    loc = _SlowLocalizer(0.01)
    c5 = {**c, "pipeline": True, "max_frames": 5}
    run, dropped = live_module.run_stream(c5, model, StreamSource("fake", "folder", 10.0, 20, frames), loc, None, None,
                                          None)  # fmt: skip
    assert run.records == 5 and dropped == 0 and [k for k, _ in loc.seen] == [0, 1, 2, 3, 4]


def _replayed(summary: dict, args: list[str], verifier: dict | None = None, evidence: bool = False):
    """A run's loop closures replayed from its own records (the inliers it measured, the descriptor scores it saw)
    at the ``loop.*`` settings it ran with (``evidence``: and its candidates' evidence)."""
    import yaml

    from colonmapper.conf import load_conf
    from colonmapper.localization import loop_settings, replay_loop_closures

    block = load_conf("live", "loop")
    block.update({k.removeprefix("loop."): yaml.safe_load(v) for k, v in (a.split("=", 1) for a in args)})
    measured = {(c[1], c[0]): c[2] for c in summary["loop_candidates"]}
    seen = {(c[0], c[1]): c[6] for c in summary["loop_candidates"]}

    # the scores of every node a frame checked: they hold its best scores, so the replay ranks as the run did
    def scores(frame: int, closed: int) -> np.ndarray:
        return np.array([seen.get((frame, j), -np.inf) for j in range(closed)])

    # a node the track predicted was checked once, as rank 0: what the replay may check besides it never passed
    inliers = lambda j, f: measured.get((j, f), 0)  # noqa: E731
    # the floors as the run resolved them (from mapping.min_matches where null)
    rule = {**loop_settings(block, 1), "min_matches": summary["loop_min_matches"],
            "track_matches": summary["loop_track_matches"]}  # fmt: skip
    edges, _, ev = replay_loop_closures(rule, summary["loop_steps"], scores, inliers, verifier)
    return (sorted(edges), ev) if evidence else sorted(edges)


def test_growing_the_map_matches_the_offline_mapper_and_closes_loops(ws, tmp_path):
    from colonmapper.evaluation import node_overlap
    from colonmapper.linking import save_verifier
    from colonmapper.localization import fit_loop_verifier

    out = tmp_path / "slam"
    plain = ["loop.min_gap=5", "loop.min_matches=10", "loop.candidates=2", "loop.frames=1", "loop.track_nodes=0",
             "loop.fill=0"]  # fmt: skip
    assert main(["live", "checkpoint=phantom", f"source={ws['e0']}", "every=1", "realtime=false", "mapping.n_skip=0",
                 "mapping.min_matches=6", *plain, f"out={out}", "device=cpu"]) == 0  # fmt: skip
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
    # one step a frame, each with the nodes closed when it was checked and the node it joined
    assert [s[0] for s in summary["loop_steps"]] == [r["frame"] for r in recs]
    assert {c[1] for c in summary["loop_candidates"]} and {c[5] for c in summary["loop_candidates"]} == {1, 2}
    assert summary["loop_verifier"] is None and all(isinstance(c[6], float) for c in summary["loop_candidates"])
    # the run's edges are a replay of its own checks (benchmarks/live.py scores other settings so)
    replayed, evidence = _replayed(summary, plain, evidence=True)
    assert replayed == sorted(loops)
    # a loop verifier fitted on this run's candidates (truth: the ground truth's node overlap), as
    # benchmarks/live.py fits one on training patients, then deciding a run with the track
    ov = node_overlap(grown, ws["e0"])
    truth = [bool(ov[a, b] >= 0.5) for b, a, *_ in evidence]
    assert 0 < sum(truth) < len(truth)
    verifier = save_verifier(fit_loop_verifier(evidence, truth), tmp_path / "loop_verifier.json")
    tracked = [*plain[:3], "loop.frames=2", "loop.track_nodes=6", "loop.track_radius=1", "loop.fill=2"]
    assert main(["live", "checkpoint=phantom", f"source={ws['e0']}", "every=1", "realtime=false", "mapping.n_skip=0",
                 "mapping.min_matches=6", *tracked, f"loop.verifier={verifier}", f"out={tmp_path / 'track'}",
                 "device=cpu"]) == 0  # fmt: skip
    t_summary = json.loads((tmp_path / "track" / "summary.json").read_text())
    t_loops = [tuple(e) for e in load_map(tmp_path / "track" / "map.npz").params["loop_closures"]]
    assert t_summary["loop_verifier"]["threshold"] == 0.5 and t_loops
    # the track: once a revisit is found, the old nodes it predicts are checked too (rank 0)
    first = min(s for s, (_, closed, joined) in enumerate(t_summary["loop_steps"]) if joined in {b for _, b in t_loops})
    tracked_checks = [c for c in t_summary["loop_candidates"] if c[5] == 0]
    assert tracked_checks and all(c[4] > first for c in tracked_checks)  # the track starts at the first revisit
    loaded = json.loads(verifier.read_text())
    assert _replayed(t_summary, tracked, loaded) == sorted(t_loops)
    assert _replayed(t_summary, tracked) != sorted(t_loops)  # the verifier decided, not the floors
    t_scores = loop_closure_scores(load_map(tmp_path / "track" / "map.npz"), t_loops, ws["e0"], min_gap=5)
    assert t_scores["precision"] >= 0.9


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


def test_ctrl_c_while_the_map_grows_stops_both_threads_and_keeps_the_map(ws, tmp_path):
    out = tmp_path / "grown"
    cmd = [sys.executable, "-m", "colonmapper.cli", "live", "checkpoint=phantom", f"source={ws['e0']}", "every=1",
           "source_fps=10", "mapping.n_skip=0", "mapping.min_matches=6", f"out={out}", "device=cpu"]  # fmt: skip
    from conftest import ctrl_c_default

    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=ctrl_c_default)
    partial, t0 = out / ".frames.jsonl.partial", time.monotonic()
    while not (partial.is_file() and len(partial.read_text().splitlines()) >= 40):  # a node or more closed
        assert p.poll() is None and time.monotonic() - t0 < 120, p.stderr.read()[-2000:] if p.poll() else "slow"
        time.sleep(0.1)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)  # the describer and reader threads do not keep it alive
    assert p.returncode == 130, err[-2000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["interrupted"] is True and 40 <= s["processed"] < 300 and s["nodes"] >= 1
    assert s["processed"] == len(records(out / "frames.jsonl")) and load_map(out / "map.npz").num_nodes == s["nodes"]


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


def _refused(url: str, headers: dict | None = None, data: bytes | None = None) -> int:
    """The HTTP status a request is answered with (an error status raises in urllib)."""
    try:
        urllib.request.urlopen(urllib.request.Request(url, data, headers or {}), timeout=10)
    except urllib.error.HTTPError as e:
        return e.code
    return 200


def test_the_live_page_serves_the_stream(ws, tmp_path):
    port, out = _free_port(), tmp_path / "page"
    cmd = [sys.executable, "-m", "colonmapper.cli", "live", "checkpoint=phantom", f"map={ws['map']}",
           f"source={ws['e1']}", "every=5", "source_fps=100", f"serve={port}", "linger=60", f"out={out}",
           "device=cpu"]  # fmt: skip
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        line = ""
        while "live page: http" not in line:  # the URL, with its token, on the console
            line = p.stderr.readline()
            assert line or p.poll() is None, "live ended without printing the page's URL"
            assert time.monotonic() < deadline
        url = line.split("live page: ")[1].strip()
        token = url.split("?token=")[1]
        assert url == f"http://127.0.0.1:{port}/?token={token}" and len(token) >= 24
        while not (out / "summary.json").is_file():
            assert p.poll() is None and time.monotonic() < deadline
            time.sleep(0.2)
        assert token not in "".join(f.read_text(errors="replace") for f in out.iterdir() if f.is_file())
        base, q = f"http://127.0.0.1:{port}", f"?token={token}"
        last = records(out / "frames.jsonl")[-1]
        state = json.loads(urllib.request.urlopen(f"{base}/state{q}", timeout=10).read())
        assert state["frame"] == last["frame"] and state["image"].startswith("data:image/jpeg;base64,")
        assert len(state["belief"]) == load_map(ws["map"]).num_nodes and state["labels"][0] != ""
        with urllib.request.urlopen(f"{base}/events{q}", timeout=10) as ev:
            head = [ev.readline().decode() for _ in range(2)]
        assert head[0] == "event: frame\n" and json.loads(head[1][len("data: ") :])["frame"] == last["frame"]
        page = urllib.request.urlopen(url, timeout=10).read().decode()
        assert "EventSource" in page and "http" not in page.split("<script>")[1]  # no internet assets
        # what another web page could send: no token, a wrong one, a rebinding Host, a foreign Origin
        assert _refused(f"{base}/state") == _refused(f"{base}/events?token=x") == 403
        assert _refused(f"{base}/state{q}", {"Host": f"evil.example:{port}"}) == 403
        assert _refused(f"{base}/state{q}", {"Origin": "http://evil.example"}) == 403
        assert _refused(f"{base}/state{q}", {"Origin": f"http://127.0.0.1:{port}"}) == 200  # its own page
        if CHROMIUM is None:
            pytest.skip("no Chromium here (apt-get install chromium): the page's script was not run")
        r = subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--virtual-time-budget=5000",
                            "--dump-dom", url], capture_output=True, text=True, timeout=120)  # fmt: skip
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
    derived = loop_settings({**block, "min_matches": None, "match_factor": 1.2, "track_factor": 0.8}, 10)
    kept = {k: v for k, v in block.items() if k not in ("match_factor", "track_factor")}
    assert derived == {**kept, "min_matches": 12, "track_matches": 8}  # both follow the node's own floor
    assert loop_settings({**block, "min_matches": 0}, 10)["min_matches"] == 0  # 0 is a setting, not "unset"
    assert loop_settings({**block, "min_matches": 25}, 10)["min_matches"] == 25


RULE = {"min_gap": 2, "min_matches": 10, "candidates": 2, "frames": 2, "track_nodes": 3, "track_radius": 1,
        "track_matches": 6, "track_frames": 1, "track_slope": -1.0, "fill": 2}  # fmt: skip


def test_a_frame_is_checked_against_the_best_old_scores_then_the_track():
    from colonmapper.localization import LoopCloser

    closer = LoopCloser(RULE)
    scores = np.array([0.2, 0.9, 0.5, 0.8, 0.95, 0.99])  # 6 nodes closed: 5 and 4 are too new (oldest 4)
    assert closer.candidates(scores, 6) == [(1, 1), (3, 2)]  # no revisit yet: no track
    assert closer.candidates(scores, 2) == []  # nothing old enough
    # node 5 revisited old node 3: node 7, 2 nodes on, is predicted at 1 (the withdrawal walks back), and 0 and 2
    closer.revisits = [(5, 3)]
    assert closer.candidates(np.r_[scores, 0.1], 7) == [(0, 0), (1, 0), (2, 0), (4, 1)]  # node 1 is checked once
    closer.revisits = [(6, 0), (7, 2)]  # a walk forward at 2 old nodes a node, capped at 1.5: node 9 at 2 + 2 x 1.5
    assert [a for a, r in closer.candidates(np.zeros(9), 9) if r == 0] == [4, 5, 6]
    closer.revisits = [(1, 0)]  # older than track_nodes: the track is lost
    assert closer.candidates(scores, 6) == [(1, 1), (3, 2)]


def test_a_node_revisits_where_enough_of_its_frames_pass_and_fills_the_nodes_between():
    from colonmapper.localization import LoopCloser

    closer = LoopCloser(RULE)
    # node 20: old node 4 passes in two frames (a revisit), old node 9 once (a chance match comes alone)
    closer.check(100, 0, [(4, 1), (9, 2)], {4: 30, 9: 50}.get)
    closer.check(101, 1, [(4, 1), (7, 2)], {4: 25, 7: 3}.get)
    assert closer.close(20) == [(4, 20)] and closer.revisits == [(20, 4)]
    assert [c[3] for c in closer.records] == [20] * 4  # each check records the node its frame joined
    # node 21 sees nothing; node 22 passes a predicted node once at the track's floor (6 < 7 inliers)
    closer.check(102, 2, closer.candidates(np.zeros(19), 21), lambda a: 0)
    assert closer.close(21) == []
    predicted = [(a, r) for a, r in closer.candidates(np.zeros(20), 22) if r == 0]
    assert predicted == [(1, 0), (2, 0), (3, 0)]  # 4 - 1 x 2 nodes on, and one either side
    closer.check(103, 3, predicted, {1: 0, 2: 7, 3: 5}.get)
    # node 21 lay between two revisits: it revisits the old node between theirs
    assert closer.close(22) == [(3, 21), (2, 22)]
    # too short to keep: its checks join none and decide nothing
    closer.check(104, 4, [(5, 1)], lambda a: 99)
    closer.check(105, 5, [(5, 1)], lambda a: 99)
    assert closer.close(None) == [] and closer.records[-1][3] is None and closer.revisits[-1] == (22, 2)


def test_a_bad_loop_setting_is_refused(tmp_path, ws, capsys):
    code = main(["live", "checkpoint=phantom", f"source={ws['e0']}", "loop.track_slope=3",
                 f"out={tmp_path / 'o'}", "device=cpu"])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "loop.track_slope" in err[0], err
    assert not (tmp_path / "o" / "frames.jsonl").exists()


def test_a_candidates_evidence_and_a_verifier_that_decides():
    from colonmapper.localization import LOOP_FEATURES, LoopCloser

    closer = LoopCloser(RULE)
    closer.revisits = [(18, 6)]  # node 20 is predicted at old node 4 (the withdrawal: 2 nodes back)
    # three frames of node 20: old node 4 predicted (rank 0) in each, old node 9 scored (rank 1) once
    closer.check(100, 0, [(4, 0), (9, 1)], {4: 12, 9: 40}.get, np.arange(30) / 30)
    closer.check(101, 1, [(4, 0)], {4: 8}.get, np.arange(30) / 30)
    closer.check(102, 2, [(4, 0)], {4: 3}.get, np.arange(30) / 30)
    f = {a: dict(zip(LOOP_FEATURES, v)) for a, v in closer.candidate_features(20, closer.open).items()}
    assert f[4]["inliers_best"] == pytest.approx(np.log1p(12)) and f[4]["inliers_second"] == pytest.approx(np.log1p(8))
    assert f[4]["passes"] == pytest.approx(np.log1p(1)) and f[4]["passes_floor"] == pytest.approx(np.log1p(2))
    assert (f[4]["share"], f[4]["predicted"], f[4]["track_distance"], f[4]["tracking"]) == (1.0, 1.0, 0.0, 1.0)
    assert f[4]["rank"] == pytest.approx(np.log1p(3)) and f[4]["score"] == pytest.approx(4 / 30, abs=1e-6)
    assert f[9]["share"] == pytest.approx(1 / 3) and f[9]["rank"] == pytest.approx(np.log1p(1))
    assert f[9]["track_distance"] == 5 and f[9]["size"] == pytest.approx(np.log1p(3))
    # the floors: old node 9 passed in one frame of the two needed; 4 passed its track floor (6) twice (and node 19,
    # between two revisits, is filled in)
    assert closer.close(20) == [(5, 19), (4, 20)]
    # a verifier that weighs only the best inliers: 9's 40 beat 4's 12 (its threshold: both clear it)
    n = len(LOOP_FEATURES)
    verifier = {"mean": [0.0] * n, "scale": [1.0] * n, "coef": [1.0] + [0.0] * (n - 1), "intercept": -3.0,
                "threshold": 0.5}  # fmt: skip
    closer = LoopCloser(RULE, verifier)
    closer.check(100, 0, [(4, 1), (9, 2)], {4: 12, 9: 40}.get)
    assert closer.close(20) == [(9, 20)]
    p9 = 1 / (1 + np.exp(3 - np.log1p(40)))
    assert [e[:2] for e in closer.evidence] == [(20, 4), (20, 9)] and closer.evidence[1][3] == pytest.approx(p9)
    closer.verifier = {**verifier, "threshold": 0.99}  # neither reaches it: no revisit
    closer.check(101, 1, [(4, 1), (9, 2)], {4: 12, 9: 40}.get)
    assert closer.close(21) == []


def test_a_loop_verifier_file_is_checked_before_any_work(tmp_path, ws, capsys):
    from colonmapper.linking import save_verifier
    from colonmapper.localization import LOOP_FEATURES, fit_loop_verifier, load_loop_verifier

    rng = np.random.default_rng(0)
    evidence = [(20, a, list(rng.normal(size=len(LOOP_FEATURES)) + (a % 2)), None) for a in range(40)]
    v = fit_loop_verifier(evidence, [a % 2 == 1 for a in range(40)])
    path = save_verifier(v, tmp_path / "v.json")
    assert load_loop_verifier(path)["coef"] == v["coef"] and v["format"] == "colonmapper-loop-verifier"
    link_like = save_verifier({**v, "format": "colonmapper-link-verifier"}, tmp_path / "link.json")
    for name, message in ((tmp_path / "none.json", "loop verifier not found"), (link_like, "not a loop verifier")):
        code = main(["live", "checkpoint=phantom", f"source={ws['e0']}", f"loop.verifier={name}",
                     f"out={tmp_path / 'o'}", "device=cpu"])  # fmt: skip
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and message in err[0] and str(name) in err[0], err
    code = main(["live", "checkpoint=phantom", f"source={ws['e1']}", f"map={ws['map']}", f"loop.verifier={path}",
                 "device=cpu"])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "leave map= out" in err[0], err
    assert not (tmp_path / "o").exists()
    # fitted with another model: the run goes on, and says so
    other = save_verifier({**v, "fitted_on": {**v["fitted_on"], "checkpoint_fingerprint": "another"}}, tmp_path / "x")
    assert main(["live", "checkpoint=phantom", f"source={ws['e0']}", f"loop.verifier={other}", "max_frames=3",
                 "realtime=false", f"out={tmp_path / 'o'}", "device=cpu"]) == 0  # fmt: skip
    assert "fitted with another checkpoint" in capsys.readouterr().err


def test_the_shipped_loop_verifier_is_fitted_on_training_patients_for_the_shipped_backbone():
    from colonmapper.conf import load_conf
    from colonmapper.localization import load_loop_verifier
    from colonmapper.models import open_describer

    v = load_loop_verifier("phantom")
    cohort = load_conf("suite", "cohort")
    held_out = set(cohort["test_seeds"]) | set(cohort["val_seeds"]) | {452, 453}  # benchmarks/live.py's val too
    assert v["fitted_on"]["patients"] and not set(v["fitted_on"]["patients"]) & held_out
    assert v["fitted_on"]["checkpoint_fingerprint"] == open_describer("phantom", "cpu").fingerprint
    assert 0 < v["threshold"] < 1 and v["fitted_on"]["mapping_min_matches"] == cohort["min_matches"]


def test_a_loop_verifier_with_nan_coefficients_or_a_zero_scale_is_refused(tmp_path):
    """No loop closure could pass such a verifier: it is one line when live opens it, not a run without closures."""
    from colonmapper.localization import load_loop_verifier

    v = load_loop_verifier("phantom")
    for edit, message in (({"coef": [float("nan")] + v["coef"][1:]}, "finite numbers"),
                          ({"scale": [0.0] + v["scale"][1:]}, "scale is 0")):  # fmt: skip
        path = tmp_path / "v.json"
        path.write_text(json.dumps({**v, **edit}))
        with pytest.raises(ColonMapperError, match=message):
            load_loop_verifier(path)


def test_a_page_on_another_address_says_it_is_reachable_from_the_network(caplog, capsys):
    from colonmapper.local_pages import PageGuard, check_host

    guard = PageGuard("0.0.0.0", 8000)
    with caplog.at_level("WARNING"):
        guard.announce("live page")
    assert f"http://0.0.0.0:8000/?token={guard.token}" in capsys.readouterr().err
    assert "reachable from the network" in caplog.text and guard.token not in caplog.text  # never into a log
    caplog.clear()
    PageGuard("127.0.0.1", 8000).announce("live page")
    assert "reachable" not in caplog.text
    with pytest.raises(ColonMapperError, match="serve_host='http://x': expected an address"):
        check_host("http://x", "serve_host")
