"""Figures: PR curves of the four methods; probability evolution like the paper's figure."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from colonmapper.mapping import REGION_COLORS
from colonmapper.outputs import atomic_path
from colonmapper.pr import pr_plot
from colonmapper.runtime import pyplot


def pr_figure(summary: dict, out_png: str | Path) -> Path:
    """The four methods' PR curves, each with its run-time operating point."""
    curves = {
        m: {**summary[m]["curve"], "label": f"{m} (area {summary[m]['pr_auc']:.2f})",
            "point": (summary[m]["recall"], summary[m]["precision"])}
        for m in ("SI", "SI+R", "Bayes", "Bayes+R")
    }  # fmt: skip
    return pr_plot(curves, out_png, styles={"SI": "--", "SI+R": ":"})


def probability_figure(topomap, result: dict, frame_ids: np.ndarray, labels: dict[int, str], out_png) -> Path:

    plt = pyplot()
    t = np.arange(len(frame_ids))
    fig, axes = plt.subplots(
        4, 1, figsize=(9, 5.5), dpi=110, sharex=True, gridspec_kw={"height_ratios": [3, 2, 0.5, 0.5]}
    )
    axes[0].plot(t, result["top7"], lw=0.6)
    axes[0].set_ylabel("top-7 scores")
    axes[1].plot(t, result["p_sum"], color="k", lw=0.8)
    axes[1].fill_between(t, 0, 1, where=result["rejected"], color="red", alpha=0.15, label="rejected")
    axes[1].set_ylabel("p_sum")
    axes[1].set_ylim(0, 1.02)
    axes[1].legend(loc="upper right", fontsize=7)

    def strip(ax, labs, name):
        cols = np.array([REGION_COLORS.get(l, (150, 150, 150)) for l in labs], np.uint8)[None]
        ax.imshow(cols, aspect="auto", interpolation="nearest")
        ax.set_yticks([])
        ax.set_ylabel(name, rotation=0, ha="right", va="center", fontsize=8)

    strip(axes[2], [labels.get(int(f), "none") for f in frame_ids], "truth")
    r = result["methods"]["Bayes+R"]
    est = [str(topomap.node_labels[n]) if a else "none" for n, a in zip(r["node"], r["accepted"])]
    strip(axes[3], est, "Bayes+R")
    axes[3].set_xlabel("query frame (index)")
    fig.tight_layout()
    with atomic_path(out_png) as tmp:
        fig.savefig(tmp)
    plt.close(fig)
    return Path(out_png)
