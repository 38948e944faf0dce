"""Every code block of the README and of docs/*.md declares whether it runs (python, sh) or is a synopsis
(text); the python and sh blocks are executed against ../shared, so the documentation cannot drift from the
code. Expensive jobs are written as text blocks: their complete ``hbvpr ...`` lines are only parsed."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FENCE = re.compile(r"^(\s*)```(\w*)\s*$")


DOCUMENTS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def doc_blocks(path: Path) -> list[dict]:
    """Return the fenced blocks of one markdown file: file, line (1-based), language, section title, code."""
    blocks, section, current = [], "", None
    name = path.relative_to(ROOT).as_posix()
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if current is None and line.startswith("## "):
            section = line[3:].strip()
        match = FENCE.match(line)
        if match and current is None:
            current = {"file": name, "line": number, "lang": match.group(2), "section": section,
                       "indent": len(match.group(1)), "code": []}
        elif match and current is not None:
            current["code"] = "\n".join(c[current["indent"]:] for c in current["code"]) + "\n"
            blocks.append(current)
            current = None
        elif current is not None:
            current["code"].append(line)
    assert current is None, f"unterminated code block in {name}"
    return blocks


BLOCKS = [block for path in DOCUMENTS for block in doc_blocks(path)]
README = [b for b in BLOCKS if b["file"] == "README.md"]
OUTSIDE_MAKE = "Using `hbvpr` outside `make`"


def _where(block) -> str:
    return f"{block['file']}:{block['line']}"


def test_every_block_says_whether_it_runs():
    assert all(b["lang"] in ("python", "sh", "text") for b in BLOCKS), [
        (_where(b), b["lang"]) for b in BLOCKS if b["lang"] not in ("python", "sh", "text")]
    quick = [b["lang"] for b in README if b["section"] == "Quick start"]
    assert "python" in quick and "sh" in quick
    (outside,) = [b for b in README if b["section"] == OUTSIDE_MAKE]
    assert outside["lang"] == "sh" and "hbvpr demo" in outside["code"] and ".venv/bin/activate" in outside["code"]


@pytest.fixture
def readme_env(tmp_path, models_dir, data_dir):
    """Environment and working folder of a user after `make demo`: hbvpr on PATH, the HBVPR_* variables."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    wrapper = bin_dir / "hbvpr"
    wrapper.write_text(f'#!/bin/sh\nexec "{sys.executable}" -m hbvpr.cli "$@"\n')
    wrapper.chmod(0o755)
    (bin_dir / "python").symlink_to(sys.executable)
    env = dict(os.environ, PATH=f"{bin_dir}{os.pathsep}{os.environ.get('PATH', '')}", PYTHONPATH=str(ROOT / "src"),
               HBVPR_MODELS=str(models_dir), HBVPR_DATA=str(data_dir), HBVPR_CACHE=str(tmp_path / "cache"),
               HBVPR_FAST_EXIT="1")
    env.setdefault("NUMBA_CACHE_DIR", str(ROOT / ".cache" / "numba"))
    work = tmp_path / "work"
    work.mkdir()
    return env, work


def _run(cmd, env, cwd, block):
    proc = subprocess.run(cmd, env=env, cwd=cwd, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, (f"block at {_where(block)} failed (exit {proc.returncode}):\n"
                                  f"{block['code']}\n--- stdout\n{proc.stdout[-3000:]}\n--- stderr\n{proc.stderr[-3000:]}")
    return proc


@pytest.mark.slow
@pytest.mark.parametrize("block", [b for b in BLOCKS if b["lang"] == "python"], ids=_where)
def test_python_block_runs_as_pasted(block, readme_env):
    env, work = readme_env
    _run([sys.executable, "-c", block["code"]], env, work, block)


@pytest.mark.slow
@pytest.mark.parametrize("block", [b for b in BLOCKS if b["lang"] == "sh" and not (
    b["file"] == "README.md" and b["section"] == OUTSIDE_MAKE)], ids=_where)
def test_shell_block_runs_as_pasted(block, readme_env):
    env, work = readme_env
    proc = _run(["bash", "-e", "-o", "pipefail", "-c", block["code"]], env, work, block)
    assert "hbvpr: error" not in proc.stderr


@pytest.mark.slow
def test_outside_make_lines_run_hbvpr_demo(tmp_path):
    """The README's lines for a shell after `make demo` (needs the checkout's .venv, as after make)."""
    if not (ROOT / ".venv" / "bin" / "activate").is_file():
        if os.environ.get("CI"):
            pytest.fail("CI runs after `make test`, which creates .venv")
        pytest.skip("no .venv in this checkout (run `make demo` first)")
    (block,) = [b for b in README if b["section"] == OUTSIDE_MAKE]
    env = {k: v for k, v in os.environ.items() if not k.startswith(("HBVPR_", "VIRTUAL_ENV", "PYTHONPATH"))}
    proc = _run(["bash", "-e", "-c", block["code"]], env, ROOT, block)
    row = next(line for line in proc.stdout.splitlines() if line.startswith("HB12-FN ") and "BNN" in line)
    assert row.split()[3:6] == ["0.633", "0.917", "90.9"]


def _text_block_commands() -> list[tuple[str, list[str]]]:
    """Return ("file:line", argv) of every complete `hbvpr ...` command in the text blocks.

    Synopsis lines (with ``[optional]`` parts, ``a|b`` choices or ``...``) and lines with placeholders
    in capitals (``SOURCE``, ``T``) are usage patterns, not commands, and are left out.
    """
    import shlex

    commands = []
    for block in (b for b in BLOCKS if b["lang"] == "text"):
        for offset, line in enumerate(block["code"].splitlines(), start=1):
            line = line.split("  #")[0].strip()
            if not re.match(r"^([A-Z_]+=\S*\s+)*hbvpr\s", line) or "\\" in line:  # not a command, continued
                continue
            words = shlex.split(line, comments=True)
            while words and re.fullmatch(r"[A-Z_]+=\S*", words[0]):
                words = words[1:]  # VAR=value hbvpr ...
            if not words or words[0] != "hbvpr" or any(c in line for c in "[]|") or "..." in line:
                continue
            if any(re.fullmatch(r"[A-Z][A-Z0-9_]*", w) for w in words[1:]):
                continue
            commands.append((f"{block['file']}:{block['line'] + offset}", words[1:]))
    return commands


def test_the_docs_have_blocks_that_run():
    """At least five topic files in docs/ carry python or sh blocks (run by the tests above)."""
    running = {b["file"] for b in BLOCKS if b["lang"] in ("python", "sh") and b["file"].startswith("docs/")}
    assert len(running) >= 5, sorted(running)


@pytest.mark.parametrize("line, argv", _text_block_commands(), ids=lambda v: v if isinstance(v, str) else "")
def test_text_block_commands_use_real_flags(line, argv):
    """Commands shown but not run (long jobs) still use existing subcommands, flags and values."""
    from hbvpr.cli import build_parser

    try:
        build_parser().parse_args(argv)
    except SystemExit as exc:  # argparse's error exit
        pytest.fail(f"{line}: `hbvpr {' '.join(argv)}` does not parse (exit {exc.code})")
