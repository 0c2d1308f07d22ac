"""The replay viewer: a self-contained page, tested in a real headless browser where Chromium is installed."""

from __future__ import annotations

import json
import re
import shutil
import subprocess

import numpy as np
import pytest

from colonmapper.cli import main


@pytest.fixture(scope="module")
def replay(tiny_phantom, tmp_path_factory):
    import torch

    from colonmapper.data import open_sequence
    from colonmapper.mapping.mapfile import TopoMap
    from colonmapper.models import DescriptorNet, global_descriptors, load_descriptor, save_checkpoint

    d = tmp_path_factory.mktemp("view")
    torch.manual_seed(0)
    conf = {"arch": "resnet18", "aggregation": "gem", "input_size": [64, 64], "pretrained": "none"}
    ck = save_checkpoint(DescriptorNet(conf), d / "m.pt")
    net = load_descriptor(ck)
    e0, e1 = tiny_phantom / "exploration_00", tiny_phantom / "exploration_01"
    ids, desc = global_descriptors(net, open_sequence(e0, frames="150:300"), store=d / "d.npz")
    labels = open_sequence(e0).labels()
    ptr = np.arange(0, 151, 10)
    node_labels = [labels[int(ids[i])] for i in ptr[:-1]]
    edges = np.stack([np.arange(14), np.arange(1, 15)], 1)
    TopoMap(ptr, ids, desc, np.array(node_labels), edges, net.fingerprint, str(e0), [], {}).save(d / "map.npz")
    args = ["localize", f"checkpoint={ck}", f"map={d}/map.npz", f"sequence={e1}", "frames=150:300:10",
            f"reject={tiny_phantom / 'reject'}", f"out={d}/loc", "device=cpu"]  # fmt: skip
    assert main(args) == 0
    assert main(["view", f"dir={d}/loc"]) == 0
    return d / "loc" / "viewer.html"


def page_data(page: str) -> dict:
    return json.loads(re.search(r'<script id="data" type="application/json">(.*?)</script>', page, re.S).group(1))


def test_view_writes_one_self_contained_page(replay):
    page = replay.read_text()
    assert not re.search(r'(src|href)="(https?:)?//', page)  # nothing fetched: images are data URLs
    data = page_data(page)
    assert len(data["frames"]) == 15 and len(data["nodes"]) == 15
    assert all(len(f["posterior"]) == 15 and abs(sum(f["posterior"]) - 1) < 0.01 for f in data["frames"])
    assert all(f["img"].startswith("data:image/jpeg;base64,") for f in data["frames"])
    assert [f["id"] for f in data["frames"]] == list(range(150, 300, 10))
    assert main(["view", f"dir={replay.parent}"]) == 2  # an existing page is not replaced unasked


def test_view_of_a_map_folder(replay):
    page = replay.parent.parent / "m.html"
    assert main(["view", f"dir={replay.parent.parent}", f"out={page}"]) == 0
    data = page_data(page.read_text())
    assert data["frames"] == [] and len(data["nodes"]) == 15


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")


