"""The page of ``colonmapper live serve=PORT``: served on 127.0.0.1, updated by server-sent events as frames are
answered (the current frame, the belief along the map strip, the region, the latency). No internet assets."""

from __future__ import annotations

import json
import logging
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

from colonmapper.errors import ColonMapperError
from colonmapper.local_pages import PageGuard
from colonmapper.mapping import REGION_COLORS

from .viewer import thumbnail

logger = logging.getLogger(__name__)

THUMB = 256  # pixels wide of the frame the page shows

PAGE = """<!doctype html>
<html><head><meta charset="utf-8"><title>colonmapper live</title>
<style>
body { font-family: sans-serif; margin: 12px; background: #fafafa; color: #222; }
#frame { width: 320px; image-rendering: auto; border: 1px solid #ccc; background: #000; min-height: 120px; }
#strip { width: 100%; height: 90px; border: 1px solid #ccc; background: #fff; }
.facts span { display: inline-block; min-width: 9em; margin-right: 1em; }
.facts b { font-weight: 600; }
</style></head>
<body>
<h2>colonmapper live</h2>
<div class="facts">
<span>status <b id="status">waiting for frames</b></span>
<span>frame <b id="frame-no">-</b></span>
<span>region <b id="region">-</b></span>
<span>node <b id="node">-</b></span>
<span>p_sum <b id="psum">-</b></span>
<span>latency <b id="latency">-</b></span>
<span>dropped <b id="dropped">0</b></span>
</div>
<p><img id="frame" alt="current frame"></p>
<canvas id="strip" width="1000" height="90"></canvas>
<p id="summary"></p>
<script>
const COLORS = __COLORS__;
const $ = id => document.getElementById(id);
const rgb = l => { const c = COLORS[l] || [150, 150, 150]; return `rgb(${c[0]},${c[1]},${c[2]})`; };
function draw(e) {
  const cv = $("strip"), g = cv.getContext("2d"), W = cv.width, H = cv.height;
  g.clearRect(0, 0, W, H);
  const b = e.belief || [], labs = e.labels || [];
  if (!b.length) return;
  const bw = W / b.length, top = Math.max(...b, 1e-9);
  for (let i = 0; i < b.length; i++) {
    g.fillStyle = rgb(labs[i]); g.fillRect(i * bw, H - 12, Math.max(bw, 1), 12);
    g.fillStyle = "#333"; const h = (H - 16) * b[i] / top; g.fillRect(i * bw, H - 14 - h, Math.max(bw - 0.5, 1), h);
  }
  if (e.node !== null && e.nodes_in_strip) {
    g.strokeStyle = "#d00"; g.lineWidth = 2; const x = (e.node + 0.5) * W / e.nodes_in_strip;
    g.beginPath(); g.moveTo(x, 0); g.lineTo(x, H); g.stroke();
  }
}
function show(e) {
  $("status").textContent = e.accepted ? "localized" : (e.rejected ? "rejected (wall / fluid)" : "not confident");
  $("frame-no").textContent = String(e.frame);
  $("region").textContent = e.region === null ? "-" : String(e.region);
  $("node").textContent = e.node === null ? "-" : String(e.node);
  $("psum").textContent = e.p_sum === null ? "-" : e.p_sum.toFixed(3);
  $("latency").textContent = e.latency_ms.toFixed(1) + " ms";
  $("dropped").textContent = String(e.dropped);
  if (e.image) $("frame").src = e.image;
  draw(e);
}
const TOKEN = new URLSearchParams(location.search).get("token") || "";
const es = new EventSource("/events?token=" + encodeURIComponent(TOKEN));
es.addEventListener("frame", m => show(JSON.parse(m.data)));
es.addEventListener("summary", m => {
  const s = JSON.parse(m.data);
  $("summary").textContent = `stream ended: ${s.processed} frames answered, ${s.dropped} dropped, p95 latency ` +
    (s.latency_ms.p95 === null ? "-" : s.latency_ms.p95.toFixed(1) + " ms");
  es.close();
});
</script></body></html>
"""


