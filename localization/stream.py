"""The stream of ``colonmapper live``: a video file, a frame folder or a camera played by a reader thread into a
one-frame slot (a frame still waiting when the next due one arrives is dropped, never queued)."""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import cv2
import numpy as np

from colonmapper.conf import load_conf
from colonmapper.data import open_sequence
from colonmapper.errors import ColonMapperError
from colonmapper.models import aspect_differs

logger = logging.getLogger("colonmapper.localization.live")

_DEFAULTS = load_conf("live")  # the command's defaults (conf/live.yaml), the one source of these


@dataclass
class StreamFrame:
    index: int  # the frame's number in the source (a frame folder's id, a video's frame number)
    capture: float  # monotonic seconds at which it was captured (a played file: when it was due)
    image: np.ndarray


class FrameSlot:
    """One frame between the reader and the localizer: never a queue that grows.

    ``put(wait=False)`` replaces a frame not yet taken (counted in ``dropped``); ``wait=True`` blocks until it is.
    Once ``stop`` is set, nothing is put.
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
            if stop.is_set():  # the stream ended (max_frames, Ctrl-C): not handed over, and no drop either
                return
            if self._frame is not None:
                self.dropped += 1
            self._frame = frame
            self._cond.notify_all()

    def finish(self, error: BaseException | None = None) -> None:
        with self._cond:
            self._done, self._error = True, error
            self._cond.notify_all()

    def get(self, timeout: float | None, source: str) -> StreamFrame | None:
        """The next frame; None at the end of the stream; the reader's error once its frames are taken.
        ``timeout`` None: wait as long as the writer, which then reports its own stall, runs."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while self._frame is None and not self._done:
                left = 0.5 if deadline is None else deadline - time.monotonic()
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
    source: str | int,
    fps: float | None = None,
    format: str = _DEFAULTS["format"],
    folder_fps: float = _DEFAULTS["folder_fps"],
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


@dataclass
class DescribedFrame:
    """A frame, its global descriptor and what the localizer prepared of it ahead (its ``prepare``), with when
    describing it began (monotonic seconds)."""

    frame: StreamFrame
    desc: np.ndarray
    started: float
    prepared: object = None


def describe_ahead(
    frames: FrameSlot,
    described: FrameSlot,
    describe: Callable[[StreamFrame], DescribedFrame],
    realtime: bool,
    stop: threading.Event,
    stall_timeout: float,
    source: str,
) -> None:
    """The describer thread: each frame the reader hands over, described, into the localizer's slot (where, playing
    in real time, a described frame not yet taken is replaced by the next, as the reader's slot does). The descriptor
    (and the local features) of frame k+1 are computed while frame k is matched: a second core's work, and the same
    answers."""
    try:
        while not stop.is_set():
            frame = frames.get(stall_timeout, source)
            if frame is None:
                break
            described.put(describe(frame), wait=not realtime, stop=stop)
        described.finish()
    except BaseException as e:  # handed to the localizer, which reports it
        described.finish(e)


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
