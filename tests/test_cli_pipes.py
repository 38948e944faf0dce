"""Output into a closed pipe (``hbvpr ... | head -1``) ends quietly: status 141, nothing on stderr."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import pytest

from hbvpr.cli import EXIT_CLOSED_PIPE


def _synthetic_map(tmp_path):
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "maps"))
    from maps_helpers import synthetic_map

    path = tmp_path / "s.hbmap"
    synthetic_map(20).save(path)
    return path


def _into_closed_pipe(args) -> subprocess.CompletedProcess:
    """Run ``python -m hbvpr.cli ARGS`` with stdout a pipe whose reader is already closed."""
    r, w = os.pipe()
    os.close(r)
    try:
        return subprocess.run([sys.executable, "-m", "hbvpr.cli", *map(str, args)], stdout=w,
                              stderr=subprocess.PIPE, text=True, timeout=300)
    finally:
        os.close(w)


@pytest.mark.parametrize("args", [["models", "list"], ["evaluate", "--list"], ["map", "info", "MAP"]])
def test_closed_pipe_ends_quietly(tmp_path, args):
    args = [str(_synthetic_map(tmp_path)) if a == "MAP" else a for a in args]
    proc = _into_closed_pipe(args)
    assert proc.returncode == EXIT_CLOSED_PIPE == 141
    assert proc.stderr == ""  # no "internal error: BrokenPipeError", no "Exception ignored"


@pytest.mark.skipif(shutil.which("head") is None or shutil.which("bash") is None, reason="needs bash and head")
def test_head_minus_one(tmp_path):
    m = _synthetic_map(tmp_path)
    for cmd, first in [(f"{sys.executable} -m hbvpr.cli models list | head -1", "models under"),
                       (f"{sys.executable} -m hbvpr.cli map info {m} | head -1", "path ")]:
        proc = subprocess.run(["bash", "-c", cmd], capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0 and proc.stdout.startswith(first) and len(proc.stdout.splitlines()) == 1
        assert proc.stderr == "", proc.stderr


def test_a_broken_pipe_that_is_not_stdout_is_still_a_bug(capsys, monkeypatch):
    """A BrokenPipeError from another pipe (stdout fine) stays an internal error, not a quiet exit."""
    import hbvpr.cli as cli

    def boom(args):
        raise BrokenPipeError(32, "Broken pipe")

    parser_args = cli.build_parser().parse_args(["models", "list"])
    parser_args.func = boom
    assert cli._run(parser_args) == 1
    assert "internal error: BrokenPipeError" in capsys.readouterr().err
