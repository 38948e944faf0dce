"""Image sources: folder, glob, list file, video (made here with OpenCV); selection options and errors."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from hbvpr.errors import ConfigError, HbvprError
from hbvpr.vpr.sources import SourceOptions, iter_frames, open_source


def _images(folder, n=6, size=(40, 30)):
    folder.mkdir()
    rng = np.random.default_rng(0)
    imgs = []
    for i in [1, 2, 10, 3, 20, 4][:n]:
        img = rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8)
        cv2.imwrite(str(folder / f"img{i}.png"), img)
        imgs.append((i, img[:, :, ::-1]))
    (folder / "notes.txt").write_text("not an image")
    return dict(imgs)


def _video(path, n=12, size=(64, 48), fps=10.0):
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
    assert writer.isOpened()
    for i in range(n):
        img = np.full((size[1], size[0], 3), i * 20, np.uint8)
        writer.write(img)
    writer.release()


def test_folder_natural_order_and_rgb(tmp_path):
    imgs = _images(tmp_path / "f")
    src = open_source(tmp_path / "f")
    frames = list(src)
    assert [f.path.split("img")[-1] for f in frames] == ["1.png", "2.png", "3.png", "4.png", "10.png", "20.png"]
    np.testing.assert_array_equal(frames[0].image, imgs[1])
    assert [f.index for f in frames] == list(range(6))


def test_glob_list_and_selection(tmp_path):
    _images(tmp_path / "f")
    g = open_source(str(tmp_path / "f" / "img[12]*.png"))
    assert [p.name for p in g.paths] == ["img1.png", "img2.png", "img10.png", "img20.png"]
    lst = tmp_path / "list.txt"
    lst.write_text("# a comment\nf/img20.png\n\nf/img1.png\n")
    assert [p.name for p in open_source(lst).paths] == ["img20.png", "img1.png"]
    sel = open_source(tmp_path / "f", SourceOptions(every=2, start=1, stop=5))
    assert [p.name for p in sel.paths] == ["img2.png", "img4.png"]


def test_video_frames_every_start_stop(tmp_path):
    path = tmp_path / "v.mp4"
    _video(path)
    frames = list(open_source(path))
    assert len(frames) == 12 and frames[0].image.shape == (48, 64, 3) and frames[0].image.dtype == np.uint8
    assert [f.frame_index for f in frames] == list(range(12))
    assert frames[5].timestamp_s == pytest.approx(0.5)
    levels = [int(f.image.mean()) for f in frames]
    assert levels == sorted(levels) and abs(levels[5] - 100) <= 8  # gray level 5 * 20 survives the codec
    sel = list(open_source(path, SourceOptions(every=3, start=0.2, stop=1.0)))
    assert [f.frame_index for f in sel] == [2, 5, 8]
    assert sel[0].path is None and sel[0].video == str(path) and sel[0].name == f"{path}#2"


def test_errors(tmp_path):
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"this is not a video" * 10)
    with pytest.raises(HbvprError, match="cannot open video"):
        list(open_source(bad))
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(HbvprError, match="holds no images"):
        open_source(empty)
    lst = tmp_path / "l.txt"
    lst.write_text("# nothing\n")
    with pytest.raises(HbvprError, match="lists no images"):
        open_source(lst)
    with pytest.raises(HbvprError, match="matches no image"):
        open_source(str(tmp_path / "*.png"))
    with pytest.raises(HbvprError, match="source not found"):
        open_source(tmp_path / "missing")
    with pytest.raises(ConfigError, match="every must be an integer >= 1, got 0") as err:  # named by its field
        open_source(tmp_path, SourceOptions(every=0))
    assert err.value.fields == ("every",)
    _images(tmp_path / "f", n=2)
    with pytest.raises(HbvprError, match="select no frames"):
        open_source(tmp_path / "f", SourceOptions(start=5))
    zero = tmp_path / "zero.mp4"
    _video(zero, n=0)
    with pytest.raises(HbvprError, match="cannot open video|yields no frames"):  # an MP4 without frames
        list(iter_frames(open_source(zero)))
