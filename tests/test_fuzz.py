"""Bounded in-suite fuzzing of the readers (.hbvpr, .tflite, ground truth, images, checkpoints, maps).

Each target runs its cases in one child process (``tests/fuzz/harness.py``) under an address-space
``setrlimit``, so a mutated file that makes a reader allocate what its header declares fails the test
(MemoryError) instead of swapping the machine. Every case must give a valid result or an ``HbvprError``
with a one-line message naming the file -- what the CLI prints as ``hbvpr: error: ...`` with exit status 2.
The same seeds and runners drive ``make fuzz`` (atheris, coverage-guided, for longer runs).
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

HARNESS = Path(__file__).resolve().parent / "fuzz" / "harness.py"
CASES = {"hbvpr": 120, "tflite": 100, "gt": 150, "image": 100, "map": 80}  # + 80 checkpoints: < 1 minute
if importlib.util.find_spec("torch") is not None:
    CASES["checkpoint"] = 80
ADDRESS_SPACE_MB = 3072


@pytest.mark.slow
def test_fuzzed_readers_give_a_result_or_a_clear_error():
    env = {**os.environ, "OPENCV_LOG_LEVEL": "OFF"}
    procs = {t: subprocess.Popen([sys.executable, str(HARNESS), t, str(n), "20261214", str(ADDRESS_SPACE_MB)],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
             for t, n in CASES.items()}
    summaries, problems = {}, []
    for target, proc in procs.items():
        try:
            out, err = proc.communicate(timeout=240)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, err = proc.communicate()
            problems.append(f"{target}: timed out (a hang?)")
            continue
        if proc.returncode != 0 or not out.strip():
            problems.append(f"{target}: harness exited {proc.returncode}: {err[-1500:]}")
            continue
        summary = json.loads(out.strip().splitlines()[-1])
        summaries[target] = summary
        problems += [f"{target} case {f['case']} ({f['file']}): {f['error']}" for f in summary["failures"]]
    assert not problems, "\n".join(problems[:20])
    for target, s in summaries.items():
        assert s["ok"] + s["refused"] == CASES[target]
        assert s["refused"] > 0, f"{target}: no mutation was refused, the mutator does nothing"


@pytest.mark.slow
def test_fuzzed_files_through_the_cli_exit_2_with_one_line(tmp_path):
    """A sample of mutants through the real CLI (memory-limited child): exit 0, or 2 with one error line."""
    import random

    sys.path.insert(0, str(HARNESS.parent))
    sys.path.insert(0, str(HARNESS.parents[1]))
    import harness
    from test_hostile import run_limited

    rng = random.Random(7)
    S = tmp_path / "S.npy"
    import numpy as np

    np.save(S, np.random.default_rng(0).random((harness.N_QUERY, harness.N_REF)).astype(np.float32))
    commands = []
    for target in ("gt", "hbvpr", "tflite"):
        seeds = harness.seeds(target, tmp_path / "seeds" / target)
        for i in range(4):
            case = harness.make_case(target, seeds, rng, tmp_path, len(commands))
            if target == "gt":
                commands.append((case, ["evaluate", "--similarity", str(S), "--gt", str(case), "--no-cache"]))
            else:
                commands.append((case, ["export", str(case), "--format", "engine", "-o", str(case) + ".out.hbvpr"]))
    for case, args in commands:
        status, out, err, peak_mb = run_limited(args, tmp_path)
        assert status in (0, 2) and "Traceback" not in err, (case.name, status, err[-1500:])
        if status == 2:
            lines = [ln for ln in err.splitlines() if ln.startswith("hbvpr: error:")]
            assert len(lines) == 1 and case.name in lines[0], err
        assert peak_mb < 1024
