"""``colonmapper live``: localize a video stream as it plays, and optionally grow the map while localizing.

A reader thread plays the source (a video file at its own rate, a frame folder at ``fps``, or a camera as it
delivers) and hands every ``every``-th frame to the localizer through a one-frame slot: a frame still waiting when
the next due one arrives is dropped, never queued, so the answer is always about the newest frame. With
``realtime=false`` the reader waits for the localizer instead (nothing is dropped, and the answers equal the
offline ``localize`` on the same frames).

Without a map, the node rules run on the stream (topological SLAM): each frame is localized against the nodes built
so far, and a confident answer at a node at least ``loop.min_gap`` nodes older, confirmed by the local-feature
matcher against one of that node's keyframes, is a revisit: a loop-closure edge from the node the camera is in to it.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import cv2
import numpy as np

from colonmapper.conf import load_conf
from colonmapper.data import load_frame_labels, open_sequence, resolve_mask
from colonmapper.errors import ColonMapperError
from colonmapper.mapping import (
    MapBuilder,
    MapperConfig,
    assemble_map,
    build_matcher,
    load_map,
    matcher_threshold,
    node_labels_by_majority,
)
from colonmapper.models import (
    aspect_differs,
    describe_array,
    describe_frame,
    describer_device,
    open_describer,
)
from colonmapper.outputs import prepare_output_dir, write_json_atomic
from colonmapper.schema import compose_conf
from colonmapper.thresholds import filter_params, resolve_thresholds

from .bayes import FILTER_DEFAULTS, BayesFilter, initial_belief
from .live_page import LivePage

logger = logging.getLogger(__name__)

_DEFAULTS = load_conf("live")  # the command's defaults (conf/live.yaml), the one source of these


@dataclass
class StreamFrame:
    index: int  # the frame's number in the source (a frame folder's id, a video's frame number)
    capture: float  # monotonic seconds at which it was captured (a played file: when it was due)
    image: np.ndarray


class FrameSlot:
    """One frame between the reader and the localizer: never a queue that grows.

    ``put(wait=False)`` replaces a frame not yet taken (counted in ``dropped``); ``wait=True`` blocks until it is.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._frame: StreamFrame | None = None
        self._done = False
        self._error: BaseException | None = None
        self.dropped = 0

    def put(self, frame: StreamFrame, wait: bool, stop: threading.Event) -> None:
        with self._cond:
            while wait and self._frame is not None and not stop.is_set():
                self._cond.wait(0.05)
            if self._frame is not None:
                self.dropped += 1
            self._frame = frame
            self._cond.notify_all()

    def finish(self, error: BaseException | None = None) -> None:
        with self._cond:
            self._done, self._error = True, error
            self._cond.notify_all()

    def get(self, timeout: float, source: str) -> StreamFrame | None:
        """The next frame; None at the end of the stream; the reader's error once its frames are taken."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._frame is None and not self._done:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise ColonMapperError(f"{source}: no frame for {timeout:g} s: the source stalled (stall_timeout)")
                self._cond.wait(left)
            if self._frame is not None:
                frame, self._frame = self._frame, None
                self._cond.notify_all()
                return frame
            if self._error is not None:
                raise self._error
            return None


@dataclass
class StreamSource:
    """Where frames come from: ``frames(every)`` yields ``(index, offset_s, rgb)`` of the due frames, ``offset_s``
    the frame's time in the stream (None for a camera, whose frames arrive when they are captured)."""

    name: str
    kind: str  # video | folder | camera
    fps: float
    total: int | None  # frames in the source (None: a camera)
    frames: Callable[[int], Iterator[tuple[int, float | None, np.ndarray]]]
    sequence: object = None  # the opened sequence of a file or folder (the map records its paths)
    labels: dict[int, str] = field(default_factory=dict)


