"""CLI error reporting: HbvprError -> one line, exit 2; any other exception -> one line, exit 1, --debug."""

from __future__ import annotations

import pytest

from hbvpr import cli, limits
from hbvpr.cli import complexity
from hbvpr.errors import HbvprError


def _raising(exc):
    def run(args):
        raise exc
    return run


def test_hbvpr_error_is_one_line_exit_2(monkeypatch, capsys):
    monkeypatch.setattr(complexity, "run", _raising(HbvprError("bad file 'x'\n  second line")))
    assert cli.main(["complexity"]) == 2
    assert capsys.readouterr().err == "hbvpr: error: bad file 'x' second line\n"


def test_unexpected_exception_is_one_line_exit_1_and_debug_shows_it(monkeypatch, capsys):
    monkeypatch.setattr(complexity, "run", _raising(ZeroDivisionError("division\nby zero")))
    monkeypatch.delenv("HBVPR_DEBUG", raising=False)
    assert cli.main(["complexity"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert err.startswith("hbvpr: internal error: ZeroDivisionError: division by zero")
    assert "run with --debug for the traceback" in err
    with pytest.raises(ZeroDivisionError):
        cli.main(["complexity", "--debug"])
    monkeypatch.setenv("HBVPR_DEBUG", "1")
    with pytest.raises(ZeroDivisionError):
        cli.main(["complexity"])


def test_limit_flags_are_applied(monkeypatch):
    seen = {}
    monkeypatch.setattr(complexity, "run", lambda args: seen.update(limits=limits.current()) or 0)
    try:
        assert cli.main(["complexity", "--max-image-pixels", "1000", "--max-tensor-bytes", "2_000"]) == 0
        assert seen["limits"].max_image_pixels == 1000 and seen["limits"].max_tensor_bytes == 2000
    finally:
        limits.reset_limits()
    assert cli.main(["complexity", "--max-array-bytes", "-5"]) == 2
