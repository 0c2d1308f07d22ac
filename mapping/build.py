"""Build a topological map from a sequence: descriptors (store or on the fly), matcher, node rules."""

from __future__ import annotations

import logging
import time

import numpy as np

from colonmapper.conf import load_conf
from colonmapper.data import open_sequence
from colonmapper.errors import ColonMapperError
from colonmapper.models import global_descriptors
from colonmapper.runtime import progress

from .mapfile import TopoMap, node_labels_by_majority, relative_image_paths
from .matchers import SiftMatcher
from .nodes import MapBuilder, MapperConfig, Node

logger = logging.getLogger(__name__)


FEW_NODES = 3  # fewer nodes than this is warned about
SPARSE = 0.3  # a map holding fewer than this fraction of the frames is warned about


def build_map(
    sequence,
    descriptors: np.ndarray,
    matcher,
    config: MapperConfig,
    fingerprint: str,
    labels: dict[int, str] | None = None,
) -> tuple[TopoMap, dict]:
    """Stream the sequence's frames through the node rules; ``descriptors`` rows follow ``sequence.frame_ids``."""

    if len(descriptors) != len(sequence):
        raise ColonMapperError(f"{sequence.root}: {len(descriptors)} descriptors for {len(sequence)} frames")
    t0 = time.time()
    builder = MapBuilder(matcher, config)
    row = {int(f): i for i, f in enumerate(sequence.frame_ids)}
    for fid, img in progress(sequence, total=len(sequence), desc=f"map {sequence.name}"):
        builder.add(fid, descriptors[row[fid]], img)
    nodes = builder.finish()
    secs = time.time() - t0
    if not nodes:
        raise ColonMapperError(
            f"{getattr(sequence, 'video_path', None) or sequence.root}: no node with >= {config.min_images} images; "
            f"check the matcher threshold (min_matches={config.min_matches})"
        )
    if len(nodes) < FEW_NODES:
        # a map this small cannot localize anything; usually the matcher's threshold or s_skip does not fit the
        # frames (small images give few SIFT matches)
        h, w = sequence.image_shape
        logger.warning(
            "%s: only %d node(s) from %d frames of %dx%d (%d frames discarded in nodes under %d images): lower "
            "mapping.min_matches (%d) or s_skip (%.3f), or map larger frames",
            sequence.root, len(nodes), len(sequence), w, h, sum(len(d) for d in builder.discarded),
            config.min_images, config.min_matches, config.s_skip,
        )  # fmt: skip
    in_map = sum(len(n.frames) for n in nodes)
    if in_map < SPARSE * len(sequence):
        # most frames were skipped or fell into discarded nodes: the map covers little of the video
        logger.warning(
            "%s: the map holds %d of %d frames (%d nodes): it is sparse; with n_skip=%d up to %d similar frames are "
            "skipped before each match (mapping.n_skip=0 matches every frame; a lower mapping.min_matches keeps "
            "more nodes)", sequence.root, in_map, len(sequence), len(nodes), config.n_skip, config.n_skip,
        )  # fmt: skip
    m = assemble_map(nodes, builder.edges, sequence, config, fingerprint, labels)
    sizes = np.diff(m.node_ptr)
    frames, node_labels = m.image_frames, m.node_labels.tolist()
    stats = {
        "nodes": len(nodes),
        "images_per_node_mean": float(sizes.mean()),
        "images_in_map": int(sizes.sum()),
        "discarded_nodes": len(builder.discarded),
        "last_node_left_out": len(builder.dropped_last),
        "frames": len(sequence),
        "matcher_calls": builder.matches_called,
        "seconds": secs,
        "frames_per_second": len(sequence) / max(secs, 1e-9),
        "regions": sorted(set(node_labels)),  # by each node's majority label
        "regions_of_images": sorted({(labels or {}).get(int(f), "none") for f in frames} - {"none"}),
    }
    return m, stats


def assemble_map(
    nodes: list[Node],
    edges: list[tuple[int, int]],
    sequence,
    config: MapperConfig,
    fingerprint: str,
    labels: dict[int, str] | None = None,
) -> TopoMap:
    """The map file's arrays from the node rules' output (``MapBuilder.nodes`` and its edges, plus any loop-closure
    edges); ``sequence`` (or None: a camera stream) gives the image paths the map records."""
    sizes = np.array([len(n.frames) for n in nodes])
    frames = np.concatenate([np.asarray(n.frames) for n in nodes])
    desc = np.concatenate([np.stack(n.descriptors) for n in nodes])
    node_labels = node_labels_by_majority([np.asarray(n.frames) for n in nodes], labels or {})
    return TopoMap(
        node_ptr=np.r_[0, np.cumsum(sizes)],
        image_frames=frames,
        image_desc=desc,
        node_labels=np.array(node_labels),
        edges=np.array(edges, np.int64).reshape(-1, 2),
        fingerprint=fingerprint,
        # a video's file, so that figures and re-description reopen it
        sequence_root=str(sequence.source) if sequence is not None else "",
        image_paths=relative_image_paths(sequence, frames) if sequence is not None else [],
        params=vars(config),
    )


def reextract(topomap: TopoMap, model, batch_size: int = load_conf("extract", "batch_size")) -> TopoMap:
    """Canonical maps: the same nodes and images, descriptors from another checkpoint."""
    seq = open_sequence(topomap.sequence_root)
    frames = topomap.image_frames
    # batch by batch: a map of a long video holds thousands of images, never all decoded at once
    desc = np.concatenate(
        [
            global_descriptors(
                model, np.stack([seq.read(int(f)) for f in frames[i : i + batch_size]]), batch_size=batch_size
            )
            for i in range(0, len(frames), batch_size)
        ]
    )
    fp = getattr(model, "fingerprint", None)
    if fp is None:  # a bare network, not a loaded checkpoint
        from colonmapper.models import model_fingerprint  # torch: only for a bare network (ONNX maps need none)

        fp = model_fingerprint(model)
    return TopoMap(
        topomap.node_ptr,
        topomap.image_frames,
        desc,
        topomap.node_labels,
        topomap.edges,
        fp,
        topomap.sequence_root,
        topomap.image_paths,
        topomap.params,
    )


def canonical_nodes(
    sequence, mask: np.ndarray | None, labels: dict[int, str] | None, min_matches: int, name: str = "canonical"
) -> tuple[TopoMap, dict]:
    """Nodes no descriptor decides: every frame matched to its node by SIFT (``n_skip=0``, ``s_skip=1.0``), so any
    model can be measured on the same nodes (the suite's canonical maps, the demo's validation map). The map's
    descriptors are zeros: describe its ``image_frames`` with the model to localize on it."""
    zeros = np.zeros((len(sequence), 1), np.float32)  # the descriptors only decide skips, and n_skip=0 never skips
    config = MapperConfig(s_skip=1.0, n_skip=0, min_matches=int(min_matches))
    return build_map(sequence, zeros, SiftMatcher(mask), config, name, labels)
