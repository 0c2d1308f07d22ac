"""Sequences (image folder, video, C3VD, EndoMapper, phantom), endoscope masks and region labels."""

from .cache import FrameCache
from .calibration import (
    backproject,
    project_opencv_fisheye,
    read_calibration,
    scaramuzza_from_equidistant,
    scaramuzza_intrinsics,
    write_c3vd_calibration,
)
from .labels import (
    REGIONS,
    import_frame_labels,
    import_node_range_labels,
    label_index,
    load_frame_labels,
    load_label_map,
    read_labels,
    write_labels,
)
from .masks import erode_mask, estimate_mask, load_mask, resolve_mask
from .sequence import Sequence, natural_key, open_sequence, parse_frames

__all__ = [
    "project_opencv_fisheye",
    "scaramuzza_from_equidistant",
    "scaramuzza_intrinsics",
    "write_c3vd_calibration",
    "natural_key",
    "REGIONS",
    "read_labels",
    "write_labels",
    "import_frame_labels",
    "import_node_range_labels",
    "label_index",
    "load_frame_labels",
    "load_label_map",
    "backproject",
    "read_calibration",
    "estimate_mask",
    "load_mask",
    "erode_mask",
    "resolve_mask",
    "Sequence",
    "FrameCache",
    "open_sequence",
    "parse_frames",
]
