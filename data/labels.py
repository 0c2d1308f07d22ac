"""Region labels: the vocabulary, the ``frame,label`` CSV, and the public ColonMapper label formats."""

from __future__ import annotations

import csv
import io
import re
from pathlib import Path
from typing import Iterable, Mapping

import yaml

from colonmapper.errors import ColonMapperError
from colonmapper.outputs import write_text_atomic

#: Anatomical regions in order from the deepest point (cecum) to the anus, then the special labels.
REGIONS: tuple[str, ...] = (
    "cecum",
    "ascending",
    "transverse",
    "descending",
    "sigmoid",
    "rectum",
    "retroflexure",
    "none",
)
_ALIASES = {
    "retroflexion": "retroflexure",
    "ascendent": "ascending",
    "descendent": "descending",
    "sigma": "sigmoid",
    "caecum": "cecum",
}


def label_index(label: str) -> int:
    return REGIONS.index(label)


def normalise_label(value: str, where: str = "") -> str:
    v = value.strip().lower()
    v = _ALIASES.get(v, v)
    if v not in REGIONS:
        raise ColonMapperError(f"{where}unknown label '{value}' (expected one of {', '.join(REGIONS)})")
    return v


def _read_text(path: Path, what: str = "labels file") -> str:
    """A label-like text file's content, or one line saying why it cannot be read."""
    if not path.is_file():
        raise ColonMapperError(f"{path}: {what} not found")
    try:
        return path.read_text(encoding="utf-8-sig")  # a spreadsheet's byte-order mark is not content
    except UnicodeDecodeError:
        raise ColonMapperError(f"{path}: {what} is not UTF-8 text") from None


def load_label_map(spec: str | Path | Mapping[str, str] | None) -> dict[str, str]:
    """Annotator string -> region: a dict, or a file (JSON or YAML mapping, or a two-column CSV ``text,label``).

    Keys match case-insensitively after stripping; every value must be a region name (or an alias).
    """
    if spec is None or (isinstance(spec, str) and not spec):
        return {}
    where = ""
    if isinstance(spec, Mapping):
        raw = dict(spec)
    else:
        path = Path(spec)
        where = f"{path}: "
        text = _read_text(path, "label map")
        if path.suffix.lower() == ".csv":
            rows = [r for r in csv.reader(io.StringIO(text)) if r and any(c.strip() for c in r)]
            if rows and [c.strip().lower() for c in rows[0][:2]] == ["text", "label"]:
                rows = rows[1:]
            bad = next((r for r in rows if len(r) != 2), None)
            if bad is not None:
                raise ColonMapperError(f"{path}: expected two columns 'text,label', got {bad}")
            raw = {r[0]: r[1] for r in rows}
        else:
            try:
                raw = yaml.safe_load(text)  # JSON is YAML too
            except yaml.YAMLError as e:
                raise ColonMapperError(f"{path}: not a JSON/YAML mapping ({str(e).splitlines()[0]})") from None
            if not isinstance(raw, dict):
                raise ColonMapperError(f"{path}: expected a mapping 'annotator text: region'")
    return {str(k).strip().lower(): normalise_label(str(v), f"{where}label map '{k}': ") for k, v in raw.items()}


def _to_regions(raw: Mapping[int, str], label_map: Mapping[str, str], path: Path) -> dict[int, str]:
    """Map annotator strings to regions: the label map first, then the vocabulary; all unmapped ones in one error."""
    out: dict[int, str] = {}
    unmapped: dict[str, int] = {}
    for key, value in raw.items():
        v = value.strip()
        region = label_map.get(v.lower())
        if region is None:
            alias = _ALIASES.get(v.lower(), v.lower())
            region = alias if alias in REGIONS else None
        if region is None:
            unmapped[v] = unmapped.get(v, 0) + 1
        else:
            out[key] = region
    if unmapped:
        listed = ", ".join(f"'{t}' ({n}x)" for t, n in list(unmapped.items())[:8])
        raise ColonMapperError(
            f"{path}: {len(unmapped)} label text(s) not in the region vocabulary "
            f"({', '.join(REGIONS)}): {listed}{' ...' if len(unmapped) > 8 else ''}; "
            f"map them with label_map=FILE"
        )
    return out


def read_labels(
    path: str | Path, frame_ids: Iterable[int] | None = None, label_map: str | Path | Mapping[str, str] | None = None
) -> dict[int, str]:
    """Read a ``frame,label`` CSV. With ``frame_ids``, a label for a frame that does not exist is an error."""
    path = Path(path)
    if not path.is_file():
        raise ColonMapperError(f"{path}: labels file not found")
    raw: dict[int, str] = {}
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:  # BOM of a spreadsheet export; csv reads CRLF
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
                    raise ColonMapperError(
                        f"{path}:{lineno}: frame id '{row[0] if row else ''}' is not an integer"
                    ) from None
                if frame in raw:
                    raise ColonMapperError(f"{path}:{lineno}: frame {frame} labelled twice")
                raw[frame] = row[1] if len(row) > 1 else ""
    except UnicodeDecodeError:
        raise ColonMapperError(f"{path}: labels file is not UTF-8 text") from None
    labels = _to_regions(raw, load_label_map(label_map), path)
    _check_frames(path, labels, frame_ids)
    return labels


