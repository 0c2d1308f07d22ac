"""COLMAP covisibility mining: pycolmap reconstruction per sequence, covisibility graphs, manual links."""

from .covisibility import (
    cluster_links_from_groundtruth,
    cluster_overlap_from_groundtruth,
    covisible_pairs,
    from_reconstructions,
    groundtruth_covis,
    groundtruth_cross_covis,
    linked_clusters,
    load_covis,
    load_cross_covis,
    pair_overlap_from_groundtruth,
    read_cluster_links,
    read_positive_pairs,
    save_covis,
    save_cross_covis,
    write_pairs_csv,
)
from .model_import import find_models, import_models
from .reconstruct import default_conf, reconstruct_all, reconstruct_sequence

__all__ = [
    "cluster_links_from_groundtruth",
    "cluster_overlap_from_groundtruth",
    "covisible_pairs",
    "from_reconstructions",
    "groundtruth_covis",
    "groundtruth_cross_covis",
    "load_cross_covis",
    "save_cross_covis",
    "linked_clusters",
    "load_covis",
    "pair_overlap_from_groundtruth",
    "read_cluster_links",
    "read_positive_pairs",
    "save_covis",
    "write_pairs_csv",
    "default_conf",
    "find_models",
    "import_models",
    "reconstruct_all",
    "reconstruct_sequence",
]
