"""``colonmapper label``: a person labels the paper's benchmark on a local page.

The paper's benchmark (Seq_027, Seq_035) was made by hand: 3 queries per COLMAP cluster, and for each query every
covisible image in another cluster marked. This step makes that work short and safe:

1. a **draft** (``draft.json``): ``queries_per_cluster`` evenly spaced queries per cluster; for each, the database
   images of other clusters (or of the other sequence: ``query_covis=``) ranked by a checkpoint's similarity, the
   best ``shortlist`` verified by the matcher, and the ``candidates`` with most inliers kept, their matches stored;
2. a **page** on 127.0.0.1 (no internet assets) that shows the query beside each candidate with the matches drawn,
   takes yes / no / skip from the keyboard (y / n / s, backspace: back) or the mouse, links two clusters (l), and
   shows progress;
3. every answer is saved at once (``answers.json``, atomically), with ``positives.csv`` (``query_frame,
   positive_frame``) and ``cluster_links.csv`` rewritten from it: closing the page loses nothing, and a reopened
   page continues at the first unanswered candidate.

Then ``colonmapper benchmark protocol=paper database_covis=... positives_csv=OUT/positives.csv`` builds the
benchmark.
"""

from __future__ import annotations

import json
import logging
import re
import sys
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import cv2
import numpy as np

from colonmapper.colmap_covis import load_covis, write_pairs_csv
from colonmapper.conf import load_conf
from colonmapper.data import open_sequence, resolve_mask
from colonmapper.errors import ColonMapperError
from colonmapper.local_pages import PageGuard, check_host
from colonmapper.mapping import build_matcher
from colonmapper.models import global_descriptors, open_describer
from colonmapper.outputs import prepare_output_dir, write_json_atomic
from colonmapper.runtime import progress

logger = logging.getLogger(__name__)

DRAFT_FORMAT = "colonmapper-label-draft"
ANSWERS = ("yes", "no", "skip")
# conf/label.yaml with its matcher group's default (conf/matcher/sift.yaml), as the CLI composes it
default_conf = {**load_conf("label"), "matcher": load_conf("matcher/sift")}
#: the matches drawn per candidate (the strongest ones are as telling as all of them, and the page stays small)
MAX_DRAWN_MATCHES = 60


def load_json(path: Path):
    """A JSON file's content, or one line naming the file and why it cannot be read."""
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ColonMapperError(f"{path}: not readable JSON ({str(e)[:100]})") from None


def _cluster_queries(frames: np.ndarray, cluster: np.ndarray, per_cluster: int) -> list[tuple[int, int]]:
    """(frame, cluster) of ``per_cluster`` evenly spaced frames of each registered cluster."""
    out = []
    for c in np.unique(cluster[cluster >= 0]):
        members = frames[cluster == c]
        pick = np.unique(np.linspace(0, len(members) - 1, min(per_cluster, len(members))).round().astype(int))
        out += [(int(members[i]), int(c)) for i in pick]
    return out