def _check_frames(path: Path, labels: Mapping[int, str], frame_ids: Iterable[int] | None) -> None:
    if frame_ids is None:
        return
    known = set(int(i) for i in frame_ids)
    missing = sorted(set(labels) - known)
    if missing:
        raise ColonMapperError(
            f"{path}: label for frame {missing[0]} which does not exist in the sequence ({len(missing)} such frame(s))"
        )


def write_labels(path: str | Path, labels: Mapping[int, str], overwrite: bool = True) -> Path:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["frame", "label"])
    for frame in sorted(labels):
        w.writerow([int(frame), normalise_label(labels[frame])])
    return write_text_atomic(path, buf.getvalue(), overwrite=overwrite)


def subsample_frames(spec: str | None, where: str = "") -> tuple[int, int | None, int]:
    """``start:stop:step`` of the frames a label file's image numbers count (``4981::5``: image k is frame 4981+5k)."""
    if spec is None or str(spec).strip() in ("", ":", "::"):
        return 0, None, 1
    parts = str(spec).split(":")
    try:
        vals = [int(p) if p.strip() else None for p in parts] + [None] * (3 - len(parts))
    except ValueError:
        raise ColonMapperError(f"{where}frames='{spec}': expected start:stop:step integers") from None
    if len(parts) > 3 or (vals[2] is not None and vals[2] <= 0) or (vals[0] is not None and vals[0] < 0):
        raise ColonMapperError(f"{where}frames='{spec}': expected start:stop:step with start >= 0 and step >= 1")
    return vals[0] or 0, vals[1], vals[2] or 1


def import_frame_labels(
    path: str | Path,
    frame_ids: Iterable[int] | None = None,
    frames: str | None = None,
    label_map: str | Path | Mapping[str, str] | None = None,
) -> dict[int, str]:
    """Import the authors' per-frame format: lines ``12: transverse``; a value starting with N is none.

    Their image numbers count the frames they sampled, not the video's: ``frames="4981::5"`` says image k is
    frame 4981 + 5k (EndoMapper Seq_027 in the public release); without it the number is the frame id.
    ``label_map`` maps the annotator's strings onto the region vocabulary (:func:`load_label_map`).
    """
    path = Path(path)
    lines = _read_text(path).splitlines()
    start, stop, step = subsample_frames(frames, f"{path}: ")
    lmap = load_label_map(label_map)
    raw: dict[int, str] = {}
    for lineno, line in enumerate(lines, start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        m = re.fullmatch(r"(\d+)\s*:\s*(\S.*)", line)
        if not m:
            raise ColonMapperError(f"{path}:{lineno}: expected 'frame: label', got '{line}'")
        frame = start + int(m.group(1)) * step
        if stop is not None and frame >= stop:
            raise ColonMapperError(f"{path}:{lineno}: image {m.group(1)} is frame {frame}, past frames='{frames}'")
        if frame in raw:
            raise ColonMapperError(f"{path}:{lineno}: image {m.group(1)} labelled twice")
        value = m.group(2).strip()
        # the authors write 'N' or 'N - previous_label' for frames without correspondence
        raw[frame] = "none" if value.startswith("N") and value.lower() not in lmap else value
    labels = _to_regions(raw, lmap, path)
    _check_frames(path, labels, frame_ids)
    return labels


def load_frame_labels(
    path: str | Path,
    frame_ids: Iterable[int] | None = None,
    frames: str | None = None,
    label_map: str | Path | Mapping[str, str] | None = None,
) -> dict[int, str]:
    """Frame labels from either format: this project's ``frame,label`` CSV or the authors' ``n: label`` lines."""
    path = Path(path)
    if not path.is_file():
        raise ColonMapperError(f"{path}: labels file not found")
    with open(path, "rb") as f:
        first = f.readline().decode("utf-8-sig", "replace").strip()
    if first.replace(" ", "").startswith("frame,label"):
        if frames:
            raise ColonMapperError(
                f"{path}: a frame,label CSV holds frame ids; labels_frames= is for the authors' 'n: label' files"
            )
        return read_labels(path, frame_ids, label_map)
    return import_frame_labels(path, frame_ids, frames, label_map)


def import_node_range_labels(
    path: str | Path, num_nodes: int | None = None, label_map: str | Path | Mapping[str, str] | None = None
) -> dict[int, str]:
    """Import node-range lines ``transverse: 10-25, 40-44`` (inclusive ranges of node ids)."""
    lmap = load_label_map(label_map)
    path = Path(path)
    labels: dict[int, str] = {}
    for lineno, line in enumerate(_read_text(path).splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if ":" not in line:
            raise ColonMapperError(f"{path}:{lineno}: expected 'label: a-b, c-d', got '{line}'")
        name, ranges = line.split(":", 1)
        label = lmap.get(name.strip().lower()) or normalise_label(name, f"{path}:{lineno}: ")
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
