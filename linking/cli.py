"""CLI of ``colonmapper link``, ``covis suggest`` and ``label``: each parses its config and calls one step function."""

from __future__ import annotations

from omegaconf import DictConfig, OmegaConf

from colonmapper.errors import ColonMapperError

from .labelling import label
from .link import link
from .suggest import suggest_links


def run_link(cfg: DictConfig) -> None:
    """``colonmapper link``: parses and calls :func:`colonmapper.linking.link.link`."""
    covis = [cfg.covis] if isinstance(cfg.covis, str) else list(cfg.covis)
    if not covis:
        raise ColonMapperError("link needs covis=[covis.npz,...]")
    s = link(
        covis,
        cfg.out,
        checkpoint=cfg.checkpoint,
        conf=OmegaConf.to_container(cfg.link),
        device=cfg.device,
        into_covis=bool(cfg.into_covis),
        overwrite=bool(cfg.overwrite),
    )
    for row in s["sequences"]:
        graph = f"; map of {row['map_nodes']} nodes, {row['map_loops']} loop edge(s)" if "map_nodes" in row else ""
        print(f"{row['name']}: {row['clusters']} clusters, {row['links']} links of {row['pairs']} pairs{graph}")
        if "positives" in row:
            truth = f" ({row['positives_precision']:.0%} true by ground truth)" if "positives_precision" in row else ""
            print(f"{row['name']}: {row['positives']} matcher-verified positive frame pairs{truth}")
    ev = s.get("evaluation")
    if ev:
        print(
            f"against ground truth: precision {ev['precision']:.3f} recall {ev['recall']:.3f} at threshold "
            f"{ev['threshold']:.2f} ({ev['false_links']} false, {ev['missed_links']} missed), AP {ev['ap']:.3f}"
        )
    print(f"wrote {cfg.out}/<sequence>/cluster_links.csv and links.json, {cfg.out}/summary.json")


def suggest(cfg: DictConfig) -> None:
    """``colonmapper covis suggest``: parses and calls :func:`colonmapper.linking.suggest.suggest_links`."""
    r = suggest_links(cfg.covis, cfg.out, cfg.checkpoint, int(cfg.top), cfg.device, bool(cfg.overwrite))
    print(
        f"wrote {r['csv']} and {r['images']} pair images; confirmed links go to "
        f"a cluster_links CSV (cluster_a,cluster_b)"
    )


def run_label(cfg: DictConfig) -> None:
    """``colonmapper label``: parses and calls :func:`colonmapper.linking.labelling.label`."""

    conf = {k: OmegaConf.to_container(v) if isinstance(v, DictConfig) else v for k, v in cfg.items()
            if k in ("matcher", "queries_per_cluster", "shortlist", "candidates", "mask", "port", "host")}  # fmt: skip
    out = label(conf, str(cfg.covis), str(cfg.checkpoint), cfg.out, query_covis=cfg.query_covis,
                device=cfg.device, overwrite=bool(cfg.overwrite), serve=bool(cfg.page))  # fmt: skip
    print(f"wrote {out}/draft.json, answers.json, positives.csv, cluster_links.csv")