def build_draft(conf: dict, covis: str, checkpoint: str, query_covis: str | None = None, device: str = "auto") -> dict:
    """The queries and their ranked, verified candidates (see the module's docstring)."""
    db = load_covis(covis)
    qcv = load_covis(query_covis) if query_covis else db
    db_seq = open_sequence(db["sequence"])
    q_seq = db_seq if query_covis is None else open_sequence(qcv["sequence"])
    reg = db["cluster"] >= 0
    db_frames, db_cluster = db["frame_ids"][reg].astype(int), db["cluster"][reg].astype(int)
    q_reg = qcv["cluster"] >= 0
    queries = _cluster_queries(qcv["frame_ids"][q_reg].astype(int), qcv["cluster"][q_reg].astype(int),
                               int(conf["queries_per_cluster"]))  # fmt: skip
    if not queries or not len(db_frames):
        raise ColonMapperError(f"{query_covis or covis}: no registered cluster to draw queries from")
    model = open_describer(checkpoint, device)
    registered = open_sequence(db["sequence"])
    registered.frame_ids = db_frames  # the database: the registered frames, described as any sequence is
    _, db_desc = global_descriptors(model, registered)
    q_desc = global_descriptors(model, np.stack([q_seq.read(f) for f, _ in queries]))
    matcher = build_matcher(dict(conf["matcher"]), resolve_mask(conf["mask"], db_seq), device="cpu")
    out = []
    for (qf, qc), qd in progress(list(zip(queries, q_desc)), desc="label draft"):
        sim = db_desc @ qd
        admissible = (db_cluster != qc) if query_covis is None else np.ones(len(db_frames), bool)
        order = [i for i in np.argsort(-sim, kind="stable") if admissible[i]][: int(conf["shortlist"])]
        q_img = q_seq.read(qf)
        cands = []
        for i in order:
            a, b = matcher.inlier_matches(q_img, db_seq.read(int(db_frames[i])))
            keep = range(min(len(a), MAX_DRAWN_MATCHES))
            cands.append({"frame": int(db_frames[i]), "cluster": int(db_cluster[i]), "similarity": round(float(sim[i]), 4),
                          "inliers": int(len(a)),
                          "matches": [[round(float(v), 1) for v in (*a[k], *b[k])] for k in keep]})  # fmt: skip
        cands.sort(key=lambda c: (-c["inliers"], -c["similarity"]))  # verified first, then by similarity
        out.append({"frame": qf, "cluster": qc, "candidates": cands[: int(conf["candidates"])]})
    return {
        "format": DRAFT_FORMAT,
        "version": 1,
        "database": {"covis": str(covis), "sequence": str(db["sequence"])},
        "query": {"covis": str(query_covis or covis), "sequence": str(qcv["sequence"])},
        "checkpoint": str(checkpoint),
        "fingerprint": getattr(model, "fingerprint", None),
        "settings": {k: conf[k] for k in ("queries_per_cluster", "shortlist", "candidates")},
        "queries": out,
    }


