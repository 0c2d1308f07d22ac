"""Reading video frames: decoding forward (the reader, exact for every codec) against seeking with
``CAP_PROP_POS_FRAMES`` (the previous reader, which lands on key frames for some codecs), in the same run.

For each codec OpenCV can write here: frames/s over the frames asked for, and how many of them came back as the
frame asked for (each frame carries its index in 10 binary bands).

    python benchmarks/video_reading.py [--frames 1000] [--size 256]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import cv2  # noqa: E402
import numpy as np  # noqa: E402
from _common import report  # noqa: E402

from colonmapper.data import open_sequence  # noqa: E402

BITS = 10


def write_indexed(path: Path, fourcc: str, n: int, size: int) -> bool:
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), 25, (size, size))
    if not w.isOpened():
        return False
    rng = np.random.default_rng(0)
    band = size // BITS
    for i in range(n):
        img = (rng.random((size, size, 3)) * 60).astype(np.uint8)  # texture, so the codec has work to do
        for bit in range(BITS):
            if i >> bit & 1:
                img[bit * band : (bit + 1) * band] += 180
        w.write(img)
    w.release()
    return True


def frame_index(img: np.ndarray) -> int:
    band = img.shape[0] // BITS
    return sum(1 << b for b in range(BITS) if img[b * band + 2 : (b + 1) * band - 2].mean() > 120)


def seek_reader(path: Path, frames: list[int]) -> list[np.ndarray]:
    """The previous reader: seek whenever the next frame is not the one after the last."""
    cap = cv2.VideoCapture(str(path))
    pos, out = 0, []
    for f in frames:
        if f != pos:
            cap.set(cv2.CAP_PROP_POS_FRAMES, f)
        ok, img = cap.read()
        pos = f + 1
        out.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if ok else np.zeros((8, 8, 3), np.uint8))
    cap.release()
    return out


def forward_reader(path: Path, frames: list[int]) -> list[np.ndarray]:
    seq = open_sequence(path)
    out = [seq.read(f) for f in frames]
    seq.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--size", type=int, default=256)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp())
    rng = np.random.default_rng(1)
    patterns = {
        "every 5th (::5)": list(range(0, args.frames, 5)),
        "every frame": list(range(args.frames)),
        "50 random, sorted": sorted(rng.choice(args.frames, 50, replace=False).tolist()),
    }
    rows = []
    for name, fourcc in (("v.mp4", "mp4v"), ("v.avi", "MJPG"), ("x.avi", "XVID"), ("v.mkv", "VP80")):
        path = tmp / name
        if not write_indexed(path, fourcc, args.frames, args.size):
            continue
        for pattern, frames in patterns.items():
            res = {}
            for reader, fn in (("seek (previous)", seek_reader), ("forward (now)", forward_reader)):
                t0 = time.perf_counter()
                imgs = fn(path, frames)
                dt = time.perf_counter() - t0
                res[reader] = (len(frames) / dt, sum(frame_index(i) == f for i, f in zip(imgs, frames)))
            rows.append(
                {
                    "codec": f"{fourcc} ({path.suffix})",
                    "frames asked": pattern,
                    "seek fps": res["seek (previous)"][0],
                    "forward fps": res["forward (now)"][0],
                    "forward / seek": res["forward (now)"][0] / res["seek (previous)"][0],
                    "seek exact": f"{res['seek (previous)'][1]}/{len(frames)}",
                    "forward exact": f"{res['forward (now)'][1]}/{len(frames)}",
                }
            )
    report("video_reading", rows, {"frames": args.frames, "size": args.size, "opencv": cv2.__version__})


if __name__ == "__main__":
    main()
