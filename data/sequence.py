"""One ``Sequence`` abstraction over image folders, videos, C3VD, EndoMapper and phantom sequences.

Frames have integer ids in sequence order and are decoded lazily. ``frames=start:stop:step`` selects
a subset (e.g. one frame in five for evaluation, or the entry/withdrawal split of a phantom video).
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator
from typing import Sequence as TypingSequence

import cv2
import numpy as np
import tifffile

from colonmapper.conf import load_conf
from colonmapper.errors import ColonMapperError

from .calibration import backproject, find_calibration, read_calibration
from .labels import read_labels

logger = logging.getLogger(__name__)

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
VIDEO_EXTS = (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".mpg", ".mpeg")
FORMATS = ("auto", "folder", "video", "c3vd", "endomapper", "phantom")
POSE_ORDERS = ("auto", "row", "column")
DEPTH_RANGE_MM = 100.0  # C3VD's uint16 depth spans 0-100 mm


def natural_key(name: str) -> list:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def parse_frames(spec: str | slice | None, n: int) -> np.ndarray:
    """Indices selected by ``start:stop:step`` (python slice semantics) out of ``n`` frames."""
    if spec is None or spec == "" or spec == ":":
        return np.arange(n)
    if isinstance(spec, slice):
        return np.arange(n)[spec]
    parts = str(spec).split(":")
    if len(parts) > 3:
        raise ColonMapperError(f"frames='{spec}': expected start:stop:step")
    try:
        vals = [int(p) if p.strip() else None for p in parts]
    except ValueError:
        raise ColonMapperError(f"frames='{spec}': expected integers in start:stop:step") from None
    if len(vals) == 1:
        return np.arange(n)[vals[0] : vals[0] + 1] if vals[0] is not None else np.arange(n)
    if len(vals) == 3 and vals[2] == 0:
        raise ColonMapperError(f"frames='{spec}': step cannot be 0")
    return np.arange(n)[slice(*vals)]


@dataclass
class Sequence:
    """Ordered frames of one exploration.

    ``frame_ids[k]`` is the integer id of the k-th selected frame. ``read(frame_id)`` returns an RGB uint8
    array (resized when ``resize=(W, H)`` was given). C3VD-like sequences also expose ``depth`` and ``poses``.
    """

    root: Path
    format: str
    frame_ids: np.ndarray
    paths: dict[int, Path] | None = None
    video_path: Path | None = None
    resize: tuple[int, int] | None = None
    skip_unreadable: bool = False
    poses: dict[int, np.ndarray] | None = None
    intrinsics: dict | None = None
    depth_paths: dict[int, Path] | None = None
    sparse_dir: Path | None = None
    unreadable: list[int] = field(default_factory=list)
    _cap: object = field(default=None, repr=False)
    _shape: tuple | None = field(default=None, repr=False)
    _cap_pos: int = field(default=-1, repr=False)

    @property
    def name(self) -> str:
        return self.root.name if self.video_path is None or self.format != "video" else self.video_path.stem

    def __len__(self) -> int:
        return len(self.frame_ids)

    @property
    def source(self) -> Path:
        """What to open to read this sequence again: the video file of a video, else its folder."""
        return Path(self.video_path) if self.format == "video" and self.video_path is not None else Path(self.root)

    def subset(self, spec: str | slice | None) -> "Sequence":
        idx = parse_frames(spec, len(self.frame_ids))
        if len(idx) == 0:
            raise ColonMapperError(f"{self.root}: frames='{spec}' selects no frame out of {len(self)}")
        out = Sequence(**{k: getattr(self, k) for k in self.__dataclass_fields__ if not k.startswith("_")})
        out.frame_ids = self.frame_ids[idx]
        out.unreadable = []
        return out

    @property
    def labels_path(self) -> Path | None:
        p = self.root / "labels.csv"
        return p if p.is_file() else None

    def labels(self) -> dict[int, str] | None:

        return read_labels(self.labels_path) if self.labels_path else None

    @property
    def image_shape(self) -> tuple[int, int]:
        """(H, W) of frames as returned by ``read``."""
        if self.resize is not None:
            return (self.resize[1], self.resize[0])
        img = self.read(int(self.frame_ids[0]))
        return img.shape[:2]

    def image_path(self, frame_id: int) -> Path | None:
        return None if self.paths is None else self.paths[int(frame_id)]

    def _read_raw(self, frame_id: int) -> np.ndarray | None:
        if self.paths is not None:
            img = decode_image(self.paths[frame_id])
            return None if img is None else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        # Decode forward, never seek: CAP_PROP_POS_FRAMES lands on a key frame for many codecs and returns
        # another frame than asked without a word. Going back reopens the video (benchmarks/video_reading.py).
        if self._cap is None or frame_id < self._cap_pos:
            self.close()
            self._cap = open_video(self.video_path)
            self._cap_pos = 0
        cap = self._cap
        while self._cap_pos < frame_id:
            if not cap.grab():  # decodes without the colour conversion of read()
                self._cap_pos = -1
                self.close()
                return None
            self._cap_pos += 1
        ok, img = cap.read()
        if not ok:
            self.close()
            return None
        self._cap_pos += 1
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)

    def read(self, frame_id: int) -> np.ndarray:
        frame_id = int(frame_id)
        img = self._read_raw(frame_id)
        if img is None:
            k = int(np.searchsorted(self.frame_ids, frame_id))
            where = self.paths[frame_id] if self.paths is not None else f"{self.video_path} frame {frame_id}"
            raise ColonMapperError(f"{where}: corrupt or unreadable image (frame {frame_id}, index {k})")
        if self.resize is not None and (img.shape[1], img.shape[0]) != tuple(self.resize):
            img = cv2.resize(img, tuple(self.resize), interpolation=cv2.INTER_AREA)
        elif self.resize is None:
            # masks, matchers and the map's figures assume one frame size: a stray image is named, not resized
            if self._shape is None:
                self._shape = img.shape[:2]
            elif img.shape[:2] != self._shape:
                where = self.paths[frame_id] if self.paths is not None else f"{self.video_path} frame {frame_id}"
                h, w = img.shape[:2]
                raise ColonMapperError(
                    f"{where}: image size {w}x{h} differs from the sequence's ({self._shape[1]}x{self._shape[0]})"
                )
        return img

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        """Yield ``(frame_id, rgb)``; with ``skip_unreadable`` corrupt frames are skipped and counted."""
        self.unreadable = []
        for fid in self.frame_ids:
            try:
                yield int(fid), self.read(int(fid))
            except ColonMapperError as e:
                if not self.skip_unreadable:
                    raise
                logger.warning("skipping %s", e)
                self.unreadable.append(int(fid))
        if self.unreadable:
            logger.warning("%s: skipped %d unreadable frame(s)", self.root, len(self.unreadable))

    def depth(self, frame_id: int) -> np.ndarray:
        """Z-depth in millimetres (C3VD encoding: uint16 over 0-100 mm); invalid pixels are NaN.

        C3VD's own loader treats 0 (nothing hit) and 65535 (clipped at 100 mm) as invalid: so does this.
        """
        if not self.depth_paths or int(frame_id) not in self.depth_paths:
            raise ColonMapperError(f"{self.root}: no depth for frame {frame_id}")
        path = str(self.depth_paths[int(frame_id)])
        raw = cv2.imread(path, cv2.IMREAD_UNCHANGED)
        if raw is None:
            try:
                raw = tifffile.imread(path)
            except Exception as e:
                raise ColonMapperError(f"{path}: unreadable depth image ({e})") from None
        if raw.dtype != np.uint16:
            raise ColonMapperError(f"{path}: depth must be 16-bit (C3VD encoding), got {raw.dtype}")
        depth = raw.astype(np.float32) * (DEPTH_RANGE_MM / 65535.0)
        depth[(raw == 0) | (raw == 65535)] = np.nan
        return depth

    def backproject(self, frame_id: int) -> np.ndarray:
        """Camera-frame points (H, W, 3) in mm of a frame's depth through its calibration (NaN where invalid)."""
        if self.intrinsics is None:
            raise ColonMapperError(f"{self.root}: no calibration to back-project with (pass calibration=FILE)")
        if self.resize is not None:
            raise ColonMapperError(f"{self.root}: back-projection needs frames at their native size (no resize)")
        return backproject(self.depth(frame_id), self.intrinsics)

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