class Labels:
    """The draft and the person's answers, saved on every change: ``answers.json`` (the record), and
    ``positives.csv`` / ``cluster_links.csv`` (what ``benchmark protocol=paper`` reads) derived from it."""

    def __init__(self, out: Path):
        self.out = out
        self.draft = load_json(out / "draft.json")
        if not isinstance(self.draft, dict) or self.draft.get("format") != DRAFT_FORMAT:
            raise ColonMapperError(f"{out / 'draft.json'}: not a labelling draft")
        queries = self.draft["queries"]
        self.clusters = {int(q["cluster"]) for q in queries} | {
            int(c["cluster"]) for q in queries for c in q["candidates"]
        }
        stored = load_json(out / "answers.json") if (out / "answers.json").is_file() else {}
        self.answers, self.links = self._stored(stored, out / "answers.json")
        self.lock = threading.Lock()

    def _stored(self, stored, path: Path) -> tuple[dict[str, str], set[tuple[int, int]]]:
        """The saved answers and links, each checked against the draft: a file of another draft, or not of this
        shape, is refused in one line instead of being kept and counted."""
        if not isinstance(stored, dict) or not isinstance(stored.get("answers", {}), dict):
            raise ColonMapperError(f"{path}: expected an object with 'answers' (query:candidate -> answer) and 'links'")
        answers = {k: v for k, v in (stored.get("answers") or {}).items() if v in ANSWERS}
        for k in answers:
            q, _, c = str(k).partition(":")
            if not (q.isascii() and c.isascii() and q.isdigit() and c.isdigit() and self._in_draft(int(q), int(c))):
                raise ColonMapperError(f"{path}: answer '{k}' names a query or candidate the draft lacks")
        links = set()
        for pair in stored.get("links") or []:
            if not (isinstance(pair, list) and len(pair) == 2 and all(self._is_cluster(v) for v in pair)):
                raise ColonMapperError(f"{path}: link {pair!r} is not two clusters of the draft")
            links.add(tuple(sorted(int(v) for v in pair)))
        return answers, links

    def _in_draft(self, query: int, candidate: int) -> bool:
        queries = self.draft["queries"]
        return 0 <= query < len(queries) and 0 <= candidate < len(queries[query]["candidates"])

    def _is_cluster(self, value) -> bool:
        return type(value) is int and value in self.clusters

    @staticmethod
    def key(query: int, candidate: int) -> str:
        return f"{query}:{candidate}"

    def answer(self, query: int, candidate: int, value: str) -> dict:
        if value not in (*ANSWERS, "clear"):
            raise ColonMapperError(f"answer '{value}': expected one of {', '.join(ANSWERS)} or clear")
        if type(query) is not int or type(candidate) is not int or not self._in_draft(query, candidate):
            raise ColonMapperError(f"query {query!r}, candidate {candidate!r}: not in the draft")
        with self.lock:
            if value == "clear":
                self.answers.pop(self.key(query, candidate), None)
            else:
                self.answers[self.key(query, candidate)] = value
            self._save()
            return self.progress()

    def link(self, a: int, b: int, on: bool = True) -> dict:
        if not (self._is_cluster(a) and self._is_cluster(b)):
            raise ColonMapperError(f"clusters {a!r} and {b!r}: not both clusters of the draft")
        if type(on) is not bool:
            raise ColonMapperError(f"on={on!r}: expected true or false")
        if a == b:
            raise ColonMapperError(f"clusters {a} and {b}: a cluster is not linked to itself")
        with self.lock:
            (self.links.add if on else self.links.discard)(tuple(sorted((int(a), int(b)))))
            self._save()
            return self.progress()

    def positives(self) -> list[tuple[int, int]]:
        out = []
        for qi, q in enumerate(self.draft["queries"]):
            for ci, c in enumerate(q["candidates"]):
                if self.answers.get(self.key(qi, ci)) == "yes":
                    out.append((int(q["frame"]), int(c["frame"])))
        return out

    def progress(self) -> dict:
        qs = self.draft["queries"]
        done = sum(
            all(self.key(qi, ci) in self.answers for ci in range(len(q["candidates"]))) for qi, q in enumerate(qs)
        )
        return {"queries": len(qs), "queries_done": done, "answered": len(self.answers),
                "candidates": sum(len(q["candidates"]) for q in qs), "positives": len(self.positives()),
                "links": len(self.links)}  # fmt: skip

    def _save(self) -> None:
        write_json_atomic(self.out / "answers.json", {"answers": self.answers, "links": sorted(self.links)})
        write_pairs_csv(self.out / "positives.csv", self.positives(), ("query_frame", "positive_frame"))
        write_pairs_csv(self.out / "cluster_links.csv", sorted(self.links), ("cluster_a", "cluster_b"))

    def state(self) -> dict:
        return {"draft": self.draft, "answers": self.answers, "links": sorted(self.links), "progress": self.progress()}


#: an image the page asks for: /q/<frame>.jpg (a query) or /d/<frame>.jpg (a candidate), ASCII digits only
IMAGE_PATH = re.compile(r"/([qd])/([0-9]{1,9})\.jpg")
MAX_BODY = 10_000  # bytes of a POST body: an answer or a link is a few dozen


def _no_constant(name: str):
    raise ValueError(f"{name}: not a number the page sends")


def _jpeg(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])
    if not ok:
        raise ColonMapperError("an image could not be encoded")
    return buf.tobytes()


