"""Bayes filter speed: our O(n) step against the public code's networkx prediction, and node scoring
against the bare matmul of the same shapes, all measured in this run.

    python benchmarks/localization_speed.py
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import best_of, report  # noqa: E402

from colonmapper.localization import BayesFilter, predict  # noqa: E402


def networkx_prediction(graph, posterior: np.ndarray, alpha: float = 0.05, m: int = 2) -> np.ndarray:
    """A faithful re-implementation of the public code's prediction step (the baseline)."""
    import networkx as nx

    n = len(posterior)
    out = np.zeros(n)
    nodes = list(graph.nodes)
    for j in nodes:
        near = list(nx.ego_graph(graph, j, radius=m).nodes)
        others = [i for i in nodes if i not in near]  # a comprehension over every node, as the public code does
        out[near] += (1 - alpha) / len(near) * posterior[j]
        if others:
            out[others] += alpha / len(others) * posterior[j]
    return out


def main() -> None:
    import networkx as nx

    rows = []
    rng = np.random.default_rng(0)
    for n in (1000, 3000):
        p = rng.random(n)
        p /= p.sum()
        g = nx.path_graph(n)
        base = best_of(lambda: networkx_prediction(g, p), repeat=1 if n > 1000 else 2)
        ours = best_of(lambda: predict(p), repeat=50, number=20)
        assert np.allclose(networkx_prediction(g, p), predict(p))
        rows.append(
            {"what": "prediction", "n_nodes": n, "baseline_networkx_s": base, "ours_s": ours, "speedup": base / ours}
        )
    for n in (1000, 10000):
        nodes = [rng.normal(size=(5, 256)).astype(np.float32) for _ in range(n)]
        bf = BayesFilter(nodes)
        scores = rng.random(n)
        step = best_of(lambda: bf.step_scores(scores), repeat=50, number=20)
        rows.append(
            {
                "what": "filter step (given scores)",
                "n_nodes": n,
                "ours_s": step,
                "target_s": 1e-4 if n == 1000 else 1e-3,
                "meets_target": step <= (1e-4 if n == 1000 else 1e-3),
            }
        )
        q = rng.normal(size=256).astype(np.float32)
        bare = best_of(lambda: bf.image_desc @ q, repeat=50, number=20)
        scoring = best_of(lambda: bf.scores(q), repeat=50, number=20)
        rows.append(
            {
                "what": "node scoring vs bare matmul",
                "n_nodes": n,
                "baseline_matmul_s": bare,
                "ours_s": scoring,
                "ratio": scoring / bare,
                "meets_target": scoring / bare <= 1.5,
            }
        )
    report("localization_speed", rows)


if __name__ == "__main__":
    main()