def read_c3vd_poses(path: Path, order: str = "auto") -> list[np.ndarray]:
    """C3VD ``pose.txt``: 16 comma-separated values per line, a 4x4 camera-to-world matrix each.

    C3VD writes them column-major (the translation in the last four values but one). ``order`` is
    ``row``, ``column`` or ``auto``: decided once for the whole file from the lines where the 0,0,0,1 row
    tells the two apart (a line with zero translation fits both); a file where no line does is read as
    C3VD's column-major, with a warning.
    """
    if order not in POSE_ORDERS:
        raise ColonMapperError(f"pose_order='{order}': expected one of {', '.join(POSE_ORDERS)}")
    rows = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            vals = np.array([float(v) for v in re.split(r"[,\s]+", line.strip()) if v], dtype=np.float64)
        except ValueError:
            raise ColonMapperError(f"{path}:{lineno}: pose values are not numbers") from None
        if vals.size != 16:
            raise ColonMapperError(f"{path}:{lineno}: expected 16 values, got {vals.size}")
        rows.append((lineno, vals))
    fits_row = [bool(np.allclose(v[12:15], 0) and np.isclose(v[15], 1)) for _, v in rows]
    fits_col = [bool(np.allclose(v[[3, 7, 11]], 0) and np.isclose(v[15], 1)) for _, v in rows]
    for (lineno, _), r, c in zip(rows, fits_row, fits_col):
        if not (r or c):
            raise ColonMapperError(f"{path}:{lineno}: not a rigid 4x4 pose (no 0,0,0,1 row)")
    if order == "auto":
        says_row = [ln for (ln, _), r, c in zip(rows, fits_row, fits_col) if r and not c]
        says_col = [ln for (ln, _), r, c in zip(rows, fits_row, fits_col) if c and not r]
        if says_row and says_col:
            raise ColonMapperError(
                f"{path}: lines {says_row[0]} (row-major) and {says_col[0]} (column-major) disagree "
                f"on the matrix order; pass pose_order=row|column"
            )
        if not says_row and not says_col and rows:
            logger.warning(
                "%s: no line tells row- from column-major (all translations zero); read as C3VD's "
                "column-major (pose_order=row to change)",
                path,
            )
        order = "row" if says_row else "column"
    bad = [ln for (ln, _), r, c in zip(rows, fits_row, fits_col) if not (r if order == "row" else c)]
    if bad:
        raise ColonMapperError(f"{path}:{bad[0]}: not a {order}-major rigid pose (pose_order={order})")
    return [v.reshape(4, 4) if order == "row" else v.reshape(4, 4).T for _, v in rows]