def make_server(labels: Labels, port: int = 0, guard: PageGuard | None = None) -> ThreadingHTTPServer:
    """The page's server on ``guard.host`` (127.0.0.1; ``port`` 0: any free one): the page, the state, images,
    answers, each only to a request with the guard's token, Host and Origin (:class:`PageGuard`)."""
    guard = guard or PageGuard("127.0.0.1")
    seqs = {
        "q": open_sequence(labels.draft["query"]["sequence"]),
        "d": open_sequence(labels.draft["database"]["sequence"]),
    }
    allowed = {"q": {int(q["frame"]) for q in labels.draft["queries"]},
               "d": {int(c["frame"]) for q in labels.draft["queries"] for c in q["candidates"]}}  # fmt: skip

    class Handler(BaseHTTPRequestHandler):
        def log_message(self, fmt, *args):  # the console stays quiet; errors are answered to the page
            logger.debug("label page: " + fmt, *args)

        def _send(self, code: int, body: bytes, kind: str) -> None:
            self.send_response(code)
            self.send_header("Content-Type", kind)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def _json(self, obj, code: int = 200) -> None:
            self._send(code, json.dumps(obj).encode(), "application/json")

        def _refused(self) -> bool:
            refusal = guard.refusal(self.command, self.path, self.headers)
            if refusal is not None:
                self._json({"error": refusal[1]}, refusal[0])
            return refusal is not None

        def do_GET(self):
            if self._refused():
                return None
            path = self.path.split("?")[0]
            if path == "/":
                return self._send(200, PAGE.encode(), "text/html; charset=utf-8")
            if path == "/state":
                return self._json(labels.state())
            image = IMAGE_PATH.fullmatch(path)
            if image and int(image[2]) in allowed[image[1]]:
                try:
                    jpeg = _jpeg(seqs[image[1]].read(int(image[2])))
                except (ColonMapperError, KeyError, IndexError, OSError) as e:  # a draft naming a frame it lacks
                    return self._json({"error": f"frame {image[2]}: {str(e)[:160]}"}, 404)
                return self._send(200, jpeg, "image/jpeg")
            self._json({"error": "not found"}, 404)

        def do_POST(self):
            if self._refused():
                return None
            length = self.headers.get("Content-Length", "")
            if not (length.isascii() and length.isdigit() and len(length) <= 6) or int(length) > MAX_BODY:
                # never read up to an unknown or negative length: the handler would wait for the client to close
                return self._json({"error": f"Content-Length {length[:20]!r}: expected 0 to {MAX_BODY}"}, 413)
            try:
                body = json.loads(self.rfile.read(int(length)) or b"{}", parse_constant=_no_constant)
                if not isinstance(body, dict):
                    raise ColonMapperError("expected a JSON object")
                path = self.path.split("?")[0]
                if path == "/answer":
                    return self._json(labels.answer(body["query"], body["candidate"], str(body["answer"])))
                if path == "/link":
                    return self._json(labels.link(body["a"], body["b"], body.get("on", True)))
                self._json({"error": "not found"}, 404)
            except (ColonMapperError, KeyError, ValueError, TypeError, OverflowError) as e:
                self._json({"error": str(e)[:200]}, 400)

        def handle_one_request(self):
            try:
                super().handle_one_request()
            except (BrokenPipeError, ConnectionResetError):  # a client that left mid-request: nothing to answer
                self.close_connection = True

    server = ThreadingHTTPServer((guard.host, int(port)), Handler)
    guard.bound(server.server_address[1])
    return server


def _check_port_free(host: str, port: int) -> None:
    import socket

    if port == 0:
        return
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server binds
        try:
            probe.bind((host, port))
        except OSError as e:
            raise ColonMapperError(
                f"port={port}: cannot listen on {host}:{port} ({e.strerror}); port=0 takes a free one"
            ) from None


