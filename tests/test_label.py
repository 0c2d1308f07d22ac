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
    server = make_server(Labels(out), 0)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    url = f"http://127.0.0.1:{server.server_address[1]}/"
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
def test_the_readme_measure_on_your_data_commands_run_verbatim(tiny_phantom, tmp_path):
    """COLMAP's output stands in as ground-truth clusters; a scripted person answers the page's candidates."""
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
        if args[0] != "label":
            r = subprocess.run([sys.executable, "-m", "colonmapper.cli", *args], cwd=tmp_path, capture_output=True,
                               text=True)  # fmt: skip
            assert r.returncode == 0, f"{command}\n{r.stderr[-3000:]}"
            continue
        p = subprocess.Popen([sys.executable, "-m", "colonmapper.cli", *args, "port=0"], cwd=tmp_path,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             preexec_fn=ctrl_c_default)  # fmt: skip
        try:
            line = p.stdout.readline()
            assert "http://127.0.0.1:" in line, line + p.stderr.read()[-3000:]
            url = line.split("at ")[1].split()[0]
            state = json.loads(urllib.request.urlopen(url + "state", timeout=30).read())
            for qi, q in enumerate(state["draft"]["queries"]):
                for ci, c in enumerate(q["candidates"]):
                    yes = truth(seq, q["frame"], c["frame"])
                    body = json.dumps({"query": qi, "candidate": ci, "answer": "yes" if yes else "no"}).encode()
                    req = urllib.request.Request(url + "answer", body, {"Content-Type": "application/json"})
                    assert json.loads(urllib.request.urlopen(req, timeout=30).read())["answered"] > 0
        finally:
            p.send_signal(signal.SIGINT)
            out, err = p.communicate(timeout=60)
        assert p.returncode == 0, err[-3000:]
    res = json.loads((tmp_path / "eval" / "results.json").read_text())
    c = {x["model"]: x for x in res["comparisons"]}
    assert set(c) == {"mine", "untrained", "handcrafted"} and all(x["reference"] == "phantom" for x in c.values())
    assert c["untrained"]["verdict"] == "worse"  # random weights against the shipped backbone, by a wide margin
    assert "Paired differences of mAP" in (tmp_path / "eval" / "table.md").read_text()
