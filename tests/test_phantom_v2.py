"""The anatomical phantom (phantom version 2), and version 1 kept exactly as it was.

The two digests in tests/records/phantom_digests.json freeze the generators: version 1's was recorded before
version 2 existed; version 2's when its generator was frozen, before any training on it. A change to either render
is a new phantom version, never an edit of a record.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from colonmapper.errors import ColonMapperError
from colonmapper.phantom import SEGMENTS, examination_of, generate, generate_cohort
from colonmapper.phantom.anatomy import FOLD_HEIGHT, TOTAL_LENGTH, make_anatomical_patient

RECORDS = json.loads((Path(__file__).parent / "records" / "phantom_digests.json").read_text())
#: the small renders the records pin: every image, depth map, pose, label and coverage they write
V1_RENDER = {"patient": {"seed": 7, "length_mm": 380}, "image_size": 64, "frames_per_phase": 12, "explorations": 2,
             "reject": {"count": 3, "seed_offset": 1000}, "workers": 1}  # fmt: skip
V2_RENDER = {"version": 2, "patient": {"seed": 7}, "image_size": 64, "frames_per_phase": 10, "explorations": 2,
             "reject": {"count": 2, "seed_offset": 1000}, "workers": 1}  # fmt: skip
COHORT_V2 = [800, 801, 802, 803, 804, 805, 750, 751]


def render_digest(root: Path) -> str:
    """One digest of a rendering's data files (images, depth, poses, labels, nuisances, coverage arrays); the JSON
    metadata (timings, the generator's fingerprint) and the lock are left out."""
    h = hashlib.sha1()
    for p in sorted(root.rglob("*")):
        if not p.is_file() or p.suffix == ".json" or p.name == ".colonmapper.lock":
            continue
        if p.suffix == ".npz":  # its arrays: the zip container stamps the time
            z = np.load(p)
            data = b"".join(k.encode() + np.ascontiguousarray(z[k]).tobytes() for k in sorted(z.files))
        else:
            data = p.read_bytes()
        h.update(f"{p.relative_to(root)}:{hashlib.sha1(data).hexdigest()}\n".encode())
    return h.hexdigest()


def test_version_1_renders_are_unchanged_byte_for_byte(tmp_path):
    generate(V1_RENDER, tmp_path / "v1", overwrite=True)
    assert render_digest(tmp_path / "v1") == RECORDS["v1"]
    meta = json.loads((tmp_path / "v1" / "exploration_00" / "phantom.json").read_text())
    assert meta["phantom_version"] == 1 and meta["generator"].startswith("v1-")


def test_version_2_generator_is_frozen_and_records_what_it_drew(tmp_path):
    s = generate(V2_RENDER, tmp_path / "v2", overwrite=True)
    assert render_digest(tmp_path / "v2") == RECORDS["v2"], "phantom v2 changed: that is a new phantom version"
    assert s["phantom_version"] == 2 and s["generator"].startswith("v2-")
    metas = [json.loads((tmp_path / "v2" / f"exploration_0{e}" / "phantom.json").read_text()) for e in (0, 1)]
    assert json.loads((tmp_path / "v2" / "reject" / "reject.json").read_text())["phantom_version"] == 2
    for m in metas:
        ex = m["examination"]
        assert m["phantom_version"] == 2
        assert set(ex["boston"]) == {"right", "transverse", "left"} and all(0 <= v <= 3 for v in ex["boston"].values())
        assert ex["boston_total"] == sum(ex["boston"].values())
        assert ex["position"] in ("left_lateral", "supine", "right_lateral") and len(ex["fluid_pools_mm"]) >= 1
        assert sum(m["anatomy"]["segment_lengths_mm"].values()) == pytest.approx(m["length_mm"], abs=0.5)
        assert [lm["kind"] for lm in m["anatomy"]["landmarks"]][:2] == ["ileocecal_valve", "appendix"]
    # one patient: the same anatomy in both; two colonoscopies: another preparation, distension and position
    assert metas[0]["anatomy"] == metas[1]["anatomy"]
    assert metas[0]["examination"]["distension"] != metas[1]["examination"]["distension"]


def test_anatomy_follows_its_sources():
    heights: dict[str, list[float]] = {}
    for seed in COHORT_V2:
        p = make_anatomical_patient(seed)
        lo, hi = TOTAL_LENGTH[2:]
        assert lo <= p.length <= hi
        bounds = p.boundaries
        assert np.all(np.diff(bounds) > 40)  # every segment present, in order
        rectal = [f for f in p.folds if p.region_of(f.s) == 0]
        assert len(rectal) == 3  # the Houston valves; no haustra in the rectum
        sig0, sig1 = bounds[1], bounds[2]
        assert not [f for f in p.folds if sig0 + 20 < f.s < sig0 + 0.2 * (sig1 - sig0)]  # none in the lower sigmoid
        icv = next(m for m in p.landmarks if m.kind == "ileocecal_valve")
        assert SEGMENTS[int(p.region_of(icv.s))] == "cecum"
        # a tube of this radius can follow the centreline: no bend tighter than its radius
        curv = np.linalg.norm(np.gradient(p.tangent, axis=0), axis=1) / p.ds
        inner = (p.s > 20) & (p.s < p.length - 40)
        assert np.max(curv[inner] * p.radius[inner]) < 1.0
        for f in p.folds:
            if f.half_span < 1.5:
                heights.setdefault(SEGMENTS[int(p.region_of(f.s))], []).append(f.height)
    mean = {k: float(np.mean(v)) for k, v in heights.items()}
    assert mean["ascending"] > mean["transverse"] > mean["descending"]  # Thompson 2016's order
    for seg in ("transverse", "descending"):  # the measured means, within a fifth of their sd
        assert abs(mean[seg] - FOLD_HEIGHT[seg][0]) < 0.2 * FOLD_HEIGHT[seg][1] + 0.3


def test_two_examinations_of_one_patient_differ_as_colonoscopies_do():
    (c0, d0, _, _, g0, r0), (c1, d1, _, _, g1, r1) = examination_of(801, 0), examination_of(801, 1)
    assert c0.folds == c1.folds and c0.landmarks == c1.landmarks  # the patient
    assert not np.allclose(c0.height, c1.height)  # distension and residue reshape the folds
    assert not np.allclose(c0.radius, c1.radius)
    # the mobile transverse colon moves by tens of millimetres between them, the fixed descending colon barely
    b = c0.boundaries
    shift = np.linalg.norm(d0.offset(c0.s) - d1.offset(c0.s), axis=1)
    transverse = (c0.s > b[3] + 0.3 * (b[4] - b[3])) & (c0.s < b[4] - 0.3 * (b[4] - b[3]))
    descending = (c0.s > b[2] + 30) & (c0.s < b[3] - 30)
    assert shift[transverse].max() > 10 and shift[descending].max() < 8
    # fluid pools where gravity puts them: each pool's centre is lower than the colon 60 mm either side
    for rec, g in ((r0, g0), (r1, g1)):
        for s0, _ in rec["examination"]["fluid_pools_mm"]:
            height = lambda s: -float(np.interp(s, c0.s, c0.centre @ g))  # noqa: E731
            assert height(s0) <= min(height(s0 - 60), height(s0 + 60)) + 1.0


def test_a_version_2_cohort_takes_no_version_1_seed():
    from colonmapper.phantom import check_disjoint
    from colonmapper.suite import check_conf
    from colonmapper.suite.cohort import cohort_reserved, cohort_roles

    conf = check_conf({**_suite_default(), "cohort": {**_suite_default()["cohort"], "phantom_version": 2}})
    assert conf["cohort"]["dir"].endswith("suite_cohort_v2") and conf["cohort"]["test_seeds"] == COHORT_V2[:6]
    check_disjoint(cohort_roles(conf["cohort"]), cohort_reserved(conf["cohort"]))  # the shipped v2 cohort passes
    bad = {**conf["cohort"], "test_seeds": [500, 801]}
    with pytest.raises(ColonMapperError, match="version-1 suite test patient"):
        check_disjoint(cohort_roles(bad), cohort_reserved(bad))


def _suite_default() -> dict:
    from colonmapper.suite import default_conf

    return json.loads(json.dumps(default_conf))


def test_a_cohort_or_patient_of_the_other_version_is_not_reused(tmp_path):
    from colonmapper.suite.cohort import prepare_patient

    # a suite patient built before versions were recorded is version 1: version 2 refuses its folder
    files = tmp_path / "patient_0800" / "suite"
    files.mkdir(parents=True)
    c = _suite_default()["cohort"]
    settings = {k: c[k] for k in ("image_size", "frames_per_phase", "reject_offset", "reject_count", "retrieval_step",
                                  "query_step", "overlap", "min_matches", "length_mm")}  # fmt: skip
    (files / "settings.json").write_text(json.dumps(settings))
    with pytest.raises(ColonMapperError, match="phantom_version 1 != 2"):
        prepare_patient(800, {**c, "phantom_version": 2}, tmp_path)
    # a version-1 patient of a cohort folder is rendered again when version 2 asks for it
    tiny = {"image_size": 64, "frames_per_phase": 10, "patient": {"length_mm": 400}, "workers": 1}
    generate_cohort(tiny, tmp_path / "cohort", [801])
    first = json.loads((tmp_path / "cohort" / "patient_0801" / "summary.json").read_text())
    generate_cohort({**tiny, "version": 2}, tmp_path / "cohort", [801])
    again = json.loads((tmp_path / "cohort" / "patient_0801" / "summary.json").read_text())
    assert first["phantom_version"] == 1 and again["phantom_version"] == 2


def test_the_version_option_is_checked_before_work(run_cli, tmp_path):
    r = run_cli("phantom", f"out={tmp_path / 'p'}", "version=3")
    assert r.returncode != 0 and "version" in r.stderr and not (tmp_path / "p").exists()


def test_the_demo_refuses_a_folder_of_the_other_phantom_version(tmp_path):
    from colonmapper.demo import run_demo

    (tmp_path / "phantom").mkdir()
    (tmp_path / "phantom" / "summary.json").write_text(json.dumps({"patient_seed": 7}))  # before versions: 1
    with pytest.raises(ColonMapperError, match="holds a version-1 phantom, this demo asks for version 2"):
        run_demo(tmp_path, quick=True, conf={"phantom_version": 2})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["phantom"]  # nothing written