def label(conf: dict | None, covis: str, checkpoint: str, out: str | Path, *, query_covis: str | None = None,
          device: str = "auto", overwrite: bool = False, serve: bool = True) -> Path:  # fmt: skip
    """Make the draft (kept when there: the answers refer to it), then serve the page until Ctrl-C; returns ``out``."""
    conf = {**default_conf, **(conf or {})}
    if query_covis is not None and Path(query_covis).resolve() == Path(covis).resolve():
        raise ColonMapperError(f"query_covis={query_covis}: the same as covis= (leave it out for intra queries)")
    guard = PageGuard(check_host(conf["host"], "host")) if serve else None
    if serve:
        _check_port_free(guard.host, int(conf["port"]))  # before any work: a taken port would strand the draft
    out = prepare_output_dir(out, ["draft.json"] if overwrite else [], overwrite)
    if not overwrite and (out / "draft.json").is_file():
        kept = load_json(out / "draft.json")
        asked = (str(covis), str(query_covis or covis))
        made = (str(kept.get("database", {}).get("covis")), str(kept.get("query", {}).get("covis")))
        if isinstance(kept, dict) and [Path(v).resolve() for v in made] != [Path(v).resolve() for v in asked]:
            raise ColonMapperError(
                f"{out / 'draft.json'}: a draft of covis={made[0]} (query_covis={made[1]}), not of covis={asked[0]}; "
                "use another out= or overwrite=true"
            )
    if overwrite or not (out / "draft.json").is_file():
        if (out / "answers.json").is_file():
            raise ColonMapperError(
                f"{out / 'answers.json'}: answers to another draft; move them away before a new draft"
            )
        write_json_atomic(out / "draft.json", build_draft(conf, covis, checkpoint, query_covis, device))
    labels = Labels(out)
    labels._save()  # positives.csv and cluster_links.csv exist from the start (empty until answered)
    if serve:
        server = make_server(labels, int(conf["port"]), guard)
        guard.announce("label the benchmark (answers are saved as you go; Ctrl-C ends)", sys.stdout)
        try:
            server.serve_forever()
        except KeyboardInterrupt:
            pass
        finally:
            server.server_close()
    p = labels.progress()
    logger.info("%s: %d of %d queries done, %d positives, %d links", out, p["queries_done"], p["queries"],
                p["positives"], p["links"])  # fmt: skip
    return out


