"""Region labels: the vocabulary, the ``frame,label`` CSV, and the public ColonMapper label formats."""

from __future__ import annotations

import csv
import io
import re
from pathlib import Path
from typing import Iterable, Mapping

from colonmapper.errors import ColonMapperError
from colonmapper.utils import write_text_atomic

#: Anatomical regions in order from the deepest point (cecum) to the anus, then the special labels.
REGIONS: tuple[str, ...] = (
    "cecum", "ascending", "transverse", "descending", "sigmoid", "rectum", "retroflexure", "none",
)
_ALIASES = {"retroflexion": "retroflexure", "ascendent": "ascending", "descendent": "descending",
            "sigma": "sigmoid", "caecum": "cecum"}


def label_index(label: str) -> int:
    return REGIONS.index(label)


def normalise_label(value: str, where: str = "") -> str:
    v = value.strip().lower()
    v = _ALIASES.get(v, v)
    if v not in REGIONS:
        raise ColonMapperError(f"{where}unknown label '{value}' (expected one of {', '.join(REGIONS)})")
    return v


def read_labels(path: str | Path, frame_ids: Iterable[int] | None = None) -> dict[int, str]:
    """Read a ``frame,label`` CSV. With ``frame_ids``, a label for a frame that does not exist is an error."""
    path = Path(path)
    if not path.is_file():
        raise ColonMapperError(f"{path}: labels file not found")
    labels: dict[int, str] = {}
    with open(path, newline="") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None or [h.strip() for h in header[:2]] != ["frame", "label"]:
            raise ColonMapperError(f"{path}: expected a CSV with header 'frame,label'")
        for lineno, row in enumerate(reader, start=2):
            if not row:
                continue
            try:
                frame = int(row[0])
            except (ValueError, IndexError):
                raise ColonMapperError(f"{path}:{lineno}: frame id '{row[0] if row else ''}' is not an integer") from None
            labels[frame] = normalise_label(row[1] if len(row) > 1 else "", f"{path}:{lineno}: ")
    _check_frames(path, labels, frame_ids)
    return labels


def _check_frames(path: Path, labels: Mapping[int, str], frame_ids: Iterable[int] | None) -> None:
    if frame_ids is None:
        return
    known = set(int(i) for i in frame_ids)
    missing = sorted(set(labels) - known)
    if missing:
        raise ColonMapperError(f"{path}: label for frame {missing[0]} which does not exist in the sequence "
                               f"({len(missing)} such frame(s))")


def write_labels(path: str | Path, labels: Mapping[int, str], overwrite: bool = True) -> Path:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["frame", "label"])
    for frame in sorted(labels):
        w.writerow([int(frame), normalise_label(labels[frame])])
    return write_text_atomic(path, buf.getvalue(), overwrite=overwrite)


def import_frame_labels(path: str | Path, frame_ids: Iterable[int] | None = None) -> dict[int, str]:
    """Import the public release's per-frame format: lines ``0012: transverse``; a value starting with N is none."""
    path = Path(path)
    if not path.is_file():
        raise ColonMapperError(f"{path}: labels file not found")
    labels: dict[int, str] = {}
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        m = re.fullmatch(r"(\d+)\s*:\s*(\S.*)", line)
        if not m:
            raise ColonMapperError(f"{path}:{lineno}: expected 'frame: label', got '{line}'")
        value = m.group(2).strip()
        label = "none" if value.startswith("N") else value  # 'N', 'NaN', 'None', 'Nothing'...
        labels[int(m.group(1))] = normalise_label(label, f"{path}:{lineno}: ")
    _check_frames(path, labels, frame_ids)
    return labels


def import_node_range_labels(path: str | Path, num_nodes: int | None = None) -> dict[int, str]:
    """Import node-range lines ``transverse: 10-25, 40-44`` (inclusive ranges of node ids)."""
    path = Path(path)
    if not path.is_file():
        raise ColonMapperError(f"{path}: labels file not found")
    labels: dict[int, str] = {}
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if ":" not in line:
            raise ColonMapperError(f"{path}:{lineno}: expected 'label: a-b, c-d', got '{line}'")
        name, ranges = line.split(":", 1)
        label = normalise_label(name, f"{path}:{lineno}: ")
        for part in filter(None, (p.strip() for p in ranges.split(","))):
            m = re.fullmatch(r"(\d+)\s*(?:-\s*(\d+))?", part)
            if not m:
                raise ColonMapperError(f"{path}:{lineno}: bad node range '{part}'")
            a = int(m.group(1))
            b = int(m.group(2)) if m.group(2) else a
            for node in range(min(a, b), max(a, b) + 1):
                if num_nodes is not None and node >= num_nodes:
                    raise ColonMapperError(f"{path}:{lineno}: node {node} does not exist (map has {num_nodes})")
                labels[node] = label
    return labels
