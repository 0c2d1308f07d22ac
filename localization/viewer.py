"""``colonmapper view DIR``: one self-contained HTML page to replay a localization (or look at a map).

No server and no internet: thumbnails are embedded as JPEG data URLs, the data as JSON, the player is a few
lines of plain JavaScript. A person steps (buttons, arrow keys, slider) or plays through the query frames and
sees the frame, the Bayes+R posterior over the nodes as a bar strip, p_sum, the accepted node's images, the
ground-truth and predicted region bands with a cursor, and the map as a strip of node thumbnails with the
current belief on it. ``?frame=K`` in the page's address opens the sequence's frame K (the nearest answered
one), ``?step=K`` the K-th answered frame.
"""

from __future__ import annotations

import base64
import csv
import html
import json
import logging
from pathlib import Path

import cv2
import numpy as np

from colonmapper.conf import load_conf
from colonmapper.data import open_sequence
from colonmapper.errors import ColonMapperError
from colonmapper.mapping import REGION_COLORS, load_map
from colonmapper.outputs import load_npz, write_text_atomic
from colonmapper.schema import RULES

_THUMB = load_conf("view", "thumb")  # thumbnail width (conf/view.yaml)

logger = logging.getLogger(__name__)


def thumbnail(img: np.ndarray, size: int) -> str:
    """A JPEG data URL of an RGB image scaled to ``size`` pixels wide."""
    h, w = img.shape[:2]
    small = cv2.resize(img, (size, max(1, round(h * size / w))), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(small, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 80])
    if not ok:
        raise ColonMapperError("thumbnail could not be encoded")
    return "data:image/jpeg;base64," + base64.b64encode(buf.tobytes()).decode()