class LivePage:
    """A server on 127.0.0.1:``port`` (or ``host``) in a daemon thread: ``/`` the page, ``/events`` the stream of
    answers (the latest first, so a page opened late shows the current state), ``/state`` the latest answer as
    JSON; each only to a request with the page's token, Host and Origin (:class:`~colonmapper.local_pages.PageGuard`)."""

    def __init__(self, port: int, topomap, host: str):
        self.guard = guard = PageGuard(host)
        self._cond = threading.Condition()
        self._events: list[tuple[str, str]] = []  # (event name, JSON): the latest frame, then the summary
        self._version = 0
        self._closed = False
        page = PAGE.replace("__COLORS__", json.dumps(REGION_COLORS)).encode()
        owner = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args) -> None:  # the stream's JSON lines own stdout
                logger.debug("live page: " + args[0], *args[1:])

            def _send(self, code: int, kind: str, body: bytes) -> None:
                self.send_response(code)
                self.send_header("Content-Type", kind)
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def do_GET(self) -> None:
                refusal = guard.refusal(self.command, self.path, self.headers)
                if refusal is not None:
                    return self._send(refusal[0], "text/plain", refusal[1].encode())
                path = self.path.split("?")[0]
                if path in ("/", "/index.html"):
                    return self._send(200, "text/html; charset=utf-8", page)
                if path == "/state":
                    with owner._cond:
                        latest = owner._events[0][1] if owner._events else "null"
                    return self._send(200, "application/json", latest.encode())
                if path == "/events":
                    return self._stream()
                return self._send(404, "text/plain", b"not found")

            def _stream(self) -> None:
                self.send_response(200)
                self.send_header("Content-Type", "text/event-stream")
                self.send_header("Cache-Control", "no-cache")
                self.end_headers()
                seen = -1
                try:
                    while True:
                        with owner._cond:
                            while owner._version == seen and not owner._closed:
                                owner._cond.wait(1.0)
                            if owner._version == seen:
                                return
                            seen, events = owner._version, list(owner._events)
                        for name, data in events:
                            self.wfile.write(f"event: {name}\ndata: {data}\n\n".encode())
                        self.wfile.flush()
                except (BrokenPipeError, ConnectionResetError):
                    return

        try:
            self.server = ThreadingHTTPServer((host, int(port)), Handler)
        except OSError as e:
            raise ColonMapperError(f"serve={port}: cannot listen on {host}:{port} ({e.strerror})") from None
        self.server.daemon_threads = True
        self.port = self.server.server_address[1]
        guard.bound(self.port)
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()
        guard.announce("live page")  # stderr: stdout carries the stream's JSON lines

    def _set(self, events: list[tuple[str, str]]) -> None:
        with self._cond:
            self._events = events
            self._version += 1
            self._cond.notify_all()

    def publish(self, record: dict, image, belief: list[float] | None, node_labels) -> None:
        """One answered frame: its record, a thumbnail of the frame, the belief and each strip bin's region."""
        labels = [str(v) for v in node_labels]
        strip = []
        if belief:  # the region of each bin's first node (the belief is max-pooled to the same bins)
            step = len(labels) / len(belief)
            strip = [labels[int(i * step)] for i in range(len(belief))]
        event = {**record, "image": thumbnail(image, THUMB), "belief": belief or [], "labels": strip,
                 "nodes_in_strip": len(labels)}  # fmt: skip
        # "<" escaped: a region label can never close the page's script (the replay viewer does the same)
        self._set([("frame", json.dumps(event).replace("<", "\\u003c"))])

    def publish_summary(self, summary: dict) -> None:
        with self._cond:
            frames = [e for e in self._events if e[0] == "frame"]
        self._set(frames + [("summary", json.dumps(summary).replace("<", "\\u003c"))])

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self.server.shutdown()
        self.server.server_close()