def open_source(
    source: str | int, fps: float | None = None, format: str = "auto", folder_fps: float = _DEFAULTS["folder_fps"]
) -> StreamSource:
    """A video file, a frame folder (any format ``open_sequence`` reads) or a camera index (an integer); ``fps``
    overrides its rate, ``folder_fps`` is the rate of a folder (which carries none) or of a video that says none."""
    text = str(source)
    if text.isdigit() and not Path(text).exists():
        return _open_camera(int(text), fps)
    path = Path(text)
    if not path.exists():
        raise ColonMapperError(f"{path}: source not found (a video file, a frame folder or a camera index)")
    seq = open_sequence(path, format=format)
    n = len(seq)
    if seq.format == "video":
        cap = cv2.VideoCapture(str(path))
        own = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        cap.release()
        rate = fps or (own if own > 0 else float(folder_fps))
    elif seq.format == "phantom" and (path / "phantom.json").is_file():  # the phantom records its frame rate
        rate = fps or float(json.loads((path / "phantom.json").read_text())["spec"]["fps"])
    else:
        rate = fps or float(folder_fps)
        if fps is None:
            logger.info("%s: a frame folder has no rate of its own: played at %g fps (source_fps=...)", path, rate)

    def frames(every: int) -> Iterator[tuple[int, float | None, np.ndarray]]:
        for pos in range(0, n, every):
            fid = int(seq.frame_ids[pos])
            try:
                image = seq.read(fid)
            except ColonMapperError as e:
                if seq.format == "video":
                    raise ColonMapperError(
                        f"{path}: the video ends early: frame {fid} of the {n} it declares cannot be read"
                    ) from None
                raise e
            yield fid, pos / rate, image

    return StreamSource(
        str(path), "video" if seq.format == "video" else "folder", rate, n, frames, seq, seq.labels() or {}
    )


def _open_camera(index: int, fps: float | None) -> StreamSource:
    cap = cv2.VideoCapture(index)
    if not cap.isOpened():
        raise ColonMapperError(f"camera {index}: cannot be opened (is it connected, and free?)")
    rate = fps or float(cap.get(cv2.CAP_PROP_FPS) or 0.0) or 30.0

    def frames(every: int) -> Iterator[tuple[int, float | None, np.ndarray]]:
        k = 0
        try:
            while True:
                ok, img = cap.read()
                if not ok:
                    raise ColonMapperError(f"camera {index}: no frame (disconnected or stalled)")
                if k % every == 0:
                    yield k, None, cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
                k += 1
        finally:
            cap.release()

    return StreamSource(f"camera {index}", "camera", rate, None, frames)


def play(source: StreamSource, every: int, realtime: bool, slot: FrameSlot, stop: threading.Event) -> None:
    """The reader thread: due frames into the slot at the source's pace (or as fast as taken)."""
    try:
        start = None
        for index, offset, image in source.frames(every):
            if stop.is_set():
                break
            now = time.monotonic()
            if start is None:
                start = now - (offset or 0.0)
            if realtime and offset is not None:
                if start + offset > now:
                    stop.wait(start + offset - now)
                capture = start + offset
            else:
                capture = time.monotonic()
            slot.put(StreamFrame(index, capture, image), wait=not realtime, stop=stop)
        slot.finish()
    except BaseException as e:  # handed to the localizer, which reports it
        slot.finish(e)


def check_frame(image: np.ndarray, first: tuple[int, int] | None, input_size, source: str, index: int, stretch: bool):
    """The stream's frames keep one size, and (unless ``stretch``) the model's aspect ratio."""
    h, w = image.shape[:2]
    if first is not None and (h, w) != first:
        raise ColonMapperError(
            f"{source} frame {index}: size {w}x{h} differs from the stream's first frame ({first[1]}x{first[0]})"
        )
    if first is None and input_size is not None and not stretch and aspect_differs((h, w), input_size):
        mh, mw = (int(v) for v in input_size)
        raise ColonMapperError(
            f"{source}: frames of {w}x{h} do not have the aspect ratio of the model's input ({mw}x{mh}); they "
            f"would be stretched (allow_stretch=true accepts that, or export the model at the frames' shape)"
        )
    return (h, w)


def loop_settings(loop_conf: dict, node_matches: int) -> dict:
    """The loop-closure settings the online mapper takes from conf/live.yaml's ``loop`` block: ``min_matches`` as
    given (0 included), or with null ``match_factor`` x the inliers a node's next image needs."""
    loop = {k: v for k, v in loop_conf.items() if k != "match_factor"}
    if loop["min_matches"] is None:
        loop["min_matches"] = round(float(loop_conf["match_factor"]) * node_matches)
    return loop


