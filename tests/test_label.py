"""``colonmapper label``: the draft, the answers saved at once, and the page driven in headless Chromium by a scripted
person who answers from the phantom's ground truth."""

from __future__ import annotations

import json
import shutil
import threading

import numpy as np
import pytest

from colonmapper.cli import main
from colonmapper.colmap_covis import groundtruth_covis, pair_overlap_from_groundtruth, save_covis
from colonmapper.errors import ColonMapperError
from colonmapper.linking.labelling import Labels, label, make_server
from colonmapper.local_pages import PageGuard

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
HOSTILE = "<img src=x onerror=document.title='owned'>"  # a folder name that must stay text
TRUE_OVERLAP = 0.3  # a candidate the scripted person calls the same place


@pytest.fixture(scope="module")
def draft(tiny_phantom, tmp_path_factory):
    """The tiny phantom's exploration under a hostile folder name, clustered in 30-frame runs (as COLMAP breaks a
    video into models), and a draft of 1 query per cluster with 4 candidates."""
    d = tmp_path_factory.mktemp("label")
    seq = d / HOSTILE
    shutil.copytree(tiny_phantom / "exploration_00", seq)
    cv = groundtruth_covis(seq)
    cv["cluster"] = np.where(cv["cluster"] >= 0, cv["frame_ids"] // 30, -1)
    covis = save_covis(d / "covis" / "covis.npz", cv, str(seq), "groundtruth")
    out = d / "labels"
    conf = {"queries_per_cluster": 1, "shortlist": 6, "candidates": 4, "port": 0}
    assert label(conf, str(covis), "phantom", out, device="cpu", serve=False) == out
    return {"dir": d, "seq": seq, "covis": covis, "out": out}


def truth(seq, q: int, c: int) -> bool:
    return bool(pair_overlap_from_groundtruth(seq, [(q, c)])[0] >= TRUE_OVERLAP)


def test_the_draft_ranks_verified_candidates_of_other_clusters(draft):
    d = json.loads((draft["out"] / "draft.json").read_text())
    assert d["format"] == "colonmapper-label-draft" and len(d["queries"]) == 10  # 300 frames, 30 a cluster
    for q in d["queries"]:
        assert q["frame"] // 30 == q["cluster"] and 0 < len(q["candidates"]) <= 4
        assert all(c["cluster"] != q["cluster"] for c in q["candidates"])
        inl = [c["inliers"] for c in q["candidates"]]
        assert inl == sorted(inl, reverse=True)  # verified first
        assert all(len(c["matches"]) == min(c["inliers"], 60) for c in q["candidates"])
    assert any(c["inliers"] > 0 for q in d["queries"] for c in q["candidates"])
    assert (draft["out"] / "positives.csv").read_text() == "query_frame,positive_frame\n"


def test_answers_are_saved_at_once_and_checked(draft, tmp_path):
    out = tmp_path / "l"
    shutil.copytree(draft["out"], out)
    labels = Labels(out)
    q = labels.draft["queries"][0]
    labels.answer(0, 0, "yes")
    assert (out / "positives.csv").read_text().splitlines()[1] == f"{q['frame']},{q['candidates'][0]['frame']}"
    labels.link(3, 1)
    assert (out / "cluster_links.csv").read_text().splitlines()[1:] == ["1,3"]
    again = Labels(out)  # a new process reads what the last one saved
    assert again.answers == {"0:0": "yes"} and again.links == {(1, 3)}
    with pytest.raises(ColonMapperError, match="answer 'maybe'"):
        again.answer(0, 0, "maybe")
    with pytest.raises(ColonMapperError, match="query 99, candidate 0: not in the draft"):
        again.answer(99, 0, "yes")
    # answers to one draft are never silently attached to a new one
    with pytest.raises(ColonMapperError, match="answers to another draft"):
        label({"port": 0}, str(draft["covis"]), "phantom", out, device="cpu", overwrite=True, serve=False)


def test_the_page_refuses_what_another_web_page_can_send(draft, tmp_path):
    """A foreign Origin, a rebinding Host, a missing or wrong token, a text/plain POST (no CORS preflight): each is
    refused, and the answers on disk stay byte for byte; the same answer with the token is taken."""
    import urllib.error
    import urllib.request

    out = tmp_path / "l"
    shutil.copytree(draft["out"], out)
    Labels(out).answer(0, 0, "no")
    guard = PageGuard("127.0.0.1")
    server = make_server(Labels(out), 0, guard)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    base, q = f"http://127.0.0.1:{server.server_address[1]}", f"?token={guard.token}"
    body = json.dumps({"query": 0, "candidate": 0, "answer": "yes"}).encode()

    def status(path: str, headers: dict, data: bytes | None = None) -> int:
        try:
            return urllib.request.urlopen(urllib.request.Request(base + path, data, headers), timeout=10).status
        except urllib.error.HTTPError as e:
            return e.code

    saved = {f: (out / f).read_bytes() for f in ("answers.json", "positives.csv", "cluster_links.csv")}
    json_type = {"Content-Type": "application/json"}
    try:
        assert status("/answer" + q, {**json_type, "Origin": "http://evil.example"}, body) == 403
        assert status("/answer" + q, {**json_type, "Host": f"evil.example:{server.server_address[1]}"}, body) == 403
        assert status("/answer", json_type, body) == 403
        assert status("/answer?token=wrong", json_type, body) == 403
        assert status("/answer" + q, {"Content-Type": "text/plain"}, body) == 415
        assert status("/state", {}) == 403 and status(f"/q/{draft_frame(out)}.jpg", {}) == 403
        assert status("/state", {"Host": "evil.example:8765", "X-ColonMapper-Token": guard.token}) == 403
        assert {f: (out / f).read_bytes() for f in saved} == saved
        assert status("/state" + q, {}) == 200 and status(f"/q/{draft_frame(out)}.jpg" + q, {}) == 200
        assert status("/answer" + q, {**json_type, "Origin": base}, body) == 200  # the page itself
        assert Labels(out).answers["0:0"] == "yes"
    finally:
        server.shutdown()
        server.server_close()


def test_hostile_requests_and_files_end_clear_with_nothing_written(draft, tmp_path):
    """Each case filed against the page and the command: a clear refusal (or 404 / 400 / 413), the files untouched."""
    import http.client
    import socket

    out = tmp_path / "l"
    shutil.copytree(draft["out"], out)
    guard = PageGuard("127.0.0.1")
    server = make_server(Labels(out), 0, guard)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    port = server.server_address[1]
    saved = {f: (out / f).read_bytes() for f in ("answers.json", "positives.csv", "cluster_links.csv")}

    def send(method: str, path: str, body: bytes = b"", headers: dict | None = None) -> int:
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
        hdrs = {"Content-Type": "application/json", "Content-Length": str(len(body)), **(headers or {})}
        conn.putrequest(method, path + ("&" if "?" in path else "?") + f"token={guard.token}")
        for k, v in hdrs.items():
            conn.putheader(k, v)
        conn.endheaders(body)
        status = conn.getresponse().status
        conn.close()
        return status

    clusters = {q["cluster"] for q in json.loads((out / "draft.json").read_text())["queries"]}
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=10) as c:  # raw UTF-8: a superscript two
            c.sendall(f"GET /q/\u00b2.jpg?token={guard.token} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n\r\n".encode())
            assert c.recv(64).startswith(b"HTTP/1.0 404")
        assert send("GET", "/q/" + "7" * 5000 + ".jpg") == 404  # past the integer digit limit
        for body in ({"query": 1e999, "candidate": 0, "answer": "yes"}, {"query": 2.7, "candidate": 0, "answer": "yes"},
                     {"query": True, "candidate": False, "answer": "yes"}, {"a": 998, "b": 999},
                     {"a": min(clusters), "b": max(clusters), "on": "false"}, [1, 2]):  # fmt: skip
            assert send("POST", "/link" if "a" in body else "/answer", json.dumps(body).encode()) == 400, body
        assert send("POST", "/answer", b'{"query": NaN}') == 400
        assert send("POST", "/answer", b"{}", {"Content-Length": "-1"}) == 413  # answered at once, not a hang
        assert send("POST", "/answer", b"{}", {"Content-Length": str(10**12)}) == 413
        with socket.create_connection(("127.0.0.1", port)) as c:  # a client that leaves mid-request
            c.sendall(b"POST /answer?token=" + guard.token.encode() + b" HTTP/1.1\r\nHost: 127.0.0.1\r\n")
        assert send("GET", "/state") == 200  # the server still answers
        assert {f: (out / f).read_bytes() for f in saved} == saved
    finally:
        server.shutdown()
        server.server_close()
    # files and options refused before any work, in one line
    bad = tmp_path / "bad"
    shutil.copytree(draft["out"], bad)
    (bad / "answers.json").write_text("[1, 2]")
    with pytest.raises(ColonMapperError, match="answers.json: expected an object"):
        Labels(bad)
    (bad / "answers.json").write_text(json.dumps({"answers": {"99:0": "yes"}, "links": []}))
    with pytest.raises(ColonMapperError, match="answer '99:0' names a query or candidate the draft lacks"):
        Labels(bad)
    (bad / "answers.json").write_text(json.dumps({"answers": {}, "links": [[998, 999]]}))
    with pytest.raises(ColonMapperError, match="link \\[998, 999\\] is not two clusters of the draft"):
        Labels(bad)
    with pytest.raises(ColonMapperError, match="query_covis=.*the same as covis="):
        label({"port": 0}, str(draft["covis"]), "phantom", tmp_path / "q", query_covis=str(draft["covis"]),
              device="cpu", serve=False)  # fmt: skip
    other = tmp_path / "other.npz"
    shutil.copy(draft["covis"], other)
    with pytest.raises(ColonMapperError, match="a draft of covis=.*not of covis="):
        label({"port": 0}, str(other), "phantom", out, device="cpu", serve=False)
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        with pytest.raises(ColonMapperError, match=f"port={taken.getsockname()[1]}: cannot listen"):
            label({"port": taken.getsockname()[1]}, str(draft["covis"]), "phantom", tmp_path / "new", device="cpu")
    assert not (tmp_path / "new").exists()  # refused before the draft was made


