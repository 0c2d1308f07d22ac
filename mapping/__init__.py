"""Topological mapping: node creation, matchers, the map file and its figure."""

from .build import assemble_map, build_map, canonical_nodes, reextract
from .figures import REGION_COLORS, map_figure
from .mapfile import TopoMap, load_map, node_labels_by_majority, relative_image_paths
from .matchers import MATCHERS, DiskLightGlueMatcher, LoFTRMatcher, SiftMatcher, build_matcher
from .nodes import MapBuilder, MapperConfig, Node, keyframe_positions
from .step import map_canonical, map_sequence, mapper_config, matcher_threshold

__all__ = [
    "assemble_map",
    "REGION_COLORS",
    "map_figure",
    "mapper_config",
    "matcher_threshold",
    "MapBuilder",
    "keyframe_positions",
    "MapperConfig",
    "Node",
    "build_map",
    "canonical_nodes",
    "reextract",
    "TopoMap",
    "load_map",
    "node_labels_by_majority",
    "relative_image_paths",
    "LoFTRMatcher",
    "DiskLightGlueMatcher",
    "SiftMatcher",
    "build_matcher",
    "MATCHERS",
    "map_sequence",
    "map_canonical",
]
