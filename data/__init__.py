"""Sequences (image folder, video, C3VD, EndoMapper, phantom), endoscope masks and region labels."""

from .labels import REGIONS, read_labels, write_labels, import_frame_labels, import_node_range_labels, label_index
from .masks import estimate_mask, load_mask, erode_mask, resolve_mask
from .sequence import Sequence, open_sequence, parse_frames

__all__ = [
    "REGIONS", "read_labels", "write_labels", "import_frame_labels", "import_node_range_labels", "label_index",
    "estimate_mask", "load_mask", "erode_mask", "resolve_mask", "Sequence", "open_sequence", "parse_frames",
]