PAGE = """<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>colonmapper label</title>
<style>
body { font-family: sans-serif; margin: 12px; background: #fafafa; color: #222; }
#pair { display: flex; gap: 12px; position: relative; }
.side { text-align: center; } .side img { width: 384px; display: block; border: 3px solid #888; }
#overlay { position: absolute; left: 0; top: 0; pointer-events: none; }
button { font-size: 15px; margin: 4px; padding: 4px 12px; }
#answer-yes { background: #cfc; } #answer-no { background: #fcc; }
#status { margin: 8px 0; font-weight: bold; } #error { color: #b00; }
.done { color: #070; }
</style></head><body>
<h3>Is the candidate the same place as the query?</h3>
<div id="sequences"></div><div id="progress"></div>
<div id="pair">
 <div class="side"><div>query <span id="qinfo"></span></div><img id="qimg" alt="query"></div>
 <div class="side"><div>candidate <span id="cinfo"></span></div><img id="cimg" alt="candidate"></div>
 <canvas id="overlay"></canvas>
</div>
<div id="status"></div>
<div>
 <button id="answer-yes">yes (y)</button><button id="answer-no">no (n)</button><button id="answer-skip">skip (s)</button>
 <button id="back">back (backspace)</button><button id="link">link these clusters (l)</button>
 <button id="next-open">next unanswered</button>
</div>
<div id="error"></div>
<script>
let S = null, qi = 0, ci = 0;
const $ = id => document.getElementById(id);
const key = (q, c) => q + ":" + c;
const TOKEN = new URLSearchParams(location.search).get("token") || "";
const api = path => path + "?token=" + encodeURIComponent(TOKEN);
async function load() { S = await (await fetch(api("/state"))).json(); }
function firstOpen() {
  const qs = S.draft.queries;
  for (let q = 0; q < qs.length; q++) for (let c = 0; c < qs[q].candidates.length; c++)
    if (!(key(q, c) in S.answers)) return [q, c];
  return null;
}
function draw() {
  const qs = S.draft.queries, p = S.progress;
  const name = path => String(path).split("/").pop();  // text only: a folder may be named like markup
  $("sequences").textContent = `queries of ${name(S.draft.query.sequence)} against ${name(S.draft.database.sequence)}`;
  $("progress").textContent = `queries done ${p.queries_done} / ${p.queries}, answers ${p.answered} / ${p.candidates}, ` +
    `positives ${p.positives}, cluster links ${p.links}`;
  document.body.dataset.answered = p.answered; document.body.dataset.positives = p.positives;
  if (!qs.length || !qs[qi].candidates.length) { $("status").textContent = "nothing to label"; return; }
  const q = qs[qi], c = q.candidates[ci], a = S.answers[key(qi, ci)];
  document.body.dataset.query = qi; document.body.dataset.candidate = ci;
  $("qinfo").textContent = `${qi + 1} / ${qs.length}: frame ${q.frame}, cluster ${q.cluster}`;
  $("cinfo").textContent = `${ci + 1} / ${q.candidates.length}: frame ${c.frame}, cluster ${c.cluster}, ` +
    `similarity ${c.similarity.toFixed(3)}, ${c.inliers} inliers`;
  $("status").textContent = (firstOpen() ? "" : "all answered: positives.csv is complete. ") +
    (a ? "this candidate: " + a : "");
  $("status").className = firstOpen() ? "" : "done";
  const qimg = $("qimg"), cimg = $("cimg");
  qimg.onload = cimg.onload = matches;
  qimg.src = api("/q/" + q.frame + ".jpg"); cimg.src = api("/d/" + c.frame + ".jpg");
  matches();
}
function matches() {
  const cv = $("overlay"), qimg = $("qimg"), cimg = $("cimg"), box = $("pair").getBoundingClientRect();
  cv.width = box.width; cv.height = box.height;
  const g = cv.getContext("2d"); g.clearRect(0, 0, cv.width, cv.height);
  if (!S || !qimg.naturalWidth || !cimg.naturalWidth) return;
  const c = S.draft.queries[qi].candidates[ci], r0 = qimg.getBoundingClientRect(), r1 = cimg.getBoundingClientRect();
  const s0 = r0.width / qimg.naturalWidth, s1 = r1.width / cimg.naturalWidth;
  g.strokeStyle = "rgba(0,255,0,0.7)"; g.lineWidth = 1;
  c.matches.forEach(m => { g.beginPath(); g.moveTo(r0.left - box.left + 3 + m[0] * s0, r0.top - box.top + 3 + m[1] * s0);
    g.lineTo(r1.left - box.left + 3 + m[2] * s1, r1.top - box.top + 3 + m[3] * s1); g.stroke(); });
}
function step(d) {
  const qs = S.draft.queries;
  ci += d;
  while (ci >= qs[qi].candidates.length && qi < qs.length - 1) { qi++; ci = 0; }
  while (ci < 0 && qi > 0) { qi--; ci = qs[qi].candidates.length - 1; }
  ci = Math.max(0, Math.min(ci, qs[qi].candidates.length - 1));
  draw();
}
async function post(url, body) {
  const r = await fetch(api(url), {method: "POST", headers: {"Content-Type": "application/json"}, body: JSON.stringify(body)});
  const j = await r.json();
  if (!r.ok) { $("error").textContent = j.error || "not saved"; return null; }
  $("error").textContent = ""; return j;
}
async function answer(a) {
  const p = await post("/answer", {query: qi, candidate: ci, answer: a});
  if (!p) return;
  S.answers[key(qi, ci)] = a; S.progress = p;
  const open = firstOpen();
  if (open) { [qi, ci] = open; } draw();
}
async function link() {
  const q = S.draft.queries[qi], c = q.candidates[ci];
  if (q.cluster === c.cluster) { $("error").textContent = "same cluster"; return; }
  const p = await post("/link", {a: q.cluster, b: c.cluster}); if (p) { S.progress = p; draw(); }
}
$("answer-yes").onclick = () => answer("yes"); $("answer-no").onclick = () => answer("no");
$("answer-skip").onclick = () => answer("skip"); $("back").onclick = () => step(-1);
$("link").onclick = link; $("next-open").onclick = () => { const o = firstOpen(); if (o) { [qi, ci] = o; draw(); } };
document.addEventListener("keydown", e => {
  if (e.key === "y") answer("yes"); else if (e.key === "n") answer("no"); else if (e.key === "s") answer("skip");
  else if (e.key === "Backspace" || e.key === "ArrowLeft") { e.preventDefault(); step(-1); }
  else if (e.key === "ArrowRight") step(1); else if (e.key === "l") link();
});
window.addEventListener("resize", matches);
load().then(() => { const o = firstOpen(); if (o) [qi, ci] = o; draw(); document.body.dataset.ready = "1"; });
</script></body></html>
"""
