"""First-hour friction of the map commands: --skip-bad-images, clean error lines, quiet OpenCV/FFmpeg."""

from __future__ import annotations

import re
import shutil

import cv2
import pytest
from maps_helpers import run_cli

from hbvpr.maps.map import Map


@pytest.fixture()
def folder_with_a_bad_image(sample_dir, tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    files = sorted((sample_dir / "summer").iterdir(), key=lambda p: p.name)[:4]
    for f in files:
        shutil.copy(f, folder / f.name)
    (folder / files[1].name).write_bytes(files[1].read_bytes()[:300])  # truncated
    return folder, [f.name for f in files]


@pytest.mark.slow
def test_skip_bad_images_on_map_commands(folder_with_a_bad_image, tmp_path):
    folder, names = folder_with_a_bad_image
    out = tmp_path / "m.hbmap"
    proc = run_cli("map", "build", folder, "-o", out, "-q", check=False)
    assert proc.returncode == 2 and "use --skip-bad-images" in proc.stderr and not out.exists()
    proc = run_cli("map", "build", folder, "-o", out, "-q", "--skip-bad-images")
    assert f"skipping unreadable image {folder / names[1]}" in proc.stderr
    m = Map.open(out)
    assert len(m) == 3 and [m.meta(i)["path"].rsplit("/", 1)[1] for i in range(3)] == [names[0], *names[2:]]
    for args in (["map", "add", out, folder], ["map", "query", out, folder], ["loop", folder, "--threshold", "2"],
                 ["map", "calibrate", out, folder, "--tolerance", "0", "--exclude-recent", "0"]):
        proc = run_cli(*args, "-q", "--skip-bad-images", check=False)
        assert "unrecognized arguments" not in proc.stderr and "skipping unreadable image" in proc.stderr, args
        assert proc.returncode in (0, 2) and "internal error" not in proc.stderr, (args, proc.stderr)
    assert len(Map.open(out)) == 3 + 3  # map add appended the three readable frames


@pytest.mark.slow
def test_error_line_does_not_run_into_the_progress_bar(folder_with_a_bad_image, tmp_path):
    folder, _ = folder_with_a_bad_image
    proc = run_cli("map", "build", folder, "-o", tmp_path / "m.hbmap", check=False)  # with the progress bar
    assert proc.returncode == 2
    assert re.search(r"(^|[\r\n])hbvpr: error: cannot read image", proc.stderr), repr(proc.stderr)
    assert not re.search(r"frame/s\]hbvpr", proc.stderr), repr(proc.stderr)


def test_broken_video_is_one_error_line(sample_dir, tmp_path):
    first = cv2.imread(str(sorted((sample_dir / "summer").iterdir())[0]))
    video = tmp_path / "v.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 5.0, first.shape[1::-1])
    for _ in range(4):
        writer.write(first)
    writer.release()
    broken = tmp_path / "broken.mp4"
    broken.write_bytes(video.read_bytes()[: video.stat().st_size // 2])  # no moov atom
    proc = run_cli("map", "build", broken, "-o", tmp_path / "b.hbmap", "-q", check=False)
    assert proc.returncode == 2
    assert proc.stderr.splitlines() == [f"hbvpr: error: cannot open video {broken} (not a video, or a codec "
                                        "OpenCV cannot read)"], proc.stderr  # no "[mov,mp4,...] moov atom not found"