@pytest.mark.skipif(CHROMIUM is None, reason="no Chromium here (apt-get install chromium)")
def test_the_page_in_a_headless_browser_steps_frames_and_posterior(replay, tmp_path):
    def dom(step: int, query: str = "step") -> str:
        r = subprocess.run(
            [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--dump-dom", f"file://{replay}?{query}={step}"],
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert r.returncode == 0, r.stderr[-2000:]
        return r.stdout

    first, later = dom(0), dom(5)
    summary = json.loads((replay.parent / "summary.json").read_text())
    lag = summary["Bayes+R"]["lag_query_steps"]  # each method's top-1 accuracy and lag, beside its PR area
    assert f"<td>Bayes+R</td><td>{summary['Bayes+R']['pr_auc']:.3f}</td>" in first and f"<td>{lag}</td>" in first
    data = page_data(replay.read_text())
    for html, k in ((first, 0), (later, 5)):
        f = data["frames"][k]
        assert f'data-frame="{f["id"]}"' in html  # the script ran and shows the frame asked for
        assert f'<b id="frame-id">{f["id"]}</b>' in html and f'<b id="truth">{f["truth"]}</b>' in html
    # ?frame= is the sequence's own frame number (as frames.csv and the video count), not the answer's index
    by_id = dom(data["frames"][5]["id"], "frame")
    assert f'<b id="frame-id">{data["frames"][5]["id"]}</b>' in by_id
    post = [re.search(r'data-posterior="([^"]*)"', h).group(1) for h in (first, later)]
    assert post[0] != post[1]  # stepping changes the posterior shown
    shot = tmp_path / "viewer.png"
    r = subprocess.run(
        [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", f"--screenshot={shot}", "--window-size=1000,900",
         f"file://{replay}?frame=7"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 0 and shot.stat().st_size > 10_000


def test_hostile_labels_never_become_markup(replay, tmp_path, capsys):
    import shutil as sh

    from colonmapper.mapping import load_map

    topo = load_map(replay.parent.parent / "map.npz")
    evil = "<svg/onload=x>"  # fits the map's 16-character labels
    topo.node_labels = np.array([evil] + list(topo.node_labels[1:]))
    hostile_map = tmp_path / "hostile_map"
    hostile_map.mkdir()
    topo.save(hostile_map / "map.npz")
    assert main(["view", f"dir={hostile_map}"]) == 2  # a map's labels are regions: refused on load
    assert "node label '<svg/onload=x>' is not a region" in capsys.readouterr().err
    # a localization's frame labels are the user's text: shown, escaped
    hostile = tmp_path / "hostile"
    sh.copytree(replay.parent, hostile)
    (hostile / "viewer.html").unlink()
    rows = (hostile / "frames.csv").read_text().splitlines()
    head, first = rows[0], rows[1].split(",")
    first[1] = evil
    (hostile / "frames.csv").write_text("\n".join([head, ",".join(first), *rows[2:]]) + "\n")
    assert main(["view", f"dir={hostile}"]) == 0
    page = (hostile / "viewer.html").read_text()
    assert "<svg" not in page and "\\u003csvg/onload=x>" in page  # the text is there, escaped inside the data
    assert page_data(page)["frames"][0]["truth"] == evil
    if CHROMIUM:
        r = subprocess.run(
            [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--dump-dom", f"file://{hostile / 'viewer.html'}"],
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert r.returncode == 0 and "<svg" not in r.stdout and "&lt;svg/onload=x&gt;" in r.stdout


def _edit_column(folder, column: str, value: str, row: int = 0) -> None:
    lines = (folder / "frames.csv").read_text().splitlines()
    head = lines[0].split(",")
    cells = lines[1 + row].split(",")
    cells[head.index(column)] = value
    lines[1 + row] = ",".join(cells)
    (folder / "frames.csv").write_text("\n".join(lines) + "\n")


def _drop_column(folder, column: str) -> None:
    lines = [line.split(",") for line in (folder / "frames.csv").read_text().splitlines()]
    k = lines[0].index(column)
    (folder / "frames.csv").write_text("\n".join(",".join(c[:k] + c[k + 1 :]) for c in lines) + "\n")


def _cut_trace(folder) -> None:
    z = dict(np.load(folder / "trace.npz"))
    z["posterior"] = z["posterior"][:-3]
    np.savez(folder / "trace.npz", **z)


@pytest.mark.parametrize(
    "edit, args, message",
    [
        (lambda d: _edit_column(d, "frame", "abc"), [], "frames.csv:2: frame and Bayes+R_node must be integers"),
        (lambda d: _edit_column(d, "Bayes+R_node", "999"), [], "frames.csv:2: node 999 is not a node of the map"),
        (lambda d: _edit_column(d, "Bayes+R_node", "-1"), [], "frames.csv:2: node -1 is not a node of the map"),
        (lambda d: _edit_column(d, "Bayes+R_accepted", "yes"), [], "Bayes+R_accepted 'yes': expected 0 or 1"),
        (lambda d: _edit_column(d, "frame", "151"), [], "frames.csv:2: frame 151 is not a frame of the sequence"),
        (lambda d: _drop_column(d, "label"), [], "frames.csv: no 'label' column"),
        (lambda d: (d / "summary.json").write_text("{not json"), [], "summary.json: not JSON"),
        (lambda d: (d / "summary.json").write_text("[1, 2]"), [], "summary.json: expected a JSON object, got a list"),
        (_cut_trace, [], "trace.npz: 'posterior' has shape (12, 15), expected (15, 15)"),
        (lambda d: None, ["thumb=0"], "thumb=0: expected an integer in [16, 1024]"),
        (lambda d: None, ["thumb=-10"], "thumb=-10"),
        (lambda d: None, ["thumb=big"], "thumb='big'"),
        (lambda d: None, ["thumb=100000"], "thumb=100000"),
    ],
)
def test_an_edited_or_foreign_localization_is_refused_in_one_line(replay, tmp_path, capsys, edit, args, message):
    folder = tmp_path / "loc"
    shutil.copytree(replay.parent, folder)
    (folder / "viewer.html").unlink()
    edit(folder)
    capsys.readouterr()
    assert main(["view", f"dir={folder}", *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not (folder / "viewer.html").exists()


def test_a_string_pr_area_is_shown_as_not_available(replay, tmp_path):
    folder = tmp_path / "loc"
    shutil.copytree(replay.parent, folder)
    (folder / "viewer.html").unlink()
    s = json.loads((folder / "summary.json").read_text())
    s["SI"]["pr_auc"] = "high"
    (folder / "summary.json").write_text(json.dumps(s))
    assert main(["view", f"dir={folder}"]) == 0
    methods = page_data((folder / "viewer.html").read_text())["methods"]
    assert [m["pr_auc"] for m in methods if m["method"] == "SI"] == [None]


@pytest.mark.skipif(not CHROMIUM, reason="Chromium is not installed (.ci/run installs it)")
@pytest.mark.parametrize("query", ["?step=abc", "?step=1.5", "?frame=x", "?step=99999", "?step=0x10", "?step=1e309",
                                   "?frame=7abc", "?step=-3"])  # fmt: skip
def test_the_page_reads_a_query_number_whole_or_opens_the_first_frame_with_a_note(replay, query):
    r = subprocess.run(
        [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--dump-dom", f"file://{replay}{query}"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    frame = re.search(r'data-frame="(\d+)"', r.stdout)
    assert frame is not None, r.stdout[-500:] + r.stderr[-500:]  # show() ran: a frame is on screen
    first = page_data(replay.read_text())["frames"][0]["id"]
    assert int(frame.group(1)) == first  # never a number read in part (0x10 as 0, 1e309 as 1)
    note = re.search(r'<div id="note"[^>]*>([^<]*)</div>', r.stdout).group(1)
    assert "expected an integer from 0 to" in note and query.split("=")[1] in note
