"""Retrieval benchmark files: queries, a database and each query's ground-truth positives.

Format (JSON, ``format: colonmapper-benchmark``, ``version: 1``)::

    {"name": str, "kind": "intra" | "cross", "protocol": "paper" | "groundtruth",
     "sequences": [path, ...],                 # sequence roots, referenced by index below
     "database": [[seq, frame], ...],
     "queries": [[seq, frame], ...],
     "positives": [[db_index, ...], ...]}      # one list per query
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from colonmapper.colmap_covis import load_covis, read_cluster_links, read_positive_pairs
from colonmapper.conf import load_conf
from colonmapper.data import open_sequence, read_labels
from colonmapper.errors import ColonMapperError
from colonmapper.outputs import write_json_atomic
from colonmapper.phantom import covisibility, load_coverage

_BENCHMARK = load_conf("benchmark")  # conf/benchmark.yaml: the protocols' defaults

FORMAT, VERSION = "colonmapper-benchmark", 1


def save_benchmark(path: str | Path, bench: dict, overwrite: bool = True) -> Path:
    bench = {"format": FORMAT, "version": VERSION, **bench}
    if len(bench["queries"]) != len(bench["positives"]):
        raise ColonMapperError(f"{path}: {len(bench['queries'])} queries but {len(bench['positives'])} positive lists")
    return write_json_atomic(path, bench, overwrite=overwrite)


def _is_index(v) -> bool:
    """A non-negative integer (JSON's NaN, floats and booleans are not)."""
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


def load_benchmark(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise ColonMapperError(f"{path}: benchmark file not found")
    try:
        bench = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ColonMapperError(f"{path}: not JSON ({e})") from None
    if not isinstance(bench, dict) or bench.get("format") != FORMAT:
        raise ColonMapperError(f"{path}: not a colonmapper benchmark file")
    if int(bench.get("version", 0)) > VERSION:
        raise ColonMapperError(f"{path}: benchmark version {bench['version']} is newer than this code")
    missing = [k for k in ("sequences", "database", "queries", "positives") if not isinstance(bench.get(k), list)]
    if missing:
        raise ColonMapperError(f"{path}: no '{missing[0]}' list in the benchmark")
    if not bench["queries"]:
        raise ColonMapperError(f"{path}: the benchmark holds no query")
    if len(bench["positives"]) != len(bench["queries"]):
        raise ColonMapperError(f"{path}: {len(bench['positives'])} positive lists for {len(bench['queries'])} queries")
    n_seq = len(bench["sequences"])
    for key in ("database", "queries"):
        for entry in bench[key]:
            if not (isinstance(entry, list) and len(entry) == 2 and all(map(_is_index, entry)) and entry[0] < n_seq):
                raise ColonMapperError(f"{path}: {key} entry {entry} is not [sequence index < {n_seq}, frame]")
    n_db = len(bench["database"])
    for key in ("positives", "ignore"):
        for q, items in enumerate(bench.get(key) or []):
            if not isinstance(items, list) or not all(_is_index(p) for p in items):
                raise ColonMapperError(f"{path}: query {q}'s {key} {str(items)[:60]} is not a list of database indices")
            if any(p >= n_db for p in items):
                raise ColonMapperError(f"{path}: query {q} has a {key[:-1] if key == 'positives' else key} entry "
                                       f"outside the database")  # fmt: skip
    if not any(bench["positives"]):
        raise ColonMapperError(f"{path}: no query has a positive: its mAP would mean nothing")
    return bench


def check_benchmark_frames(bench: dict, path: str | Path) -> None:
    """Every query and database entry names a frame its sequence has (before any frame is described)."""
    for s, root in enumerate(bench["sequences"]):
        have = set(int(f) for f in open_sequence(root).frame_ids)
        for key in ("queries", "database"):
            for entry in bench[key]:
                if int(entry[0]) == s and int(entry[1]) not in have:
                    raise ColonMapperError(f"{path}: {key} entry {entry}: frame {entry[1]} is not in {root}")


def build_groundtruth_benchmark(
    name: str,
    query_seq: str | Path,
    query_frames: np.ndarray,
    db_seq: str | Path,
    db_frames: np.ndarray,
    overlap: float = _BENCHMARK["overlap"],
    min_frame_gap: int = _BENCHMARK["min_frame_gap"],
    exclude_labels: tuple[str, ...] = ("none",),
) -> dict:
    """Positives from ground-truth covisibility (phantom coverage) with an overlap threshold.

    Within one sequence, database frames closer than ``min_frame_gap`` to the query are left out of its
    positives and of its ranking (they would be trivial near-duplicates): they are removed from the database
    only for that query by never being positives and by ``ignore`` lists.
    """

    q_ids, q_occ = load_coverage(query_seq)
    d_ids, d_occ = load_coverage(db_seq)
    qpos = {int(f): i for i, f in enumerate(q_ids)}
    dpos = {int(f): i for i, f in enumerate(d_ids)}
    labels_q = read_labels(Path(query_seq) / "labels.csv") if (Path(query_seq) / "labels.csv").is_file() else {}
    query_frames = [int(f) for f in query_frames if int(f) in qpos and labels_q.get(int(f)) not in exclude_labels]
    db_frames = [int(f) for f in db_frames if int(f) in dpos]
    ov = covisibility(q_occ[[qpos[f] for f in query_frames]], d_occ[[dpos[f] for f in db_frames]])
    same = Path(query_seq).resolve() == Path(db_seq).resolve()
    db_arr = np.array(db_frames)
    positives, ignore = [], []
    for i, f in enumerate(query_frames):
        pos = ov[i] >= overlap
        near = np.abs(db_arr - f) < min_frame_gap if same else np.zeros(len(db_arr), bool)
        positives.append(np.flatnonzero(pos & ~near).tolist())
        ignore.append(np.flatnonzero(near).tolist())
    sequences = [str(query_seq)] if same else [str(db_seq), str(query_seq)]
    qs = 0 if same else 1
    return {
        "name": name,
        "kind": "intra" if same else "cross",
        "protocol": "groundtruth",
        "overlap": overlap,
        "min_frame_gap": min_frame_gap if same else None,
        "sequences": sequences,
        "database": [[0, f] for f in db_frames],
        "queries": [[qs, f] for f in query_frames],
        "positives": positives,
        "ignore": ignore,
    }


def merge_benchmarks(name: str, benches: list[dict]) -> dict:
    """One benchmark of several (e.g. one per validation patient): every query ranks the union of the databases,
    keeping its own positives and ignores (indices shifted into the union)."""
    if not benches:
        raise ColonMapperError(f"{name}: no benchmark to merge")
    sequences: list[str] = []
    database, queries, positives, ignore = [], [], [], []
    for b in benches:
        seq_off, db_off = len(sequences), len(database)
        sequences += list(b["sequences"])
        database += [[s + seq_off, f] for s, f in b["database"]]
        queries += [[s + seq_off, f] for s, f in b["queries"]]
        positives += [[j + db_off for j in pos] for pos in b["positives"]]
        ign = b.get("ignore") or [[] for _ in b["queries"]]
        ignore += [[j + db_off for j in row] for row in ign]
    kinds = {b.get("kind") for b in benches}
    return {
        **{k: v for k, v in benches[0].items() if k not in ("sequences", "database", "queries", "positives", "ignore")},
        "name": name,
        "kind": kinds.pop() if len(kinds) == 1 else "mixed",
        "sequences": sequences,
        "database": database,
        "queries": queries,
        "positives": positives,
        "ignore": ignore,
    }


def _by_query(pairs) -> dict[int, set[int]]:
    manual: dict[int, set[int]] = {}
    for q, p in pairs:
        manual.setdefault(q, set()).add(p)
    return manual


def _intra_queries(db_frames, db_cluster, db_index, links, pairs, queries_per_cluster: int, link_positives: bool, rng):
    """The paper's intra queries: up to ``queries_per_cluster`` labelled frames per cluster, their positives in
    other clusters, and what their ranking leaves out (their own and linked clusters' unlabelled images)."""
    linked: dict[int, set[int]] = {}
    for a, b in links:
        linked.setdefault(a, set()).add(b)
        linked.setdefault(b, set()).add(a)
    manual = _by_query(pairs)
    queries, positives, ignore = [], [], []
    for c in np.unique(db_cluster):
        members = db_frames[db_cluster == c]
        cand = [f for f in members if int(f) in manual] or (list(members) if c in linked and link_positives else [])
        if not cand:
            continue
        linked_images = {int(i) for lc in linked.get(int(c), ()) for i in np.flatnonzero(db_cluster == lc)}
        own = set(np.flatnonzero(db_cluster == c).tolist())
        for f in rng.choice(cand, min(queries_per_cluster, len(cand)), replace=False):
            pos = {db_index[p] for p in manual.get(int(f), ()) if p in db_index and db_cluster[db_index[p]] != c}
            if link_positives:
                pos |= linked_images
            if pos:
                queries.append([0, int(f)])
                positives.append(sorted(int(i) for i in pos))
                ignore.append(sorted((own | linked_images) - pos))
    return queries, positives, ignore


def _check_pair_frames(pairs, csv_path, query_frames, db_frames, query_covis, db_covis) -> None:
    """Every labelled pair names a frame of the query sequence and one of the database sequence: a row of another
    sequence's frames is refused, never dropped without a word."""
    q, d = {int(f) for f in query_frames}, {int(f) for f in db_frames}
    for a, b in pairs:
        if a not in q or b not in d:
            which = f"query frame {a} is not a frame of {query_covis}" if a not in q else (
                f"positive frame {b} is not a frame of {db_covis}")  # fmt: skip
            raise ColonMapperError(f"{csv_path}: row {a},{b}: {which}")


def build_paper_benchmark(
    name: str,
    db_covis: str | Path,
    query_covis: str | Path | None = None,
    positives_csv: str | Path | None = None,
    queries_per_cluster: int = _BENCHMARK["queries_per_cluster"],
    seed: int = load_conf("common", "seed"),
    link_positives: bool = False,
) -> dict:
    """The paper's protocol: 3 queries per COLMAP cluster; positives are the covisible images in *other*
    clusters that a person labelled (``positives_csv``, per image). A cluster link alone makes no positive:
    the unlabelled images of linked clusters are left out of the query's ranking (``ignore``), since they may
    or may not see the same place. ``link_positives=True`` makes every image of a linked cluster a positive
    (a coarser protocol, for data with cluster links only).

    intra: ``query_covis`` is None (queries and database from one sequence, database = other clusters).
    cross: queries from ``query_covis``'s clusters, database = clusters of ``db_covis``; positives from
    ``positives_csv`` with columns ``query_frame,positive_frame`` (query in B, positive in A).
    """

    if positives_csv and not Path(positives_csv).is_file():
        raise ColonMapperError(f"{positives_csv}: file not found (positives_csv=, the labelled pairs)")
    rng = np.random.default_rng(seed)
    A = load_covis(db_covis)
    reg = A["cluster"] >= 0
    db_frames, db_cluster = A["frame_ids"][reg], A["cluster"][reg]
    db_index = {int(f): i for i, f in enumerate(db_frames)}
    database = [[0, int(f)] for f in db_frames]
    if query_covis is None:
        links = read_cluster_links(Path(db_covis).with_name("cluster_links.csv"), missing_ok=True)
        pairs = read_positive_pairs(positives_csv, missing_ok=True) if positives_csv else []
        _check_pair_frames(pairs, positives_csv, A["frame_ids"], A["frame_ids"], db_covis, db_covis)
        queries, positives, ignore = _intra_queries(db_frames, db_cluster, db_index, links, pairs,
                                                    queries_per_cluster, link_positives, rng)  # fmt: skip
        if not queries:
            raise ColonMapperError(
                f"{db_covis}: no query has a labelled positive in another cluster (give "
                f"positives_csv=..., or link_positives=true to use cluster links as positives)"
            )
        return {"name": name, "kind": "intra", "protocol": "paper", "sequences": [A["sequence"]],
                "database": database, "queries": queries, "positives": positives, "ignore": ignore}  # fmt: skip
    B = load_covis(query_covis)
    pairs = read_positive_pairs(positives_csv) if positives_csv else []
    _check_pair_frames(pairs, positives_csv, B["frame_ids"], A["frame_ids"], query_covis, db_covis)
    manual = _by_query(pairs)
    queries, positives = [], []
    b_reg = B["cluster"] >= 0
    for c in np.unique(B["cluster"][b_reg]):
        members = [int(f) for f in B["frame_ids"][b_reg][B["cluster"][b_reg] == c] if int(f) in manual]
        for f in rng.choice(members, min(queries_per_cluster, len(members)), replace=False) if members else []:
            pos = sorted(db_index[p] for p in manual[int(f)] if p in db_index)
            if pos:
                queries.append([1, int(f)])
                positives.append(pos)
    return {"name": name, "kind": "cross", "protocol": "paper", "sequences": [A["sequence"], B["sequence"]],
            "database": database, "queries": queries, "positives": positives}  # fmt: skip