class OnlineMapper:
    """The node rules on the stream, the Bayes filter over the nodes closed so far, and verified loop closures."""

    def __init__(self, matcher, config: MapperConfig, reject_desc, params: dict, labels: dict, loop: dict):
        self.builder = MapBuilder(matcher, config, keep_keyframes=True)
        self.matcher, self.config, self.reject_desc, self.params = matcher, config, reject_desc, params
        self.labels, self.min_gap, self.loop_matches = labels, int(loop["min_gap"]), int(loop["min_matches"])
        self.filter: BayesFilter | None = None
        self.node_labels: list[str] = []
        self.loops: list[tuple[int, int]] = []
        self.pending: set[int] = set()  # old nodes the open node was verified to revisit
        # every checked revisit: [frame, old node, matcher inliers, the node it joined (None: none kept)], so that
        # another loop.min_matches can be scored without a rerun (benchmarks/live.py chooses it so)
        self.candidates: list[list] = []
        self._open: list[list] = []
        self._discarded = 0

    @property
    def num_nodes(self) -> int:
        return 0 if self.filter is None else self.filter.n

    def step(self, index: int, desc: np.ndarray, image: np.ndarray):
        """Localize the frame against the map so far, check a revisit, then let the node rules take it."""
        result, loop = None, None
        if self.filter is not None:
            result = self.filter.step(desc)
            j = result.node
            if result.accepted and self.filter.n - 1 - j >= self.min_gap:
                # one view of a place can miss what another sees: the best of the node's keyframes
                best = max((self.matcher(k, image) for k in self.builder.nodes[j].keyframes), default=0)
                self._open.append([index, j, int(best), None])
                if best > self.loop_matches:
                    loop = j
                    self.pending.add(j)
        self.builder.add(index, desc, image)
        self._absorb()
        return result, loop

    def _absorb(self) -> None:
        if len(self.builder.discarded) > self._discarded:  # the open node was too short: its revisits go with it
            self._discarded = len(self.builder.discarded)
            self.pending = set()
            self._settle(None)
        for node in self.builder.nodes[self.num_nodes :]:
            d = np.stack(node.descriptors)
            if self.filter is None:
                self.filter = BayesFilter([d], self.reject_desc, **self.params)
            else:
                self.filter.add_node(d)
            new = self.filter.n - 1
            self.node_labels += node_labels_by_majority([np.asarray(node.frames)], self.labels)
            self.loops += [(j, new) for j in sorted(self.pending)]
            self.pending = set()
            self._settle(new)

    def finish(self) -> None:
        self.builder.finish()
        self._absorb()
        self._settle(None)  # checked while no node was open: they joined none

    def _settle(self, node: int | None) -> None:
        """The open node's checked revisits are done: recorded with the node they joined (None: none kept)."""
        for c in self._open:
            c[3] = node
        self.candidates += self._open
        self._open = []


def _belief_strip(posterior: np.ndarray, bins: int = 400) -> list[float]:
    """The belief, max-pooled to at most ``bins`` values (what the page draws)."""
    if len(posterior) <= bins:
        return [round(float(v), 4) for v in posterior]
    edges = np.linspace(0, len(posterior), bins + 1).astype(int)
    return [round(float(v), 4) for v in np.maximum.reduceat(posterior, edges[:-1])]


