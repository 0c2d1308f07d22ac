"""Real datasets as published: fixtures built to C3VD's, EndoMapper/CLiMB's and the authors' label layouts.

Names, dtypes and text formats follow the published files exactly (C3VD: its renderer and
``exampleDataLoader.py``; COLMAP's text model format; the authors' ``utils/evaluate_*.py``); pixels are synthetic.
"""

from __future__ import annotations

import logging

import cv2
import numpy as np
import pytest
import tifffile

from colonmapper.colmap_covis import import_models, load_covis
from colonmapper.colmap_covis.reconstruct import _camera, default_conf
from colonmapper.data import (
    import_frame_labels,
    import_node_range_labels,
    load_frame_labels,
    open_sequence,
    read_calibration,
    read_labels,
)
from colonmapper.data.calibration import (
    fisheye_fit_error,
    project_opencv_fisheye,
    ray_map,
    scaramuzza_from_equidistant,
    scaramuzza_rays,
    write_c3vd_calibration,
)
from colonmapper.errors import ColonMapperError
from colonmapper.phantom.camera import make_intrinsics, pixel_rays, project

# width height cx cy a0 a2 a3 a4 c d e, C3VD's published value order (numbers of the same magnitude as its
# colonoscope's, scaled to a 135x108 frame)
OMNI_VALUES = "135 108 67.85 54.30 76.92 -0.00813 6.26e-05 -1.197e-06 0.99999 0.00288 -0.00296\n"


def _color(i: int, size=(108, 135)) -> np.ndarray:
    rng = np.random.default_rng(i)
    return (rng.random((*size, 3)) * 255).astype(np.uint8)


def _c3vd_sequence(root, n=3, padded_color=True, pose_lines=None, depth_values=None):
    root.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        name = f"{i:04d}_color.png" if padded_color else f"{i}_color.png"
        cv2.imwrite(str(root / name), _color(i))
        depth = np.full((108, 135), 20000 + i, np.uint16) if depth_values is None else depth_values
        tifffile.imwrite(str(root / f"{i:04d}_depth.tiff"), depth)  # depth always zero-padded
    lines = pose_lines or [",".join(str(v) for v in _pose(i).T.ravel()) for i in range(n)]
    (root / "pose.txt").write_text("\n".join(lines) + "\n")
    return root