def _list_images(folder: Path) -> list[Path]:
    return sorted(
        (p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTS and p.is_file()),
        key=lambda p: natural_key(p.name),
    )


def detect_format(path: Path) -> str:
    if path.is_file():
        if path.suffix.lower() in VIDEO_EXTS:
            return "video"
        raise ColonMapperError(f"{path}: not a video file ({', '.join(VIDEO_EXTS)}) nor a sequence folder")
    if (path / "sparse").is_dir():
        return "endomapper"
    has_color = any(path.glob("*_color.png"))
    if has_color and (path / "intrinsics.json").is_file():
        return "phantom"
    if has_color:
        return "c3vd"
    return "folder"


def open_sequence(
    path: str | Path,
    format: str = load_conf("extract", "format"),
    frames: str | None = None,
    resize: TypingSequence[int] | None = None,
    skip_unreadable: bool = False,
    calibration: str | Path | None = None,
    pose_order: str = load_conf("covis", "pose_order"),
) -> Sequence:
    """Open a sequence; ``format`` is one of ``auto, folder, video, c3vd, endomapper, phantom``.

    ``calibration`` is a camera file (C3VD's omnidirectional values, a pinhole text file or an
    ``intrinsics.json``); without it, one shipped with the sequence is used (:func:`find_calibration`).
    ``pose_order`` forces how C3VD's ``pose.txt`` is read (``row`` / ``column``; ``auto`` decides per file).
    """
    path = Path(path)
    if format not in FORMATS:
        raise ColonMapperError(f"format='{format}': expected one of {', '.join(FORMATS)}")
    if not path.exists():
        raise ColonMapperError(f"{path}: sequence not found")
    fmt = detect_format(path) if format == "auto" else format
    resize_t = tuple(int(v) for v in resize) if resize else None
    kw = dict(resize=resize_t, skip_unreadable=skip_unreadable)
    if fmt == "video":
        seq = _open_video(path, **kw)
    elif fmt in ("c3vd", "phantom"):
        seq = _open_c3vd(path, fmt, pose_order, **kw)
    elif fmt == "endomapper":
        seq = _open_endomapper(path, **kw)
    else:
        seq = _open_folder(path, **kw)
    calib_file = Path(calibration) if calibration else find_calibration(path if path.is_dir() else path.parent)
    if calib_file is not None:
        seq.intrinsics = read_calibration(calib_file)
    return seq.subset(frames) if frames else seq


def _open_folder(path: Path, **kw) -> Sequence:
    if not path.is_dir():
        raise ColonMapperError(f"{path}: not a folder of images")
    images = _list_images(path)
    if not images:
        raise ColonMapperError(f"{path}: folder holds no images ({', '.join(IMAGE_EXTS)})")
    paths = {i: p for i, p in enumerate(images)}
    return Sequence(root=path, format="folder", frame_ids=np.arange(len(images)), paths=paths, **kw)