def live(
    source: str | int,
    out: str | Path | None = None,
    conf: dict | None = None,
    emit: Callable[[dict], None] | None = None,
) -> dict:
    """Localize ``source`` as it plays; each processed frame's record goes to ``emit`` and ``out/frames.jsonl``.

    ``conf``: conf/live.yaml's keys (``checkpoint``, ``map``, ``filter``, ``every``, ``realtime``, ``matcher``,
    ``mapping``, ``loop``, ...), merged over it and checked as the command checks them. Returns the summary (also
    ``out/summary.json``), written at the end, after a stream error and on Ctrl-C (which is then raised again).
    Without ``map`` the map grows on the stream and is written to ``out/map.npz``."""
    c = compose_conf("live", {**(conf or {}), "source": source, "out": None if out is None else str(out)})
    checkpoint, map_path, filter_conf, device = str(c["checkpoint"]), c["map"], c["filter"], c["device"]
    every, realtime, source_fps, folder_fps = int(c["every"]), bool(c["realtime"]), c["source_fps"], c["folder_fps"]
    format, reject, labels, thresholds = str(c["format"]), c["reject"], c["labels"], str(c["thresholds"])
    stall_timeout, max_frames, allow_stretch = float(c["stall_timeout"]), c["max_frames"], bool(c["allow_stretch"])
    matcher_conf, mapping_conf, loop_conf, mask = c["matcher"], c["mapping"], c["loop"], str(c["mask"])
    serve, linger, warn_drop_rate, threads = c["serve"], float(c["linger"]), float(c["warn_drop_rate"]), c["threads"]
    overwrite = bool(c["overwrite"])
    if out is None and map_path is None:
        raise ColonMapperError("live without map= grows a map: give out=DIR to write it")
    initial = (filter_conf or {}).get("initial", FILTER_DEFAULTS["initial"])
    if map_path is None and initial != FILTER_DEFAULTS["initial"]:
        raise ColonMapperError(f"{source}: filter.initial={initial}: a map grown on the stream starts empty; give map=")
    out = prepare_output_dir(out, ["summary.json", "frames.jsonl", "map.npz"], overwrite) if out is not None else None
    model = open_describer(checkpoint, device)
    topomap = load_map(map_path, fingerprint=model.fingerprint) if map_path else None
    try:
        if topomap is not None:
            initial_belief(topomap.num_nodes, initial)  # a start node the map lacks: before the stream opens
    except ColonMapperError as e:
        raise ColonMapperError(f"{map_path}: filter.{e}") from None
    stream = open_source(source, source_fps, format, folder_fps)
    frame_labels = stream.labels
    if labels:
        if stream.sequence is None:
            raise ColonMapperError(f"labels={labels}: a camera stream has no frame numbers to label")
        frame_labels = load_frame_labels(labels, stream.sequence.frame_ids)
    th = resolve_thresholds(getattr(model, "thresholds", None), model.config["aggregation"], thresholds)
    try:
        params = filter_params(th, filter_conf)  # a transition fit the checkpoint lacks is refused here
    except ColonMapperError as e:
        raise ColonMapperError(f"{checkpoint}: {e}") from None
    reject_desc = describe_array(model, np.stack([img for _, img in open_sequence(reject)])) if reject else None
    mapper = None
    if topomap is not None:
        bayes = BayesFilter(topomap.node_descriptors(), reject_desc, **params)
        region_of = np.asarray(topomap.node_labels)
    else:
        # the endoscope's mask as `map` resolves it: a file's shipped mask.png, or estimated from its frames
        area = resolve_mask(mask, stream.sequence) if stream.sequence is not None else None
        matcher_conf = matcher_conf or {"name": "sift"}
        matcher = build_matcher(matcher_conf, area, device=describer_device(model))
        mparams = dict(mapping_conf or {})
        mparams["s_skip"] = th["s_skip"] if mparams.get("s_skip") is None else mparams["s_skip"]
        if mparams.get("min_matches") is None:
            mparams["min_matches"] = matcher_threshold(matcher_conf, matcher.name)
        config = MapperConfig(**mparams)
        # a revisit is confirmed by more inliers than a node's next image needs (chosen on validation patients:
        # benchmarks/live.py)
        loop = loop_settings(loop_conf, config.min_matches)
        mapper = OnlineMapper(matcher, config, reject_desc, params, frame_labels, loop)
    page = LivePage(serve, topomap) if serve else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    # written beside, renamed into place at the end: a run that fails leaves the previous frames.jsonl whole
    partial = out / ".frames.jsonl.partial" if out is not None else None
    sink = partial.open("w") if partial is not None else None

    slot, stop = FrameSlot(), threading.Event()
    reader = threading.Thread(target=play, args=(stream, every, realtime, slot, stop), daemon=True)
    latencies, records, first, interrupted, error = [], 0, None, False, None
    t_start = time.monotonic()
    busy = 0.0
    restore_threads = None
    if threads is not None:  # the stream's describing runs on this many cores; restored when the stream ends
        import torch

        restore_threads = torch.get_num_threads()
        torch.set_num_threads(int(threads))
    reader.start()
    try:
        while max_frames is None or records < max_frames:
            frame = slot.get(stall_timeout, stream.name)
            if frame is None:
                break
            t0 = time.monotonic()
            first = check_frame(frame.image, first, getattr(model, "input_size", None), stream.name, frame.index,
                                allow_stretch)  # fmt: skip
            desc = describe_frame(model, frame.image)
            if mapper is None:
                r, loop_node = bayes.step(desc), None
                region = str(region_of[r.node])
            else:
                r, loop_node = mapper.step(frame.index, desc, frame.image)
                region = mapper.node_labels[r.node] if r is not None else None
            answer = time.monotonic()
            busy += answer - t0
            latency = (answer - frame.capture) * 1000
            latencies.append(latency)
            rec = {
                "frame": frame.index,
                "capture_s": round(frame.capture - t_start, 4),
                "answer_s": round(answer - t_start, 4),
                "latency_ms": round(latency, 2),
                "node": None if r is None else int(r.node),
                "region": region,
                "p_sum": None if r is None else round(float(r.score), 6),
                "accepted": bool(r is not None and r.accepted),
                "rejected": bool(r is not None and r.rejected),
                "dropped": slot.dropped,
            }
            if mapper is not None:
                rec["nodes"], rec["loop"] = mapper.num_nodes, loop_node
            records += 1
            if emit is not None:
                emit(rec)
            if sink is not None:
                sink.write(json.dumps(rec) + "\n")
                sink.flush()
            if page is not None:
                labels_now = region_of if mapper is None else mapper.node_labels
                page.publish(rec, frame.image, None if r is None else _belief_strip(r.posterior), labels_now)
    except KeyboardInterrupt:
        interrupted = True
    except ColonMapperError as e:
        error = e
    finally:
        stop.set()
        if restore_threads is not None:  # a library caller's own thread count is theirs, whatever happened
            torch.set_num_threads(restore_threads)
        reader.join(timeout=5)
        if sink is not None:
            sink.close()
    wall = time.monotonic() - t_start
    lat = np.asarray(latencies) if latencies else np.zeros(0)
    due = records + slot.dropped
    summary = {
        "source": stream.name,
        "kind": stream.kind,
        "fps": stream.fps,
        "every": every,
        "realtime": realtime,
        "processed": records,
        "dropped": slot.dropped,
        "due": due,
        "drop_rate": slot.dropped / due if due else 0.0,
        "latency_ms": {
            "p50": float(np.percentile(lat, 50)) if len(lat) else None,
            "p95": float(np.percentile(lat, 95)) if len(lat) else None,
            "max": float(lat.max()) if len(lat) else None,
        },
        "processing_ms_per_frame": busy / records * 1000 if records else None,
        "wall_s": wall,
        # seconds of video one second of processing covers (>= 1 keeps up with the stream at this `every`)
        "realtime_factor": (every / stream.fps) / (busy / records) if records and busy > 0 else None,
        "interrupted": interrupted,
        "error": str(error) if error else None,
        "checkpoint": str(checkpoint),
        "map": str(map_path) if map_path else None,
        "likelihood": params.get("likelihood"),
    }
    if summary["drop_rate"] > warn_drop_rate and realtime:
        logger.warning(
            "%s: %.0f%% of due frames were dropped (%d of %d; %.0f ms a frame): the localizer fell behind the "
            "stream; close other programs, raise every=, or describe with a smaller model.input_size",
            stream.name, 100 * summary["drop_rate"], slot.dropped, due, summary["processing_ms_per_frame"] or 0,
        )  # fmt: skip
    if mapper is not None:
        mapper.finish()
        summary["nodes"] = mapper.num_nodes
        summary["loop_closures"] = [list(e) for e in mapper.loops]
        summary["loop_candidates"] = mapper.candidates
        summary["loop_min_matches"] = mapper.loop_matches
        if mapper.num_nodes:
            m = assemble_map(mapper.builder.nodes, mapper.builder.edges + mapper.loops, stream.sequence,
                             mapper.config, model.fingerprint, frame_labels)  # fmt: skip
            m.params = {**m.params, "online": True, "loop_closures": [list(e) for e in mapper.loops]}
            summary["map"] = str(m.save(out / "map.npz", overwrite=True))
    if out is not None and records == 0 and error is not None:  # nothing processed: the previous run's files stay
        partial.unlink(missing_ok=True)
    elif out is not None:
        os.replace(partial, out / "frames.jsonl")
        write_json_atomic(out / "summary.json", summary)
    elif emit is not None:
        emit({"summary": summary})  # the last line of the stream, Ctrl-C or not
    if page is not None:
        page.publish_summary(summary)
        if linger > 0 and not interrupted:
            time.sleep(linger)
        page.close()
    if interrupted:
        raise KeyboardInterrupt
    if error is not None:
        raise error
    return summary