def _pose(i: int) -> np.ndarray:
    """A camera-to-world pose with a rotation that is not symmetric (so a transposed read is visible)."""
    a = 0.3 * (i + 1)
    m = np.eye(4)
    m[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    m[:3, 3] = [i, 2 * i, 3 * i]
    return m


def test_c3vd_release_before_may_2023_unpadded_colour_padded_depth(tmp_path):
    seq = open_sequence(_c3vd_sequence(tmp_path / "cecum_t1_a", padded_color=False))
    assert seq.format == "c3vd" and seq.frame_ids.tolist() == [0, 1, 2]
    assert seq.paths[2].name == "2_color.png"
    assert np.isclose(float(np.nanmean(seq.depth(2))), 20002 / 65535 * 100, atol=1e-4)


def test_c3vd_current_release_padded_names(tmp_path):
    seq = open_sequence(_c3vd_sequence(tmp_path / "s", padded_color=True))
    assert seq.paths[1].name == "0001_color.png" and seq.depth_paths[1].name == "0001_depth.tiff"


def test_c3vd_invalid_depth_is_nan(tmp_path):
    raw = np.full((108, 135), 32768, np.uint16)
    raw[0, :10] = 0  # nothing hit
    raw[1, :10] = 65535  # clipped at 100 mm
    seq = open_sequence(_c3vd_sequence(tmp_path / "s", depth_values=raw))
    d = seq.depth(0)
    assert d.dtype == np.float32
    assert np.isnan(d[0, :10]).all() and np.isnan(d[1, :10]).all()
    assert np.isfinite(d[2:]).all() and np.isclose(d[5, 5], 32768 / 65535 * 100)
    assert np.isnan(d).sum() == 20


def test_c3vd_pose_order_decided_once_per_file(tmp_path):
    # C3VD's first pose is often the origin: zero translation fits both orders, the file's other lines decide
    poses = [_pose(0), _pose(1), _pose(2)]
    poses[0][:3, 3] = 0
    col_lines = [",".join(repr(float(v)) for v in p.T.ravel()) for p in poses]
    seq = open_sequence(_c3vd_sequence(tmp_path / "col", pose_lines=col_lines))
    for i in range(3):
        assert np.allclose(seq.poses[i], poses[i])  # line 0 too: its rotation is not read transposed
    row_lines = [",".join(repr(float(v)) for v in p.ravel()) for p in poses]
    seq = open_sequence(_c3vd_sequence(tmp_path / "row", pose_lines=row_lines))
    assert all(np.allclose(seq.poses[i], poses[i]) for i in range(3))
    with pytest.raises(ColonMapperError, match=r"pose.txt:2: not a row-major rigid pose \(pose_order=row\)"):
        open_sequence(tmp_path / "col", pose_order="row")
    mixed = [col_lines[0], col_lines[1], row_lines[2]]
    with pytest.raises(ColonMapperError, match="lines 3 \\(row-major\\) and 2 \\(column-major\\) disagree"):
        open_sequence(_c3vd_sequence(tmp_path / "mixed", pose_lines=mixed))


def test_c3vd_pose_file_without_translation_reads_column_major_with_a_warning(tmp_path, caplog):
    poses = [_pose(i) for i in range(3)]
    for p in poses:
        p[:3, 3] = 0
    lines = [",".join(repr(float(v)) for v in p.T.ravel()) for p in poses]
    with caplog.at_level(logging.WARNING):
        seq = open_sequence(_c3vd_sequence(tmp_path / "s", pose_lines=lines))
    assert all(np.allclose(seq.poses[i], poses[i]) for i in range(3))
    assert "no line tells row- from column-major" in caplog.text
    assert all(np.allclose(open_sequence(tmp_path / "s", pose_order="row").poses[i], poses[i].T) for i in range(3))


def _omni_file(folder):
    """C3VD's calibration download, unzipped beside the sequences."""
    d = folder / "cfhq190l_omnidirectional_params"
    d.mkdir(parents=True)
    (d / "cfhq190l_omnidirectional_values.txt").write_text(OMNI_VALUES)
    return d / "cfhq190l_omnidirectional_values.txt"


def test_c3vd_omnidirectional_calibration_found_beside_the_sequences(tmp_path):
    calib = _omni_file(tmp_path)
    seq = open_sequence(_c3vd_sequence(tmp_path / "cecum_t1_a"))
    intr = seq.intrinsics
    assert intr["model"] == "scaramuzza" and intr["source"] == str(calib)
    assert intr["poly"][0] == pytest.approx(76.92) and intr["poly"][1] == 0.0  # a1 is not in the file
    assert intr["stretch"] == pytest.approx([0.99999, 0.00288, -0.00296])
    assert intr["colmap_model"] == "OPENCV_FISHEYE" and len(intr["colmap_params"]) == 8
    # the fitted fisheye images the rays of the calibration within the reported worst error, and that is small
    assert intr["colmap_fit_error_px"] < 0.5
    assert fisheye_fit_error(intr, intr["colmap_params"]) == pytest.approx(intr["colmap_fit_error_px"])
    model, params = _camera(seq, dict(default_conf))
    assert model == "OPENCV_FISHEYE" and len(params.split(",")) == 8


def test_c3vd_calibration_rays_are_scaramuzzas(tmp_path):
    intr = read_calibration(_omni_file(tmp_path))
    rays = ray_map(intr)
    u, v = 100, 20
    c, d, e = intr["stretch"]
    x, y = np.linalg.solve([[c, d], [e, 1]], [u - intr["cx"], v - intr["cy"]])
    rho = np.hypot(x, y)
    a0, _, a2, a3, a4 = intr["poly"]
    expect = np.array([x, y, a0 + a2 * rho**2 + a3 * rho**3 + a4 * rho**4])
    assert np.allclose(rays[v, u], expect / np.linalg.norm(expect))


def test_back_projection_uses_the_calibration_and_masks_invalid_depth(tmp_path):
    _omni_file(tmp_path)
    raw = np.full((108, 135), 13107, np.uint16)  # 20 mm
    raw[0, 0] = 0
    seq = open_sequence(_c3vd_sequence(tmp_path / "s", depth_values=raw))
    pts = seq.backproject(0)
    assert pts.shape == (108, 135, 3) and np.isnan(pts[0, 0]).all()
    assert np.allclose(pts[1:, :, 2], 13107 / 65535 * 100)  # z-depth, as C3VD's loader reads it
    ray = scaramuzza_rays(seq.intrinsics, np.array([[100.0, 50.0]]))[0]
    assert np.allclose(pts[50, 100], ray / ray[2] * pts[50, 100, 2])


def test_phantom_fisheye_through_the_c3vd_format(tmp_path):
    true = make_intrinsics("fisheye", 256, 256, 140.0)
    omni = scaramuzza_from_equidistant(true["fx"], 256, 256, true["cx"], true["cy"], 140.0)
    back = read_calibration(write_c3vd_calibration(tmp_path / "values.txt", omni))
    rays, valid = pixel_rays(true)
    r = rays[valid].astype(np.float64)
    err = np.linalg.norm(project_opencv_fisheye(back["colmap_params"], r) - project(true, r), axis=1)
    assert err.max() < 0.1  # a known equidistant camera comes back within a tenth of a pixel
    assert back["colmap_params"][0] == pytest.approx(true["fx"], rel=1e-3)
    with pytest.raises(ColonMapperError, match="output exists"):
        write_c3vd_calibration(tmp_path / "values.txt", omni)


def test_explicit_calibration_files(tmp_path):
    seq_dir = _c3vd_sequence(tmp_path / "s")
    (tmp_path / "pinhole.txt").write_text("120.5 121.0 67.0 54.0\n")
    seq = open_sequence(seq_dir, calibration=tmp_path / "pinhole.txt")
    assert seq.intrinsics["colmap_model"] == "PINHOLE" and seq.intrinsics["fx"] == 120.5
    (tmp_path / "opencv.txt").write_text("120 120 67 54 -0.1 0.01 0 0\n")
    assert open_sequence(seq_dir, calibration=tmp_path / "opencv.txt").intrinsics["colmap_model"] == "OPENCV"
    (tmp_path / "bad.txt").write_text("1 2 3\n")
    with pytest.raises(ColonMapperError, match="bad.txt: 3 values; expected C3VD's omnidirectional calibration"):
        open_sequence(seq_dir, calibration=tmp_path / "bad.txt")
    (tmp_path / "words.txt").write_text("width=135\n")
    with pytest.raises(ColonMapperError, match="words.txt: calibration values are not numbers"):
        read_calibration(tmp_path / "words.txt")
    with pytest.raises(ColonMapperError, match="missing.txt: calibration file not found"):
        open_sequence(seq_dir, calibration=tmp_path / "missing.txt")


def test_no_calibration_warns_what_colmap_will_guess(tmp_path, caplog):
    seq = open_sequence(_c3vd_sequence(tmp_path / "s"))
    assert seq.intrinsics is None
    with caplog.at_level(logging.WARNING):
        assert _camera(seq, dict(default_conf)) == ("SIMPLE_RADIAL", "")
    lines = [r.getMessage() for r in caplog.records if "calibration" in r.getMessage()]
    assert len(lines) == 1 and "COLMAP will estimate a SIMPLE_RADIAL camera" in lines[0]


# --- EndoMapper: COLMAP reference models in the CLiMB benchmark layout -----------------------------------


def _climb(root, names, tracks, with_points2d=True):
    """``<seq>/results_txt/{images.txt, points3D.txt}`` + ``scales.csv``, no cameras.txt, as CLiMB ships them."""
    res = root / "results_txt"
    res.mkdir(parents=True)
    lines = [
        "# Image list with two lines of data per image:",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
        "#   POINTS2D[] as (X, Y, POINT3D_ID)",
        f"# Number of images: {len(names)}, mean observations per image: 2",
    ]
    for k, name in enumerate(names):
        lines.append(f"{k + 1} 1 0 0 0 0 0 {k} 1 {name}")
        pts = [p for p, imgs in tracks.items() if k + 1 in imgs]
        lines.append(" ".join(f"{10.0 * j} {5.0 * j} {p}" for j, p in enumerate(pts + [-1])) if with_points2d else "")
    (res / "images.txt").write_text("\n".join(lines) + "\n")
    plines = [
        "# 3D point list with one line of data per point:",
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
    ]
    for p, imgs in tracks.items():
        plines.append(f"{p} 0.1 0.2 0.3 128 64 32 0.5 " + " ".join(f"{i} {j}" for j, i in enumerate(imgs)))
    (res / "points3D.txt").write_text("\n".join(plines) + "\n")
    (root / "scales.csv").write_text("model,scale\n0,1.0\n")


def _frames(root, n):
    (root / "images").mkdir(parents=True)
    for i in range(n):
        cv2.imwrite(str(root / "images" / f"{i:05d}.png"), _color(i, (32, 32)))
    (root / "sparse").mkdir()  # EndoMapper's marker folder (empty here: the reference model is CLiMB's)


@pytest.mark.parametrize("with_points2d", [True, False])
def test_endomapper_climb_results_txt_found_and_read(tmp_path, with_points2d):
    seq = tmp_path / "Seq_001"
    _frames(seq, 5)
    tracks = {7: [1, 2], 8: [2, 3], 9: [4, 5], 10: [1, 2, 3]}  # image ids 1..5 = frames 0..4
    _climb(seq, [f"{i:05d}.png" for i in range(5)], tracks, with_points2d)
    row = import_models(seq, tmp_path / "out")
    assert row["models"] == [str(seq / "results_txt")]
    cv = load_covis(tmp_path / "out" / "covis.npz")
    assert cv["pairs"].tolist() == [[0, 1], [0, 2], [1, 2], [3, 4]]
    assert cv["shared"].tolist() == [2, 1, 2, 1]
    assert (cv["cluster"] == 0).all()


def test_endomapper_model_path_and_unmatched_names(tmp_path):
    seq = tmp_path / "Seq_002"
    _frames(seq, 3)
    elsewhere = tmp_path / "downloads" / "Seq_002"
    _climb(elsewhere, ["00000.png", "00001.png", "frame_0099.png", "other.png"], {1: [1, 2]})
    with pytest.raises(
        ColonMapperError,
        match=r"2 of 4 model image names match no frame by file names: "
        r"frame_0099.png, other.png",
    ):
        import_models(seq, tmp_path / "out", model=elsewhere / "results_txt")
    with pytest.raises(ColonMapperError, match="no COLMAP model"):
        import_models(seq, tmp_path / "out")  # sparse/ is empty and there is no results_txt/ beside it


def test_model_names_map_to_video_frame_numbers(tmp_path):
    video = tmp_path / "Seq_003"
    video.mkdir()
    w = cv2.VideoWriter(str(video / "Seq_003.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10, (32, 32))
    for i in range(6):
        w.write(_color(i, (32, 32)))
    w.release()
    (video / "sparse").mkdir()
    _climb(video, ["Seq_003_frame_0002.png", "Seq_003_frame_0004.png"], {3: [1, 2]})
    import_models(video, tmp_path / "out")
    assert load_covis(tmp_path / "out" / "covis.npz")["pairs"].tolist() == [[2, 4]]


# --- the authors' label files ---------------------------------------------------------------------------


def test_authors_labels_count_a_subsample(tmp_path):
    # eval_027.txt style: image_number counts a 1-in-5 subsample starting at frame 4981
    (tmp_path / "eval_027.txt").write_text("0: rectum\n1: rectum\n2: N - rectum\n3: sigmoid\n")
    labels = import_frame_labels(tmp_path / "eval_027.txt", frames="4981::5")
    assert labels == {4981: "rectum", 4986: "rectum", 4991: "none", 4996: "sigmoid"}
    assert load_frame_labels(tmp_path / "eval_027.txt", frames="4981::5") == labels
    assert import_frame_labels(tmp_path / "eval_027.txt")[3] == "sigmoid"  # without frames=: the number is the id
    with pytest.raises(ColonMapperError, match="eval_027.txt:4: image 3 is frame 4996, past frames='4981:4995:5'"):
        import_frame_labels(tmp_path / "eval_027.txt", frames="4981:4995:5")


def test_label_map_for_any_annotator_text(tmp_path):
    (tmp_path / "labels.txt").write_text(
        "0: Ascending colon\n1: hepatic flexure\n2: Transverse\n3: splenic flex\n4: Nothing\n"
    )
    with pytest.raises(ColonMapperError) as e:
        import_frame_labels(tmp_path / "labels.txt")
    msg = str(e.value)  # every unmapped string in one line, with how to fix it
    assert "labels.txt: 3 label text(s) not in the region vocabulary" in msg and "\n" not in msg
    assert "'Ascending colon' (1x)" in msg and "'hepatic flexure'" in msg and "'splenic flex'" in msg
    assert "label_map=FILE" in msg
    (tmp_path / "map.yaml").write_text(
        "ascending colon: ascending\nhepatic flexure: transverse\nsplenic flex: descending\n"
    )
    labels = import_frame_labels(tmp_path / "labels.txt", label_map=tmp_path / "map.yaml")
    assert labels == {0: "ascending", 1: "transverse", 2: "transverse", 3: "descending", 4: "none"}
    (tmp_path / "map.csv").write_text(
        "text,label\nAscending colon,ascending\nhepatic flexure,transverse\nsplenic flex,descending\n"
    )
    assert import_frame_labels(tmp_path / "labels.txt", label_map=tmp_path / "map.csv") == labels
    (tmp_path / "bad_map.json").write_text('{"ascending colon": "stomach"}')
    with pytest.raises(ColonMapperError, match="bad_map.json: label map 'ascending colon': unknown label 'stomach'"):
        import_frame_labels(tmp_path / "labels.txt", label_map=tmp_path / "bad_map.json")
    (tmp_path / "nodes.txt").write_text("Ascending colon: 0-2\nhepatic flexure: 3\n")
    assert import_node_range_labels(tmp_path / "nodes.txt", label_map=tmp_path / "map.yaml") == {
        0: "ascending",
        1: "ascending",
        2: "ascending",
        3: "transverse",
    }
    (tmp_path / "l.csv").write_text("frame,label\n0,Ascending colon\n1,cecum\n")
    assert read_labels(tmp_path / "l.csv", label_map={"Ascending colon": "ascending"}) == {0: "ascending", 1: "cecum"}


def test_label_files_refuse_duplicate_frames(tmp_path):
    (tmp_path / "l.csv").write_text("frame,label\n0,cecum\n0,rectum\n")
    with pytest.raises(ColonMapperError, match="l.csv:3: frame 0 labelled twice"):
        read_labels(tmp_path / "l.csv")
    (tmp_path / "l.txt").write_text("0: cecum\n0: rectum\n")
    with pytest.raises(ColonMapperError, match="l.txt:2: image 0 labelled twice"):
        import_frame_labels(tmp_path / "l.txt")


def test_covis_cli_imports_a_climb_model_by_path(tmp_path):
    import subprocess
    import sys

    seq = tmp_path / "Seq_004"
    _frames(seq, 3)
    _climb(tmp_path / "ref", ["00000.png", "00001.png", "00002.png"], {1: [1, 2], 2: [2, 3]})
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "colonmapper.cli",
            "covis",
            f"sequences=[{seq}]",
            "import_models=true",
            f"model_path={tmp_path / 'ref' / 'results_txt'}",
            f"out={tmp_path / 'covis'}",
        ],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    assert "3/3 registered, 1 cluster(s), 2 pairs" in r.stdout
    assert load_covis(tmp_path / "covis" / "Seq_004" / "covis.npz")["pairs"].tolist() == [[0, 1], [1, 2]]


@pytest.mark.parametrize("reader", [import_frame_labels, import_node_range_labels, read_labels])
def test_label_files_that_are_not_text_are_one_line(tmp_path, reader):
    (tmp_path / "labels.txt").write_bytes(b"\xff\xfe\x00garbage\x81")
    with pytest.raises(ColonMapperError, match=r"labels.txt: labels file is not UTF-8 text"):
        reader(tmp_path / "labels.txt")
