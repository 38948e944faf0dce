"""Every file in ../shared/hostile gives exit status 2 and one ``hbvpr: error:`` line naming the file and
the limit or defect, with no traceback and a peak RSS under 1 GB (the child runs under ``setrlimit``, so
a regression fails instead of swapping)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

PEAK_RSS_LIMIT_MB = 1024
ADDRESS_SPACE_MB = 4096  # the child's RLIMIT_AS: numba/LLVM reserve address space beyond what they use

_CHILD = """
import resource, sys
limit = int(sys.argv[1]) << 20
resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
from hbvpr.cli import main
try:
    code = main(sys.argv[3:])
finally:
    # VmHWM: this process's own peak RSS (ru_maxrss would include the forking parent's, kept across exec)
    hwm = [ln.split()[1] for ln in open("/proc/self/status") if ln.startswith("VmHWM:")]
    with open(sys.argv[2], "w") as fh:
        fh.write(hwm[0] if hwm else str(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss))
sys.stdout.flush(); sys.stderr.flush()
sys.exit(code)
"""

# file (relative to hostile/) -> what the message must say (the limit or the defect)
EXPECTED = {
    "models/dw_stride_40000.tflite": r"stride",
    "models/dw_multiplier_20000.tflite": r"depth_multiplier",
    "models/bomb.hbvpr": r"above the limit of .* \(max_array_bytes",
    "models/hugehdr.hbvpr": r"above the limit of .* \(max_array_bytes",
    "gt/similarity_as_gt.npy": r"must be boolean or 0/1 integers, found dtype float",
    "gt/structured.npy": r"structured dtype",
    "gt/truncated.npz": r"not a valid \.npz \(zip\) archive",
    "gt/is_npy.npz": r"is a single \.npy array, not a \.npz archive",
    "gt/huge_field.csv": r"line 1 is longer than \d+ characters",
    "images/ppm_header_100000x100000.jpg": r"declares 100000x100000 = .* pixels, above the limit of 100,000,000",
}


def run_limited(args: list[str], tmp_path: Path, env: dict | None = None) -> tuple[int, str, str, float]:
    """Run ``hbvpr ARGS`` in a memory-limited child; return (status, stdout, stderr, peak RSS in MB)."""
    rss_file = tmp_path / f"rss{len(list(tmp_path.glob('rss*')))}.txt"
    proc = subprocess.run([sys.executable, "-c", _CHILD, str(ADDRESS_SPACE_MB), str(rss_file), *args],
                          capture_output=True, text=True, timeout=300,
                          env={**os.environ, "OPENCV_LOG_LEVEL": "OFF", "HBVPR_DEBUG": "", **(env or {})})
    peak_mb = int(rss_file.read_text()) / 1024 if rss_file.exists() else float("nan")
    return proc.returncode, proc.stdout, proc.stderr, peak_mb


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    """Tiny --ref/--query image folders (two 40x30 PNGs each)."""
    cv2 = pytest.importorskip("cv2")
    root = tmp_path_factory.mktemp("hostile_imgs")
    rng = np.random.default_rng(0)
    for side in ("ref", "query"):
        (root / side).mkdir()
        for i in range(2):
            cv2.imwrite(str(root / side / f"{i}.png"), (rng.random((30, 40, 3)) * 255).astype(np.uint8))
    return root


def _command(rel: str, path: Path, hostile: Path, folders: Path, tmp_path: Path) -> list[str]:
    common = ["evaluate", "--no-cache", "--quiet"]
    if rel.startswith("gt/"):
        return [*common, "--similarity", str(hostile / "gt" / "S.npy"), "--gt", str(path)]
    if rel.startswith("models/"):
        return [*common, "--method", str(path), "--ref", str(folders / "ref"), "--query", str(folders / "query"),
                "--tolerance", "0"]
    ref = tmp_path / "ref_with_hostile"
    ref.mkdir(exist_ok=True)
    for p in (folders / "ref").iterdir():
        (ref / p.name).write_bytes(p.read_bytes())
    (ref / path.name).write_bytes(path.read_bytes())  # a copy in a temporary folder
    return [*common, "--method", "HOG", "--ref", str(ref), "--query", str(folders / "query"), "--tolerance", "0"]


def _check(rel: str, hostile: Path, folders: Path, tmp_path: Path) -> None:
    path = hostile / rel
    status, out, err, peak_mb = run_limited(_command(rel, path, hostile, folders, tmp_path), tmp_path)
    assert status == 2, (status, err[-2000:])
    assert "Traceback" not in err and "Traceback" not in out
    lines = [ln for ln in err.splitlines() if ln.startswith("hbvpr: error:")]
    assert len(lines) == 1, err
    assert path.name in lines[0], lines[0]
    if rel in EXPECTED:
        assert re.search(EXPECTED[rel], lines[0]), lines[0]
    assert peak_mb < PEAK_RSS_LIMIT_MB, f"{rel}: peak RSS {peak_mb:.0f} MB"


@pytest.mark.slow
@pytest.mark.parametrize("rel", sorted(EXPECTED))
def test_hostile_file_is_a_clear_bounded_error(rel, hostile_dir, folders, tmp_path):
    assert (hostile_dir / rel).is_file(), f"hostile file missing: {rel}"
    _check(rel, hostile_dir, folders, tmp_path)


@pytest.mark.slow
def test_every_other_hostile_file_too(hostile_dir, folders, tmp_path):
    """Files added to ../shared/hostile later get the generic checks (exit 2, one line naming the file)."""
    others = sorted(str(p.relative_to(hostile_dir)) for p in hostile_dir.rglob("*")
                    if p.is_file() and p.parent != hostile_dir and p.name != "S.npy"
                    and str(p.relative_to(hostile_dir)) not in EXPECTED)
    for rel in others:
        _check(rel, hostile_dir, folders, tmp_path)


@pytest.mark.slow
def test_hostile_image_is_skipped_with_skip_bad_images(hostile_dir, folders, tmp_path):
    rel = "images/ppm_header_100000x100000.jpg"
    args = _command(rel, hostile_dir / rel, hostile_dir, folders, tmp_path) + ["--skip-bad-images"]
    status, out, err, peak_mb = run_limited(args, tmp_path)
    assert status == 0, err[-2000:]
    assert "Traceback" not in err
    assert "ppm_header_100000x100000.jpg" in out + err
    assert peak_mb < PEAK_RSS_LIMIT_MB
