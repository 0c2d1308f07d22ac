"""Sequence readers on files in their real layouts, frame slicing, bad input, labels, masks."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from colonmapper.data import (
    FrameCache,
    estimate_mask,
    import_frame_labels,
    import_node_range_labels,
    load_mask,
    open_sequence,
    read_labels,
    resolve_mask,
    write_labels,
)
from colonmapper.errors import ColonMapperError


def _img(i: int, size=(48, 64)) -> np.ndarray:
    rng = np.random.default_rng(i)
    img = rng.integers(0, 255, (*size, 3), dtype=np.uint8)
    img[:4, :4] = i  # an id we can read back
    return img


def _write(path, img):
    cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))


def test_folder_natural_order_and_slicing(tmp_path):
    for i in (0, 1, 2, 10, 11):
        _write(tmp_path / f"frame_{i}.png", _img(i))
    seq = open_sequence(tmp_path)
    assert seq.format == "folder" and len(seq) == 5
    assert [seq.paths[int(f)].name for f in seq.frame_ids] == [
        "frame_0.png",
        "frame_1.png",
        "frame_2.png",
        "frame_10.png",
        "frame_11.png",
    ]
    assert seq.read(3)[0, 0, 0] == 10
    sub = open_sequence(tmp_path, frames="1::2")
    assert sub.frame_ids.tolist() == [1, 3]
    assert [f for f, _ in sub] == [1, 3]
    small = open_sequence(tmp_path, resize=(32, 24))
    assert small.read(0).shape == (24, 32, 3)


def test_video_reader(tmp_path):
    path = tmp_path / "v.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48))
    for i in range(7):
        w.write(np.full((48, 64, 3), i * 30, np.uint8))
    w.release()
    seq = open_sequence(path)
    assert seq.format == "video" and len(seq) == 7
    frames = [img for _, img in seq]
    assert len(frames) == 7 and abs(int(frames[3].mean()) - 90) < 6
    assert abs(int(seq.read(5).mean()) - 150) < 6  # random access
    assert abs(int(seq.read(2).mean()) - 60) < 6  # and back


def _indexed_video(path, fourcc: str, n: int = 60, key_every: int = 30):
    """A video whose frames carry their own index: 8 horizontal bands, one bit each (robust to lossy codecs)."""
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), 25, (64, 64))
    assert w.isOpened(), fourcc
    for i in range(n):
        img = np.zeros((64, 64, 3), np.uint8)
        for bit in range(8):
            if i >> bit & 1:
                img[bit * 8 : (bit + 1) * 8] = 255
        w.write(img)
    w.release()
    return path


def _frame_index(img: np.ndarray) -> int:
    return sum(1 << bit for bit in range(8) if img[bit * 8 + 2 : (bit + 1) * 8 - 2].mean() > 127)


@pytest.mark.parametrize("name,fourcc", [("v.mp4", "mp4v"), ("v.avi", "MJPG"), ("v.avi", "XVID")])
def test_video_frames_are_exactly_the_ones_asked_for(tmp_path, name, fourcc):
    path = _indexed_video(tmp_path / name, fourcc)
    seq = open_sequence(path, frames="7::5")
    assert seq.frame_ids.tolist() == list(range(7, 60, 5))
    assert [_frame_index(img) for _, img in seq] == list(range(7, 60, 5))
    full = open_sequence(path)
    for f in (41, 3, 59, 58, 0):  # forwards, backwards, the end
        assert _frame_index(full.read(f)) == f


def _c3vd(tmp_path, column_major: bool):
    import tifffile

    lines = []
    for i in range(3):
        _write(tmp_path / f"{i:04d}_color.png", _img(i))
        tifffile.imwrite(str(tmp_path / f"{i:04d}_depth.tiff"), np.full((48, 64), 65535 // 2, np.uint16))
        pose = np.eye(4)
        pose[:3, 3] = [i, 2 * i, 3 * i]
        lines.append(",".join(str(v) for v in (pose.T.ravel() if column_major else pose.ravel())))
    (tmp_path / "pose.txt").write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("column_major", [True, False])
def test_c3vd_layout_poses_and_depth(tmp_path, column_major):
    _c3vd(tmp_path, column_major)
    seq = open_sequence(tmp_path)
    assert seq.format == "c3vd" and len(seq) == 3
    assert np.allclose(seq.poses[2][:3, 3], [2, 4, 6]) and np.allclose(seq.poses[2][3], [0, 0, 0, 1])
    assert abs(float(seq.depth(1).mean()) - 50.0) < 0.01


def test_c3vd_bad_pose_line(tmp_path):
    _c3vd(tmp_path, True)
    (tmp_path / "pose.txt").write_text("1,2,3\n")
    with pytest.raises(ColonMapperError, match="pose.txt:1: expected 16 values"):
        open_sequence(tmp_path)


def test_endomapper_layout(tmp_path):
    (tmp_path / "sparse" / "0").mkdir(parents=True)
    (tmp_path / "images").mkdir()
    for i in range(4):
        _write(tmp_path / "images" / f"{i:05d}.png", _img(i))
    seq = open_sequence(tmp_path)
    assert seq.format == "endomapper" and len(seq) == 4 and seq.sparse_dir == tmp_path / "sparse"


def test_phantom_layout(tiny_phantom):
    seq = open_sequence(tiny_phantom / "exploration_00")
    assert seq.format == "phantom" and len(seq) == 300
    assert seq.intrinsics["model"] == "fisheye" and seq.poses is not None
    assert len(seq.labels()) == 300


def test_bad_inputs_name_the_file(tmp_path):
    with pytest.raises(ColonMapperError, match="sequence not found"):
        open_sequence(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ColonMapperError, match="folder holds no images"):
        open_sequence(tmp_path / "empty")
    (tmp_path / "bad.mp4").write_bytes(b"not a video")
    with pytest.raises(ColonMapperError, match="bad.mp4: video cannot be opened"):
        open_sequence(tmp_path / "bad.mp4")
    d = tmp_path / "imgs"
    d.mkdir()
    for i in range(3):
        _write(d / f"{i}.png", _img(i))
    (d / "1.png").write_bytes(b"corrupt")
    seq = open_sequence(d)
    with pytest.raises(ColonMapperError, match=r"1.png: corrupt or unreadable image \(frame 1, index 1\)"):
        list(seq)
    seq = open_sequence(d, skip_unreadable=True)
    assert [f for f, _ in seq] == [0, 2] and seq.unreadable == [1]


def test_labels_csv_round_trip_and_errors(tmp_path):
    write_labels(tmp_path / "l.csv", {0: "rectum", 1: "sigmoid", 2: "none"})
    assert read_labels(tmp_path / "l.csv") == {0: "rectum", 1: "sigmoid", 2: "none"}
    with pytest.raises(ColonMapperError, match="frame 2 which does not exist"):
        read_labels(tmp_path / "l.csv", frame_ids=[0, 1])
    (tmp_path / "bad.csv").write_text("frame,label\n0,stomach\n")
    with pytest.raises(ColonMapperError, match=r"bad.csv: 1 label text\(s\) not in the region vocabulary.*'stomach'"):
        read_labels(tmp_path / "bad.csv")


def test_a_spreadsheet_saved_labels_csv_is_read(tmp_path):
    # Excel / LibreOffice "CSV UTF-8": a byte-order mark and CRLF line ends
    (tmp_path / "sheet.csv").write_bytes("\ufeffframe,label\r\n0,rectum\r\n1,Sigmoid\r\n".encode("utf-8"))
    assert read_labels(tmp_path / "sheet.csv") == {0: "rectum", 1: "sigmoid"}
    from colonmapper.data.labels import load_frame_labels

    assert load_frame_labels(tmp_path / "sheet.csv") == {0: "rectum", 1: "sigmoid"}
    (tmp_path / "authors.txt").write_bytes("\ufeff0012: transverse\r\n0013: N\r\n".encode("utf-8"))
    assert load_frame_labels(tmp_path / "authors.txt") == {12: "transverse", 13: "none"}


def test_public_label_formats(tmp_path):
    (tmp_path / "frames.txt").write_text("0012: transverse\n0013: N\n0014: NaN\n0015: Ascending\n")
    assert import_frame_labels(tmp_path / "frames.txt") == {12: "transverse", 13: "none", 14: "none", 15: "ascending"}
    (tmp_path / "nodes.txt").write_text("transverse: 10-12, 15\ncecum: 0-1\n")
    labels = import_node_range_labels(tmp_path / "nodes.txt")
    assert labels == {10: "transverse", 11: "transverse", 12: "transverse", 15: "transverse", 0: "cecum", 1: "cecum"}
    with pytest.raises(ColonMapperError, match="node 15 does not exist"):
        import_node_range_labels(tmp_path / "nodes.txt", num_nodes=13)


def test_mask_estimate_load_and_size_check(tmp_path):
    h, w = 64, 80
    yy, xx = np.mgrid[:h, :w]
    circle = ((yy - 32) ** 2 + (xx - 40) ** 2) < 28**2
    frames = []
    for i in range(6):
        f = _img(i, (h, w)) // 2 + 60
        f[~circle] = 0
        frames.append(f)
    m = estimate_mask(frames, erode=2)
    assert m.dtype == np.uint8 and m[32, 40] == 255 and m[0, 0] == 0
    assert 0.8 < (m > 0).sum() / circle.sum() < 1.0  # eroded a little
    cv2.imwrite(str(tmp_path / "mask.png"), m)
    assert (load_mask(tmp_path / "mask.png", (h, w)) > 0).sum() == (m > 0).sum()
    with pytest.raises(ColonMapperError, match="mask is 80x64 but frames are 10x10"):
        load_mask(tmp_path / "mask.png", (10, 10))


def test_resolve_mask_uses_shipped_png(tiny_phantom):
    seq = open_sequence(tiny_phantom / "exploration_00")
    m = resolve_mask("auto", seq, erode=0)
    assert m.shape == (128, 128) and m[64, 64] == 255 and m[0, 0] == 0
    assert resolve_mask("none", seq) is None


def test_frame_cache_is_bounded_and_keeps_what_it_returns(tiny_phantom):
    seq = str(tiny_phantom / "exploration_00")
    one = FrameCache(32).get(seq, [0])[0]
    cache = FrameCache(32, max_bytes=3 * one.nbytes)
    imgs = cache.get(seq, [0, 1, 2, 3, 4])
    assert imgs.shape == (5, 32, 32, 3) and len(cache.data) == 3 and cache.nbytes <= 3 * one.nbytes
    assert [f for _, f in cache.data] == [2, 3, 4]  # the least recently used went first
    assert np.array_equal(cache.get(seq, [0])[0], imgs[0])  # an evicted frame decodes again, identically
