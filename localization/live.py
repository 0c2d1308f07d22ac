"""``colonmapper live``: localize a video stream as it plays, and optionally grow the map while localizing.

A reader thread plays the source (a video file at its own rate, a frame folder at ``fps``, or a camera as it
delivers) and hands every ``every``-th frame to the localizer through a one-frame slot: a frame still waiting when
the next due one arrives is dropped, never queued, so the answer is always about the newest frame. With
``realtime=false`` the reader waits for the localizer instead (nothing is dropped, and the answers equal the
offline ``localize`` on the same frames).

Without a map, the node rules run on the stream (topological SLAM): each frame is localized against the nodes built
so far and checked by the local-feature matcher against old nodes (at least ``loop.min_gap`` older): the best-scoring
ones, and those a revisit found predicts (the withdrawal walks back through the entry in order). A node whose frames
pass against an old node revisits it: a loop-closure edge between them (localization/online.py).
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from colonmapper.data import load_frame_labels, open_sequence, resolve_mask
from colonmapper.errors import ColonMapperError
from colonmapper.local_pages import check_host
from colonmapper.mapping import build_matcher, load_map, mapper_config
from colonmapper.models import describer_device, global_descriptors, open_describer
from colonmapper.outputs import prepare_output_dir, write_json_atomic
from colonmapper.schema import compose_conf
from colonmapper.thresholds import filter_params, resolve_thresholds

from .bayes import FILTER_DEFAULTS, BayesFilter, initial_belief
from .live_page import LivePage
from .online import OnlineMapper, load_loop_verifier, loop_settings
from .stream import (
    DescribedFrame,
    FrameSlot,
    StreamFrame,
    StreamSource,
    check_frame,
    describe_ahead,
    open_source,
    play,
)

__all__ = ["FrameSlot", "StreamFrame", "StreamSource", "live", "loop_settings", "open_source"]

logger = logging.getLogger(__name__)


class MapLocalizer:
    """Localization against a given map: the Bayes filter over its nodes."""

    # a filter step takes a few ms: describing the next frame beside it gains nothing, and the handoff between threads
    # only delays the answer (p50 +5 ms on 2 cores), so a given map's frames go one at a time
    overlaps = False

    def __init__(self, topomap, reject_desc, params: dict):
        self.filter = BayesFilter(topomap.node_descriptors(), reject_desc, **params)
        self.labels_now = np.asarray(topomap.node_labels)

    def prepare(self, image: np.ndarray) -> None:
        return None  # the filter needs the descriptor alone

    def locate(self, index: int, desc: np.ndarray, image: np.ndarray, prepared=None):
        r = self.filter.step(desc)
        return r, str(self.labels_now[r.node]), {}

    def close(self, summary: dict, out: Path | None, sequence, fingerprint: str) -> None:
        pass


@dataclass
class StreamRun:
    """What the loop over the stream measured."""

    records: int = 0
    latencies: list[float] = field(default_factory=list)
    busy: float = 0.0  # seconds spent describing and localizing
    interrupted: bool = False
    error: ColonMapperError | None = None
    wall: float = 0.0


def _belief_strip(posterior: np.ndarray, bins: int = 400) -> list[float]:
    """The belief, max-pooled to at most ``bins`` values (what the page draws)."""
    if len(posterior) <= bins:
        return [round(float(v), 4) for v in posterior]
    edges = np.linspace(0, len(posterior), bins + 1).astype(int)
    return [round(float(v), 4) for v in np.maximum.reduceat(posterior, edges[:-1])]


def open_localizer(c: dict, model, topomap, stream: StreamSource, frame_labels: dict, verifier: dict | None = None):
    """The filter's parameters and what answers each frame: the map's Bayes filter, or, without a map, the online
    mapper (its node rules resolved as ``map`` resolves them; ``verifier``: its loop verifier)."""
    th = resolve_thresholds(getattr(model, "thresholds", None), model.config["aggregation"], str(c["thresholds"]))
    try:
        params = filter_params(th, c["filter"])  # a transition fit the checkpoint lacks is refused here
    except ColonMapperError as e:
        raise ColonMapperError(f"{c['checkpoint']}: {e}") from None
    reject = c["reject"]
    reject_desc = global_descriptors(model, np.stack([img for _, img in open_sequence(reject)])) if reject else None
    if topomap is not None:
        return MapLocalizer(topomap, reject_desc, params), params
    # the endoscope's mask as `map` resolves it: a file's shipped mask.png, or estimated from its frames
    area = resolve_mask(str(c["mask"]), stream.sequence) if stream.sequence is not None else None
    matcher_conf = c["matcher"] or {"name": "sift"}
    matcher = build_matcher(matcher_conf, area, device=describer_device(model))
    config = mapper_config(c["mapping"] or {}, matcher_conf, matcher.name, th)
    # a revisit is confirmed by more inliers than a node's next image needs (chosen on validation patients:
    # benchmarks/live.py)
    loop = loop_settings(c["loop"], config.min_matches)
    fitted = (verifier or {}).get("fitted_on", {})
    if fitted.get("checkpoint_fingerprint") not in (None, model.fingerprint):
        logger.warning("loop.verifier was fitted with another checkpoint: its descriptor scores may not carry over")
    if fitted.get("mapping_min_matches") not in (None, config.min_matches):
        logger.warning("loop.verifier was fitted at mapping.min_matches %s (this run %d): its inlier counts may not "
                       "carry over", fitted["mapping_min_matches"], config.min_matches)  # fmt: skip
    return OnlineMapper(matcher, config, reject_desc, params, frame_labels, loop, verifier), params


def run_stream(c: dict, model, stream: StreamSource, localizer, emit, sink, page) -> tuple[StreamRun, int]:
    """Play the stream and answer each frame it hands over: a record to ``emit``, ``sink`` and the page. Returns what
    the loop measured and the due frames dropped. With ``pipeline`` (and a localizer whose work ``overlaps``
    describing: the online mapper's matching), a describer thread between the reader and this loop describes the next
    frame while this one is localized."""
    every, realtime, max_frames = int(c["every"]), bool(c["realtime"]), c["max_frames"]
    slot, stop, run = FrameSlot(), threading.Event(), StreamRun()
    described = FrameSlot() if c["pipeline"] and localizer.overlaps else None
    threads = [threading.Thread(target=play, args=(stream, every, realtime, slot, stop), daemon=True)]
    first, t_start, restore_threads, last_answer = None, time.monotonic(), None, 0.0

    def describe(frame: StreamFrame) -> DescribedFrame:
        nonlocal first
        t0 = time.monotonic()
        first = check_frame(frame.image, first, getattr(model, "input_size", None), stream.name, frame.index,
                            bool(c["allow_stretch"]))  # fmt: skip
        return DescribedFrame(frame, global_descriptors(model, frame.image), t0, localizer.prepare(frame.image))

    if described is not None:
        threads.append(threading.Thread(target=describe_ahead, daemon=True,
                                        args=(slot, described, describe, realtime, stop, float(c["stall_timeout"]),
                                              stream.name)))  # fmt: skip
    dropped = lambda: slot.dropped + (described.dropped if described is not None else 0)  # noqa: E731
    if c["threads"] is not None:  # the stream's describing runs on this many cores; restored when the stream ends
        import torch

        restore_threads = torch.get_num_threads()
        torch.set_num_threads(int(c["threads"]))
    for t in threads:
        t.start()
    try:
        while max_frames is None or run.records < max_frames:
            if described is not None:  # the describer reports a stalled source itself
                item = described.get(None, stream.name)
            else:
                frame = slot.get(float(c["stall_timeout"]), stream.name)
                item = None if frame is None else describe(frame)
            if item is None:
                break
            frame = item.frame
            r, region, extra = localizer.locate(frame.index, item.desc, frame.image, item.prepared)
            answer = time.monotonic()
            # busy from when this answer's work could begin (its describing, or the previous answer, if later): with
            # the pipeline, what the stream needs of the machine per frame, not each frame's own latency
            run.busy += answer - max(item.started, last_answer)
            last_answer = answer
            run.latencies.append((answer - frame.capture) * 1000)
            rec = frame_record(frame, r, region, t_start, answer, run.latencies[-1], dropped()) | extra
            run.records += 1
            if emit is not None:
                emit(rec)
            if sink is not None:
                sink.write(json.dumps(rec) + "\n")
                sink.flush()
            if page is not None:
                strip = None if r is None else _belief_strip(r.posterior)
                page.publish(rec, frame.image, strip, localizer.labels_now)
    except KeyboardInterrupt:
        run.interrupted = True
    except ColonMapperError as e:
        run.error = e
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=5)
        if restore_threads is not None:  # a library caller's own thread count is theirs, whatever happened
            torch.set_num_threads(restore_threads)
        if sink is not None:
            sink.close()
    run.wall = time.monotonic() - t_start
    return run, dropped()


def frame_record(frame: StreamFrame, r, region, t_start: float, answer: float, latency: float, dropped: int) -> dict:
    """One processed frame's line of ``frames.jsonl``."""
    return {
        "frame": frame.index,
        "capture_s": round(frame.capture - t_start, 4),
        "answer_s": round(answer - t_start, 4),
        "latency_ms": round(latency, 2),
        "node": None if r is None else int(r.node),
        "region": region,
        "p_sum": None if r is None else round(float(r.score), 6),
        "accepted": bool(r is not None and r.accepted),
        "rejected": bool(r is not None and r.rejected),
        "dropped": dropped,
    }


def stream_summary(c: dict, stream: StreamSource, run: StreamRun, dropped: int, params: dict) -> dict:
    """The run's summary: frames processed and dropped, latencies, the real-time factor."""
    every, records = int(c["every"]), run.records
    lat = np.asarray(run.latencies) if run.latencies else np.zeros(0)
    due = records + dropped
    return {
        "source": stream.name,
        "kind": stream.kind,
        "fps": stream.fps,
        "every": every,
        "realtime": bool(c["realtime"]),
        "processed": records,
        "dropped": dropped,
        "due": due,
        "drop_rate": dropped / due if due else 0.0,
        "latency_ms": {
            "p50": float(np.percentile(lat, 50)) if len(lat) else None,
            "p95": float(np.percentile(lat, 95)) if len(lat) else None,
            "max": float(lat.max()) if len(lat) else None,
        },
        "processing_ms_per_frame": run.busy / records * 1000 if records else None,
        "wall_s": run.wall,
        # seconds of video one second of processing covers (>= 1 keeps up with the stream at this `every`)
        "realtime_factor": (every / stream.fps) / (run.busy / records) if records and run.busy > 0 else None,
        "interrupted": run.interrupted,
        "error": str(run.error) if run.error else None,
        "checkpoint": str(c["checkpoint"]),
        "map": str(c["map"]) if c["map"] else None,
        "likelihood": params.get("likelihood"),
    }


def open_map(c: dict, model, initial: str):
    """The map to localize in (None: grow one), its start node ``initial`` checked before the stream opens."""
    map_path = c["map"]
    if map_path is None:
        return None
    topomap = load_map(map_path, fingerprint=model.fingerprint)
    try:
        initial_belief(topomap.num_nodes, initial)  # a start node the map lacks: before the stream opens
    except ColonMapperError as e:
        raise ColonMapperError(f"{map_path}: filter.{e}") from None
    return topomap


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
    if out is None and c["map"] is None:
        raise ColonMapperError("live without map= grows a map: give out=DIR to write it")
    initial = (c["filter"] or {}).get("initial", FILTER_DEFAULTS["initial"])
    if c["map"] is None and initial != FILTER_DEFAULTS["initial"]:
        raise ColonMapperError(f"{source}: filter.initial={initial}: a map grown on the stream starts empty; give map=")
    verifier = c["loop"].get("verifier")
    if verifier and not isinstance(verifier, dict):  # read and checked before any work
        if c["map"] is not None:
            raise ColonMapperError(f"loop.verifier={verifier}: it decides a grown map's loop closures; leave map= out")
        verifier = load_loop_verifier(verifier)
    overwrite = bool(c["overwrite"])
    out = prepare_output_dir(out, ["summary.json", "frames.jsonl", "map.npz"], overwrite) if out is not None else None
    model = open_describer(str(c["checkpoint"]), c["device"])
    topomap = open_map(c, model, initial)
    stream = open_source(source, c["source_fps"], str(c["format"]), c["folder_fps"])
    frame_labels = stream.labels
    if c["labels"]:
        if stream.sequence is None:
            raise ColonMapperError(f"labels={c['labels']}: a camera stream has no frame numbers to label")
        frame_labels = load_frame_labels(c["labels"], stream.sequence.frame_ids)
    localizer, params = open_localizer(c, model, topomap, stream, frame_labels, verifier or None)
    page = LivePage(c["serve"], topomap, check_host(c["serve_host"], "serve_host")) if c["serve"] else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    # written beside, renamed into place at the end: a run that fails leaves the previous frames.jsonl whole
    partial = out / ".frames.jsonl.partial" if out is not None else None
    sink = partial.open("w") if partial is not None else None
    run, dropped = run_stream(c, model, stream, localizer, emit, sink, page)
    summary = stream_summary(c, stream, run, dropped, params)
    if summary["drop_rate"] > float(c["warn_drop_rate"]) and bool(c["realtime"]):
        logger.warning(
            "%s: %.0f%% of due frames were dropped (%d of %d; %.0f ms a frame): the localizer fell behind the "
            "stream; close other programs, raise every=, or describe with a smaller model.input_size",
            stream.name, 100 * summary["drop_rate"], dropped, summary["due"],
            summary["processing_ms_per_frame"] or 0,
        )  # fmt: skip
    localizer.close(summary, out, stream.sequence, model.fingerprint)
    if out is not None and run.records == 0 and run.error is not None:  # nothing processed: the previous files stay
        partial.unlink(missing_ok=True)
    elif out is not None:
        os.replace(partial, out / "frames.jsonl")
        write_json_atomic(out / "summary.json", summary)
    elif emit is not None:
        emit({"summary": summary})  # the last line of the stream, Ctrl-C or not
    if page is not None:
        page.publish_summary(summary)
        if float(c["linger"]) > 0 and not run.interrupted:
            time.sleep(float(c["linger"]))
        page.close()
    if run.interrupted:
        raise KeyboardInterrupt
    if run.error is not None:
        raise run.error
    return summary