def _map_nodes(map_path: Path, thumb: int) -> tuple[list[dict], object]:
    topo = load_map(map_path)
    try:
        seq = open_sequence(topo.sequence_root)
    except ColonMapperError as e:
        raise ColonMapperError(f"{map_path}: its images cannot be read ({e})") from None
    nodes = []
    for i in range(topo.num_nodes):
        frames = topo.node_frames(i)
        pick = [int(frames[0]), int(frames[len(frames) // 2]), int(frames[-1])]
        nodes.append(
            {
                "label": str(topo.node_labels[i]),
                "frames": [int(f) for f in frames],
                "thumbs": [thumbnail(seq.read(f), thumb) for f in pick],
            }
        )
    return nodes, topo


#: thumbnail widths the page takes (query frames are twice as wide), the schema's rule for ``thumb``: past 1024 a page
#: of hundreds of frames is GBs
THUMB_RULE = RULES["thumb"]


def _number(v):
    """A finite number as itself; anything else (a string, NaN) as None, which the page shows as n/a."""
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) else None


def read_summary(path: Path) -> dict:
    """A localization's ``summary.json`` as a dict, or one line saying what it is instead."""
    try:
        summary = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ColonMapperError(f"{path}: not JSON ({str(e)[:80]})") from None
    if not isinstance(summary, dict):
        raise ColonMapperError(f"{path}: expected a JSON object, got a {type(summary).__name__}")
    return summary


def read_frame_rows(path: Path, num_nodes: int, frame_ids) -> list[tuple[int, int, bool, str]]:
    """(frame, Bayes+R node, accepted, label) per row of a localization's ``frames.csv``, each checked against the
    map and the sequence: a hand-edited or foreign file is one line naming the row."""
    if not path.is_file():
        raise ColonMapperError(f"{path}: not found (the localization's per-frame answers)")
    known = {int(f) for f in frame_ids}
    need = ("frame", "Bayes+R_node", "Bayes+R_accepted", "label")
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:
            reader = csv.DictReader(f)
            missing = [k for k in need if k not in (reader.fieldnames or [])]
            if missing:
                raise ColonMapperError(f"{path}: no '{missing[0]}' column")
            rows = []
            for lineno, row in enumerate(reader, start=2):
                where = f"{path}:{lineno}"
                try:
                    fid, node = int(row["frame"]), int(row["Bayes+R_node"])
                except (TypeError, ValueError):
                    raise ColonMapperError(f"{where}: frame and Bayes+R_node must be integers") from None
                if row["Bayes+R_accepted"] not in ("0", "1"):
                    raise ColonMapperError(f"{where}: Bayes+R_accepted '{row['Bayes+R_accepted']}': expected 0 or 1")
                if fid not in known:
                    raise ColonMapperError(f"{where}: frame {fid} is not a frame of the sequence")
                if not 0 <= node < num_nodes:
                    raise ColonMapperError(f"{where}: node {node} is not a node of the map (0 .. {num_nodes - 1})")
                rows.append((fid, node, row["Bayes+R_accepted"] == "1", str(row["label"])))
    except UnicodeDecodeError:
        raise ColonMapperError(f"{path}: not UTF-8 text") from None
    except csv.Error as e:
        raise ColonMapperError(f"{path}: not a CSV ({e})") from None
    return rows


def read_trace(path: Path, num_rows: int, num_nodes: int) -> dict[str, np.ndarray]:
    """A localization's ``trace.npz`` (p_sum, rejected, posterior per row), checked against frames.csv and the map."""
    trace = load_npz(path)
    for key in ("p_sum", "rejected", "posterior"):
        if key not in trace:
            raise ColonMapperError(f"{path}: no '{key}' array")
    shapes = {"p_sum": (num_rows,), "rejected": (num_rows,), "posterior": (num_rows, num_nodes)}
    for key, shape in shapes.items():
        if tuple(np.shape(trace[key])) != shape:
            raise ColonMapperError(
                f"{path}: '{key}' has shape {tuple(np.shape(trace[key]))}, expected {shape} (frames.csv rows, map nodes)"
            )
        if key != "rejected" and not np.all(np.isfinite(np.asarray(trace[key], np.float64))):
            raise ColonMapperError(f"{path}: '{key}' holds NaN or infinite values")
    return trace


def build_page(folder: str | Path, thumb: int = _THUMB) -> str:
    """The page for a localization output (``summary.json`` + ``trace.npz``) or a map output (``map.npz``)."""
    folder = Path(folder)
    if not THUMB_RULE.ok(thumb):  # a library call is checked as the command line is
        raise ColonMapperError(f"thumb={thumb!r}: expected {THUMB_RULE.allowed()} (pixels)")
    thumb = int(thumb)  # the rule takes 160.0 as the integer it is
    if (folder / "summary.json").is_file() and (folder / "trace.npz").is_file():
        summary = read_summary(folder / "summary.json")
        inputs = summary.get("inputs")
        if not isinstance(inputs, dict) or not inputs.get("map") or not inputs.get("sequence"):
            raise ColonMapperError(f"{folder / 'summary.json'}: written before localize recorded its inputs; rerun it")
        nodes, _ = _map_nodes(Path(inputs["map"]), thumb)
        seq = open_sequence(inputs["sequence"], format=inputs.get("format") or "auto", frames=inputs.get("frames"))
        rows = read_frame_rows(folder / "frames.csv", len(nodes), seq.frame_ids)
        trace = read_trace(folder / "trace.npz", len(rows), len(nodes))
        frames = []
        for t, (fid, node, accepted, label) in enumerate(rows):
            frames.append(
                {
                    "id": fid,
                    "img": thumbnail(seq.read(fid), 2 * thumb),
                    "truth": label,
                    "node": node,
                    "accepted": accepted,
                    "pred": nodes[node]["label"] if accepted else "none",
                    "p_sum": round(float(trace["p_sum"][t]), 4),
                    "rejected": bool(trace["rejected"][t]),
                    "posterior": [round(float(v), 4) for v in trace["posterior"][t]],
                }
            )
        title = f"localization replay: {Path(inputs['sequence']).name} in {Path(inputs['map']).parent.name}"
        methods = [
            {"method": m, **{k: _number(summary[m].get(k)) for k in ("pr_auc", "top1_accuracy", "lag_query_steps")}}
            for m in ("SI", "SI+R", "Bayes", "Bayes+R")
            if isinstance(summary.get(m), dict)
        ]
    elif (folder / "map.npz").is_file():
        nodes, _ = _map_nodes(folder / "map.npz", thumb)
        frames, title, methods = [], f"map: {folder.name} ({len(nodes)} nodes)", []
    else:
        raise ColonMapperError(f"{folder}: neither a localization output (summary.json, trace.npz) nor a map (map.npz)")
    data = {"title": title, "nodes": nodes, "frames": frames, "colors": REGION_COLORS, "methods": methods}
    return PAGE.replace("__TITLE__", html.escape(title)).replace("__DATA__", json.dumps(data).replace("<", "\\u003c"))


def write_viewer(
    folder: str | Path, out: str | Path | None = None, thumb: int = _THUMB, overwrite: bool = False
) -> Path:
    """Write the page (default ``folder/viewer.html``) and return its path."""
    out = Path(out) if out else Path(folder) / "viewer.html"
    page = build_page(folder, thumb)
    return write_text_atomic(out, page, overwrite)


PAGE = """<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>__TITLE__</title>
<style>
body { font-family: sans-serif; margin: 12px; background: #fafafa; color: #222; }
#top { display: flex; gap: 16px; align-items: flex-start; }
#frame img { width: 320px; border: 3px solid #888; }
#info div { margin: 3px 0; }
canvas { display: block; margin: 6px 0; background: #fff; border: 1px solid #ccc; }
#nodes { display: flex; overflow-x: auto; gap: 3px; padding: 4px 0; }
.node { border: 3px solid #ccc; padding: 1px; text-align: center; font-size: 10px; }
.node img { width: 64px; display: block; }
#accepted img { width: 120px; margin-right: 4px; }
button { font-size: 14px; }
</style></head>
<body>
<h3 id="title"></h3>
<div id="controls"><button id="prev">&#9664; step</button> <button id="play">play</button>
 <button id="next">step &#9654;</button> <input id="slider" type="range" min="0" value="0" style="width:400px">
 <span id="pos"></span></div>
<div id="note" style="color:#b00"></div>
<div id="top">
 <div id="frame"><img id="query" alt="query frame"></div>
 <div id="info"><div>frame <b id="frame-id"></b></div><div>truth <b id="truth"></b></div>
  <div>Bayes+R <b id="pred"></b> (node <span id="node"></span>)</div><div>p_sum <b id="psum"></b></div>
  <div id="rejected"></div><div id="accepted"></div></div>
</div>
<div>posterior over the nodes</div><canvas id="posterior" width="900" height="90"></canvas>
<div>regions: truth (top), Bayes+R (bottom)</div><canvas id="bands" width="900" height="36"></canvas>
<div>map</div><div id="nodes"></div>
<table id="methods"></table>
<script id="data" type="application/json">__DATA__</script>
<script>
const D = JSON.parse(document.getElementById("data").textContent);
const rgb = l => { const c = D.colors[l] || [150, 150, 150]; return `rgb(${c[0]},${c[1]},${c[2]})`; };
document.getElementById("title").textContent = D.title;
const strip = document.getElementById("nodes");
D.nodes.forEach((n, i) => {
  const d = document.createElement("div"); d.className = "node"; d.id = "node-" + i;
  d.style.borderColor = rgb(n.label);
  const im = document.createElement("img"); im.src = n.thumbs[1]; im.alt = "node " + i;  // data only as text and
  d.appendChild(im); d.appendChild(document.createTextNode(`${i} ${n.label}`));        // properties, never as HTML
  strip.appendChild(d);
});
// each method's PR area, top-1 region accuracy and lag (query steps its regions trail the labels by)
const table = document.getElementById("methods");
if ((D.methods || []).length) {
  const row = cells => { const tr = table.insertRow(); cells.forEach(c => { tr.insertCell().textContent = c; }); };
  const f = v => (v == null) ? "n/a" : v.toFixed(3);
  row(["method", "PR area", "top-1 accuracy", "lag (steps)"]);
  D.methods.forEach(m => row([m.method, f(m.pr_auc), f(m.top1_accuracy),
                              m.lag_query_steps == null ? "n/a" : String(m.lag_query_steps)]));
}
let t = 0, timer = null;
const N = D.frames.length;
const slider = document.getElementById("slider"); slider.max = Math.max(0, N - 1);
function bands() {
  const c = document.getElementById("bands"), g = c.getContext("2d"), w = c.width / Math.max(1, N);
  D.frames.forEach((f, i) => { g.fillStyle = rgb(f.truth); g.fillRect(i * w, 0, w + 1, 16);
    g.fillStyle = rgb(f.pred); g.fillRect(i * w, 18, w + 1, 16); });
  g.fillStyle = "#000"; g.fillRect(t * w, 0, Math.max(2, w), 36);
}
function show(k) {
  if (!N) return;
  t = Math.max(0, Math.min(N - 1, k)); const f = D.frames[t];
  document.getElementById("query").src = f.img;
  document.getElementById("query").style.borderColor = f.accepted ? rgb(f.pred) : "#888";
  document.getElementById("frame-id").textContent = f.id;
  document.getElementById("truth").textContent = f.truth;
  document.getElementById("pred").textContent = f.accepted ? f.pred : "not localized";
  document.getElementById("node").textContent = f.node;
  document.getElementById("psum").textContent = f.p_sum.toFixed(3);
  document.getElementById("rejected").textContent = f.rejected ? "rejected (wall / fluid)" : "";
  const acc = document.getElementById("accepted"); acc.replaceChildren();
  if (f.accepted) D.nodes[f.node].thumbs.forEach(s => { const im = document.createElement("img");
    im.src = s; im.alt = "accepted node image"; acc.appendChild(im); });
  const c = document.getElementById("posterior"), g = c.getContext("2d");
  g.clearRect(0, 0, c.width, c.height);
  const w = c.width / f.posterior.length, top = Math.max(...f.posterior, 1e-9);
  f.posterior.forEach((p, i) => { g.fillStyle = rgb(D.nodes[i].label);
    const h = (c.height - 2) * p / top; g.fillRect(i * w, c.height - h, Math.max(1, w - 1), h); });
  D.nodes.forEach((n, i) => { const e = document.getElementById("node-" + i);
    e.style.background = `rgba(0,0,0,${(0.8 * f.posterior[i] / top).toFixed(3)})`; });
  const cur = document.getElementById("node-" + f.node);  // keep the reported node in view on the map strip
  strip.scrollLeft = cur.offsetLeft - strip.offsetLeft - strip.clientWidth / 2 + cur.offsetWidth / 2;
  D.nodes.forEach((n, i) => { document.getElementById("node-" + i).style.outline = i === f.node && f.accepted ? "3px solid #000" : ""; });
  document.body.dataset.frame = f.id; document.body.dataset.posterior = f.posterior.join(",");
  document.getElementById("pos").textContent = `${t + 1} / ${N}`; slider.value = t; bands();
}
document.getElementById("prev").onclick = () => show(t - 1);
document.getElementById("next").onclick = () => show(t + 1);
slider.oninput = () => show(+slider.value);
document.getElementById("play").onclick = () => {
  if (timer) { clearInterval(timer); timer = null; return; }
  timer = setInterval(() => { if (t >= N - 1) { clearInterval(timer); timer = null; } else show(t + 1); }, 150);
};
document.addEventListener("keydown", e => { if (e.key === "ArrowRight") show(t + 1); if (e.key === "ArrowLeft") show(t - 1); });
if (!N) document.getElementById("controls").style.display = "none";
// ?frame=K: the sequence's frame K (or the nearest answered one); ?step=K: the K-th answered frame
// a number is read whole (decimal digits only, in range), never in part: ?step=0x10 or ?step=1e309 opens the first
// frame and says why
const Q = new URLSearchParams(location.search);
const notes = [];
function wholeInt(name, hi) {
  const v = Q.get(name);
  if (v === null) return null;
  if (/^[0-9]{1,15}$/.test(v) && Number(v) <= hi) return Number(v);
  notes.push(`?${name}=${v}: expected an integer from 0 to ${hi}; showing the first frame`);
  return null;
}
let start = wholeInt("step", Math.max(N - 1, 0)) ?? 0;
const lastId = N ? Math.max(...D.frames.map(f => f.id)) : 0;
const k = Q.get("frame") !== null && N ? wholeInt("frame", lastId) : null;
if (k !== null) {
  start = 0;
  D.frames.forEach((f, i) => { if (Math.abs(f.id - k) < Math.abs(D.frames[start].id - k)) start = i; });
} else if (Q.get("frame") !== null) start = 0;
document.getElementById("note").textContent = notes.join(" ");
show(start);
</script></body></html>
"""