def draft_frame(out) -> int:
    return int(json.loads((out / "draft.json").read_text())["queries"][0]["frame"])


def test_label_command_writes_the_draft_and_the_benchmark_builds_from_it(draft, tmp_path):
    out = tmp_path / "cli"
    assert main(["label", f"covis={draft['covis']}", f"out={out}", "page=false", "queries_per_cluster=1",
                 "shortlist=4", "candidates=2", "device=cpu"]) == 0  # fmt: skip
    labels = Labels(out)
    for qi, q in enumerate(labels.draft["queries"]):
        for ci, c in enumerate(q["candidates"]):
            labels.answer(qi, ci, "yes" if truth(draft["seq"], q["frame"], c["frame"]) else "no")
    assert labels.positives(), "the tiny phantom has true candidates"
    bench = tmp_path / "b.json"
    assert main(["benchmark", "protocol=paper", f"database_covis={draft['covis']}",
                 f"positives_csv={out / 'positives.csv'}", f"out={bench}"]) == 0  # fmt: skip
    b = json.loads(bench.read_text())
    asked = {q for q, _ in labels.positives()}
    assert {f for _, f in b["queries"]} <= asked and b["queries"]


@pytest.mark.skipif(not CHROMIUM, reason="Chromium is not installed (.ci/run installs it)")
def test_a_person_in_chromium_labels_by_ground_truth_and_loses_nothing_on_reopen(draft, tmp_path):
    sync_api = pytest.importorskip("playwright.sync_api", reason="pip install playwright (make test installs it)")
    out = tmp_path / "l"
    shutil.copytree(draft["out"], out)
    guard = PageGuard("127.0.0.1")
    server = make_server(Labels(out), 0, guard)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    url = guard.url()  # the printed URL, with its token
    d = json.loads((out / "draft.json").read_text())
    total = sum(len(q["candidates"]) for q in d["queries"])
    expected = {(q["frame"], c["frame"]) for q in d["queries"] for c in q["candidates"]
                if truth(draft["seq"], q["frame"], c["frame"])}  # fmt: skip
    try:
        with sync_api.sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])

            def answer_some(n: int, use_mouse: bool) -> None:
                page = browser.new_page()
                page.goto(url)
                page.wait_for_selector("body[data-ready='1']")
                for _ in range(n):
                    qi, ci = (
                        int(page.get_attribute("body", "data-query")),
                        int(page.get_attribute("body", "data-candidate")),
                    )
                    q = d["queries"][qi]
                    yes = truth(draft["seq"], q["frame"], q["candidates"][ci]["frame"])
                    before = int(page.get_attribute("body", "data-answered"))
                    if use_mouse:
                        page.click("#answer-yes" if yes else "#answer-no")
                    else:
                        page.keyboard.press("y" if yes else "n")
                    page.wait_for_function(f"document.body.dataset.answered > {before}")
                assert "owned" not in page.title() and page.query_selector("img[src='x']") is None
                assert HOSTILE in page.text_content("#sequences")  # the folder's name, shown as text
                page.close()

            answer_some(total // 2, use_mouse=False)
            saved = Labels(out).answers
            assert len(saved) == total // 2  # every answer is on disk before the page is closed
            answer_some(total - total // 2, use_mouse=True)  # the reopened page continues where it stopped
            page = browser.new_page()
            page.goto(url)
            page.wait_for_selector("body[data-ready='1']")
            assert "all answered" in page.text_content("#status")
            browser.close()
    finally:
        server.shutdown()
        server.server_close()
    labels = Labels(out)
    assert len(labels.answers) == total and {k: labels.answers[k] for k in saved} == saved
    assert set(labels.positives()) == expected


def readme_block(section: str) -> list[str]:
    """The commands of the first code block under a README section, continuation lines joined."""
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    body = text.split(f"## {section}\n", 1)[1]
    block = body.split("```\n", 2)[1]
    return [line.split("  #")[0].strip() for line in block.replace("\\\n", " ").splitlines() if line.strip()]


@pytest.mark.slow
def test_the_readme_measure_on_your_data_commands_run_verbatim(tiny_phantom, tmp_path, run_cli):
    """COLMAP's output stands in as ground-truth clusters; a scripted person answers the page's candidates."""
    import re
    import signal
    import subprocess
    import sys
    import urllib.request

    from conftest import ctrl_c_default

    from colonmapper.models.store import resolve_checkpoint

    seq = tmp_path / "frames" / "next"
    shutil.copytree(tiny_phantom / "exploration_00", seq)
    cv = groundtruth_covis(seq)  # the withdrawal in 3 clusters: 9 queries, each verifying the default 30 candidates
    keep = cv["frame_ids"] >= 150
    cv = {"frame_ids": cv["frame_ids"][keep], "cluster": np.where(cv["cluster"][keep] >= 0, cv["frame_ids"][keep] // 50, -1),
          "pairs": np.zeros((0, 2), np.int64), "shared": np.zeros(0, np.int32)}  # fmt: skip
    save_covis(tmp_path / "covis" / "next" / "covis.npz", cv, str(seq), "colmap")
    (tmp_path / "runs" / "mine").mkdir(parents=True)
    shutil.copy(resolve_checkpoint("phantom_v2"), tmp_path / "runs" / "mine" / "best.pt")  # "your" checkpoint
    commands = readme_block("Measure on your data")
    assert [c.split()[1] for c in commands] == ["label", "benchmark", "eval"]
    for command in commands:
        args = [*command.split()[1:], "device=cpu"]
        if args[0] != "label":  # the label page is stopped by Ctrl-C: only it needs a process of its own
            r = run_cli(*args, cwd=tmp_path)
            assert r.returncode == 0, f"{command}\n{r.stderr[-3000:]}"
            continue
        p = subprocess.Popen([sys.executable, "-m", "colonmapper.cli", *args, "port=0"], cwd=tmp_path,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             preexec_fn=ctrl_c_default)  # fmt: skip
        try:
            line = p.stdout.readline()
            assert "http://127.0.0.1:" in line, line + p.stderr.read()[-3000:]
            base, token = re.search(r"(http://127\.0\.0\.1:\d+/)\?(token=\S+)", line).groups()
            state = json.loads(urllib.request.urlopen(f"{base}state?{token}", timeout=30).read())
            for qi, q in enumerate(state["draft"]["queries"]):
                for ci, c in enumerate(q["candidates"]):
                    yes = truth(seq, q["frame"], c["frame"])
                    body = json.dumps({"query": qi, "candidate": ci, "answer": "yes" if yes else "no"}).encode()
                    req = urllib.request.Request(f"{base}answer?{token}", body, {"Content-Type": "application/json"})
                    assert json.loads(urllib.request.urlopen(req, timeout=30).read())["answered"] > 0
        finally:
            p.send_signal(signal.SIGINT)
            out, err = p.communicate(timeout=60)
        assert p.returncode == 0, err[-3000:]
    res = json.loads((tmp_path / "eval" / "results.json").read_text())
    c = {x["model"]: x for x in res["comparisons"]}
    assert set(c) == {"mine", "untrained", "handcrafted"} and all(x["reference"] == "phantom" for x in c.values())
    # random weights against the shipped backbone, by a wide margin; but 9 labelled queries are fewer than one
    # bootstrap block (10): every resample is the whole set, so eval gives no verdict instead of a zero-width one
    assert c["untrained"]["difference"] < -0.05 and c["untrained"]["verdict"] == "too few queries"
    assert "Paired differences of mAP" in (tmp_path / "eval" / "table.md").read_text()