def _open_video(path: Path, **kw) -> Sequence:
    cap = open_video(path)
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    if n <= 0:  # some containers do not store a count: decode to count
        n = 0
        while cap.grab():
            n += 1
    cap.release()
    if n == 0:
        raise ColonMapperError(f"{path}: video has no frames")
    return Sequence(root=path.parent, format="video", frame_ids=np.arange(n), video_path=path, **kw)


def decode_image(path: Path) -> np.ndarray | None:
    """BGR image of a file, or None if it cannot be decoded; a truncated JPEG or PNG is an error naming it.

    OpenCV decodes a truncated JPEG as a half-grey image with only a libjpeg warning on stderr: the end markers
    are checked first (JPEG's EOI, PNG's IEND chunk), so such a frame never reaches a descriptor.
    """
    try:
        data = path.read_bytes()
    except OSError as e:
        raise ColonMapperError(f"{path}: cannot be read ({e.strerror})") from None
    tail = data.rstrip(b"\0\r\n ")[-16:]
    if data[:2] == b"\xff\xd8" and not tail.endswith(b"\xff\xd9"):
        raise ColonMapperError(f"{path}: truncated JPEG (no end-of-image marker; {len(data)} bytes)")
    if data[:8] == b"\x89PNG\r\n\x1a\n" and b"IEND" not in tail:
        raise ColonMapperError(f"{path}: truncated PNG (no IEND chunk; {len(data)} bytes)")
    if not data:
        raise ColonMapperError(f"{path}: empty image file")
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)


def open_video(path: Path) -> "cv2.VideoCapture":
    """An opened ``cv2.VideoCapture``; FFmpeg's own complaint ("moov atom not found") becomes the error's reason
    instead of a raw line on stderr."""
    with captured_stderr() as said:
        cap = cv2.VideoCapture(str(path))
        opened = cap.isOpened()
    if not opened:
        reason = next((line.split("] ", 1)[-1] for line in said.text.splitlines() if line.strip()), "")
        raise ColonMapperError(f"{path}: video cannot be opened" + (f" ({reason.strip()})" if reason else ""))
    if said.text.strip():
        logger.debug("%s: %s", path, said.text.strip())
    return cap


class _Said:
    text = ""


@contextlib.contextmanager
def captured_stderr() -> Iterator[_Said]:
    """Collect what C libraries (FFmpeg, libpng) write to file descriptor 2 inside the block."""
    said = _Said()
    sys.stderr.flush()
    with tempfile.TemporaryFile() as buf:
        saved = os.dup(2)
        os.dup2(buf.fileno(), 2)
        try:
            yield said
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            buf.seek(0)
            said.text = buf.read().decode("utf-8", "replace")


def _numbered(path: Path, suffix: str) -> dict[int, Path]:
    """Files ``{n}{suffix}`` keyed by the number n, whatever its zero padding (C3VD renamed ``5_`` to ``0005_``)."""
    out: dict[int, Path] = {}
    for p in path.glob(f"*{suffix}"):
        m = re.fullmatch(r"(\d+)" + re.escape(suffix), p.name)
        if m:
            n = int(m.group(1))
            if n in out:
                raise ColonMapperError(f"{path}: frame {n} twice ({out[n].name} and {p.name})")
            out[n] = p
    return out


def _open_c3vd(path: Path, fmt: str, pose_order: str, **kw) -> Sequence:
    color = _numbered(path, "_color.png")
    if not color:
        raise ColonMapperError(f"{path}: no '{{n}}_color.png' frames (C3VD layout)")
    ids = np.array(sorted(color))
    depth = _numbered(path, "_depth.tiff")
    depth = {i: p for i, p in depth.items() if i in color}
    poses = None
    pose_file = path / "pose.txt"
    if pose_file.is_file():
        plist = read_c3vd_poses(pose_file, pose_order)
        if len(plist) < len(ids):
            raise ColonMapperError(f"{pose_file}: {len(plist)} poses for {len(ids)} frames")
        poses = {int(i): plist[k] for k, i in enumerate(ids)}
    return Sequence(root=path, format=fmt, frame_ids=ids, paths=color, depth_paths=depth or None, poses=poses, **kw)


def _open_endomapper(path: Path, **kw) -> Sequence:
    videos = sorted(p for p in path.iterdir() if p.suffix.lower() in VIDEO_EXTS)
    frames_dir = next((path / d for d in ("images", "frames") if (path / d).is_dir()), None)
    if frames_dir is not None:
        seq = _open_folder(frames_dir, **kw)
    elif videos:
        seq = _open_video(videos[0], **kw)
    else:
        raise ColonMapperError(f"{path}: EndoMapper layout needs a video or an images/ folder beside sparse/")
    seq.root = path
    seq.format = "endomapper"
    seq.sparse_dir = path / "sparse"
    return seq
