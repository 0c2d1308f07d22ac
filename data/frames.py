"""Frames of a video as a folder of images: what COLMAP reads (``colonmapper frames``)."""

from __future__ import annotations

import logging
import re
from pathlib import Path

import cv2

from colonmapper.conf import load_conf
from colonmapper.errors import ColonMapperError
from colonmapper.outputs import atomic_dir
from colonmapper.runtime import progress

from .sequence import open_sequence

logger = logging.getLogger(__name__)

IMAGE_FORMATS = ("png", "jpg")


FRAME_NAME = re.compile(rf"\d+\.({'|'.join(IMAGE_FORMATS)})")  # what extract_frames writes


def _check_replaceable(video: Path, out: Path, overwrite: bool) -> None:
    """``overwrite`` replaces a folder of frames only: never the video itself, nor a folder with other files."""
    try:
        inside = video.resolve().is_relative_to(out.resolve())
    except OSError:
        inside = False
    if inside:
        raise ColonMapperError(f"{out}: holds the video {video.name}; give out= a folder of its own")
    if overwrite and out.is_dir():
        others = sorted(p.name for p in out.iterdir() if not FRAME_NAME.fullmatch(p.name))
        if others:
            raise ColonMapperError(
                f"{out}: holds {len(others)} file(s) that are not frames ({others[0]}); overwrite=true replaces only a "
                f"folder of frames: give another out="
            )


def extract_frames(
    video: str | Path,
    out: str | Path,
    frames: str | None = None,
    ext: str = load_conf("frames", "ext"),
    overwrite: bool = False,
) -> dict:
    """Write the video's frames (``frames``: a start:stop:step selection) to ``out/<video frame>.png``, decoding
    forward. The names carry the video's frame numbers (``000150.png`` is frame 150, counted from 0); a folder's
    frame ids are positions in its sorted file list, so they equal the video's only when every frame is kept."""
    if ext not in IMAGE_FORMATS:
        raise ColonMapperError(f"ext='{ext}': expected one of {', '.join(IMAGE_FORMATS)}")
    video = Path(video)
    if video.is_dir():
        raise ColonMapperError(f"{video}: a folder, expected a video file")
    out = Path(out)
    _check_replaceable(video, out, overwrite)
    seq = open_sequence(video, format="video", frames=frames)
    params = [cv2.IMWRITE_PNG_COMPRESSION, 1] if ext == "png" else [cv2.IMWRITE_JPEG_QUALITY, 95]
    with atomic_dir(out, overwrite=overwrite) as tmp:  # a killed run leaves no half folder behind
        n = 0
        for fid, img in progress(seq, total=len(seq), desc=f"frames {video.name}"):
            if not cv2.imwrite(str(tmp / f"{int(fid):06d}.{ext}"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR), params):
                raise ColonMapperError(f"{out}: cannot write frame {fid}")
            n += 1
    h, w = seq.image_shape
    logger.info("%s: %d frames of %dx%d written to %s", video, n, w, h, out)
    return {"out": out, "frames": n, "size": [w, h], "every_frame": frames is None}
