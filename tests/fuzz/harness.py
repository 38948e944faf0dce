"""Fuzz harness for hbvpr's readers: seeds, a seeded mutator, and one runner per target.

Targets: ``hbvpr`` (``.hbvpr`` model files; half the cases edit the graph JSON and recompute the
checksum, so mutations reach graph validation), ``tflite`` (LCE flatbuffers), ``gt`` (ground truth:
VPR-Bench object ``.npy``, dense ``.npy``, VPR_Tutorial ``.npz``, CSV), ``image`` (image files),
``checkpoint`` (training checkpoints; needs torch) and ``map`` (``.hbmap`` place maps).
A case passes when the reader returns a valid result (models: an execution plan for one image is built,
allocating every buffer) or raises ``HbvprError`` with a one-line message naming the file. Anything else
(another exception, a MemoryError under the caller's ``setrlimit``, a hang) is a failure.

Models are planned with ``NUMBA_DISABLE_JIT=1`` (the plan allocates its buffers; no kernel is compiled
or run). Run as ``python tests/fuzz/harness.py TARGET CASES SEED [MEMORY_MB]``: prints one JSON object
``{"target", "cases", "ok", "refused", "failures": [...], "seconds"}``. ``make fuzz`` drives the same
runners with atheris (``tests/fuzz/atheris_readers.py``).
"""

from __future__ import annotations

import json
import os
import random
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

TARGETS = ("hbvpr", "tflite", "gt", "image", "checkpoint", "map")
N_QUERY, N_REF = 3, 4
FUZZ_LIMITS = {"max_array_bytes": 64 << 20, "max_tensor_bytes": 32 << 20, "max_image_pixels": 4_000_000}


# ---- seeds --------------------------------------------------------------------------------------------
def small_graph():
    """Return a 6-op HB-DS-like EngineGraph on a 9x9x3 input (every op kind but conv2d)."""
    from hbvpr.engine.packing import pack_signs
    from hbvpr.ir import EngineGraph, Op

    rng = np.random.default_rng(0)
    ops = [
        Op("depthwise_conv2d", "conv1_dw", "first", {"stride": [1, 1], "padding": "VALID", "depth_multiplier": 2},
           {"weights": rng.standard_normal((3, 3, 6)).astype(np.float32),
            "bias": rng.standard_normal(6).astype(np.float32)}),
        Op("quantize", "conv1_sign", "first"),
        Op("bconv2d", "conv1", "first", {"channels_in": 6, "stride": [1, 1], "padding": "VALID", "pad_values": 0,
                                         "activation": "NONE"},
           {"filter_bits": pack_signs(rng.standard_normal((40, 1, 1, 6))),
            "post_multiplier": np.ones(40, np.float32), "post_bias": np.zeros(40, np.float32)}),
        Op("max_pool2d", "pool1", "rest", {"filter": [2, 2], "stride": [2, 2], "padding": "SAME"}),
        Op("mul", "bn2_mul", "rest", {}, {"constant": rng.random(40).astype(np.float32)}),
        Op("add", "bn2_add", "rest", {}, {"constant": rng.standard_normal(40).astype(np.float32)}),
    ]
    return EngineGraph("fuzz", (9, 9, 3), ops, {"format": "fuzz"})


def seeds(target: str, folder: Path) -> list[Path]:
    """Write the valid seed files of ``target`` into ``folder``; return their paths."""
    folder.mkdir(parents=True, exist_ok=True)
    if target == "hbvpr":
        from hbvpr.formats.hbvpr_file import write_hbvpr

        return [write_hbvpr(small_graph(), folder / "seed.hbvpr")]
    if target == "tflite":
        from hbvpr.formats.tflite_write import write_tflite

        path = folder / "seed.tflite"
        write_tflite(small_graph(), path)
        return [path]
    if target == "gt":
        rows = np.empty((N_QUERY, 2), dtype=object)
        for q in range(N_QUERY):
            rows[q, 0], rows[q, 1] = q, [q, q + 1]
        np.save(folder / "vprbench.npy", rows, allow_pickle=True)
        dense = np.eye(N_QUERY, N_REF, dtype=bool)
        np.save(folder / "dense.npy", dense)
        np.savez(folder / "GT.npz", GThard=dense.T, GTsoft=dense.T)
        (folder / "pairs.csv").write_text("query,ref\n0,0\n1,r1.jpg\n2,3\n")
        return [folder / n for n in ("vprbench.npy", "dense.npy", "GT.npz", "pairs.csv")]
    if target == "image":
        import cv2

        img = (np.random.default_rng(1).random((12, 17, 3)) * 255).astype(np.uint8)
        out = []
        for ext in (".png", ".jpg", ".bmp", ".ppm", ".tif", ".webp"):
            ok, buf = cv2.imencode(ext, img)
            path = folder / f"seed{ext}"
            path.write_bytes(buf.tobytes())
            out.append(path)
        return out
    if target == "map":
        from hbvpr.maps.map import Map

        m = Map({"model": "fuzz", "weights_sha256": "0" * 64, "preprocess": "none", "descriptor": "bits",
                 "name": "fuzz"}, 256)
        rng = np.random.default_rng(2)
        m.add_codes(rng.integers(0, 256, (12, m.code_bytes), dtype=np.uint8),
                    meta=[{"path": f"p{i}.png", "x": float(i)} for i in range(12)])
        m.save(folder / "seed.hbmap")
        return [folder / "seed.hbmap"]
    if target == "checkpoint":
        import torch

        from hbvpr.train.checkpoint import save_checkpoint

        gen = torch.Generator().manual_seed(0)
        state = {"model": {"conv.weight": torch.randn(64, generator=gen), "bn.running_var": torch.ones(4)},
                 "optimizer": {"state": {}, "param_groups": [{"lr": 0.1, "betas": (0.9, 0.99)}]},
                 "epoch": 2, "config": {"epochs": 3}, "model_name": "HB1-FN"}
        return [save_checkpoint(state, folder / "last.pt")]
    raise ValueError(target)


# ---- mutation -----------------------------------------------------------------------------------------
_INTERESTING = [0, 1, 0x7F, 0x80, 0xFF, 0x7FFF, 0xFFFF, 0x7FFFFFFF, 0xFFFFFFFF, 40000, 20000, 1 << 20]


def mutate_bytes(data: bytes, rng: random.Random) -> bytes:
    """Return ``data`` with 1-8 random edits: bit flips, interesting ints, chunk copies/deletes, truncation."""
    buf = bytearray(data)
    for _ in range(rng.randint(1, 8)):
        if not buf:
            break
        kind = rng.random()
        pos = rng.randrange(len(buf))
        if kind < 0.35:
            buf[pos] ^= 1 << rng.randrange(8)
        elif kind < 0.6:
            width = rng.choice((1, 2, 4))
            value = rng.choice(_INTERESTING) & ((1 << (8 * width)) - 1)
            buf[pos:pos + width] = value.to_bytes(width, rng.choice(("little", "big")))
        elif kind < 0.75:
            a = rng.randrange(len(buf))
            buf[pos:pos] = buf[a:a + rng.randint(1, 64)]
        elif kind < 0.9:
            del buf[pos:pos + rng.randint(1, 64)]
        else:
            del buf[pos:]
    return bytes(buf)


_JSON_VALUES = [0, -1, 1, 2, 227.9, 1e308, 40000, 20000, 2 ** 31, 2 ** 62, "", "SAME", None, True, [], {},
                [1], [1, 2, 3], [0, 0], [2 ** 40, 1], "x" * 300]


def mutate_json(value, rng: random.Random):
    """Return a copy of the JSON value with one node replaced (ints scaled, types swapped, deep nesting)."""
    nodes = []

    def walk(v, parent, key):
        nodes.append((parent, key))
        children = v.items() if isinstance(v, dict) else enumerate(v) if isinstance(v, list) else ()
        for k, child in children:
            walk(child, v, k)

    value = json.loads(json.dumps(value))
    walk(value, None, None)
    for _ in range(rng.choice((1, 1, 1, 2, 3))):
        parent, key = rng.choice(nodes[1:])
        old = parent[key]
        r = rng.random()
        if r < 0.5 and isinstance(old, int) and not isinstance(old, bool):
            new = rng.choice([old * rng.choice((2, 1000, 40000, -1)), old + 0.5, str(old), [old], old + 1, 0])
        elif r < 0.5:
            new = [old]
            for _ in range(rng.choice((30, 40, 300))):
                new = [new]
        else:
            new = rng.choice(_JSON_VALUES)
        parent[key] = new
    return value


def mutate_hbvpr_graph(path: Path, rng: random.Random, out: Path) -> None:
    """Write to ``out`` the .hbvpr at ``path`` with its graph JSON mutated and the checksum recomputed."""
    from hbvpr.formats.hbvpr_file import payload_sha256

    with np.load(path, allow_pickle=False) as npz:
        members = {k: npz[k] for k in npz.files}
    document = json.loads(members["graph_json"].tobytes())
    part = rng.choice(("graph", "arrays", "graph"))
    document[part] = mutate_json(document[part], rng)
    if rng.random() < 0.15 and isinstance(document.get("arrays"), list):  # reshape an array consistently
        items = [i for i in document["arrays"] if isinstance(i, dict) and isinstance(i.get("member"), str) and i["member"] in members]
        if items:
            item = rng.choice(items)
            arr = members[item["member"]]
            new_shape = [max(1, d * rng.choice((1, 2, 3))) for d in arr.shape]
            members[item["member"]] = np.resize(arr, new_shape)
            item["shape"] = new_shape
    try:
        entries = [(i["key"], members[i["member"]]) for i in document["arrays"]]
        document["payload_sha256"] = payload_sha256(entries)
    except (KeyError, TypeError, AttributeError, ValueError, UnicodeEncodeError):
        pass  # the reader must refuse the malformed array list itself
    text = json.dumps(document, allow_nan=True)
    if rng.random() < 0.05:  # nesting far beyond Python's recursion limit, as raw text
        text = text.replace('"metadata": {', '"metadata": {"deep": ' + "[" * 100000 + "]" * 100000 + ", ", 1)
    members["graph_json"] = np.frombuffer(text.encode(), np.uint8)
    with open(out, "wb") as fh:
        np.savez(fh, **members)


def make_case(target: str, seed_files: list[Path], rng: random.Random, out_dir: Path, index: int) -> Path:
    """Write one mutated case file for ``target``; return its path."""
    seed = rng.choice(seed_files)
    out = out_dir / f"case{index:05d}{seed.suffix}"
    if target == "hbvpr" and rng.random() < 0.6:
        mutate_hbvpr_graph(seed, rng, out)
    else:
        out.write_bytes(mutate_bytes(seed.read_bytes(), rng))
    return out


# ---- running one case ---------------------------------------------------------------------------------
def run_case(target: str, path: Path) -> str:
    """Run one case; return "ok" or "refused"; raise anything else (the caller records a failure)."""
    from hbvpr.errors import HbvprError

    try:
        if target in ("hbvpr", "tflite"):
            from hbvpr.engine.runner import Plan

            if target == "hbvpr":
                from hbvpr.formats.hbvpr_file import read_hbvpr as read
            else:
                from hbvpr.formats.tflite_read import read_tflite as read
            graph = read(path)
            Plan(graph, 1, parallel=False, use_amx=False)  # allocates every buffer of one image
        elif target == "map":
            from hbvpr.maps.map import Map

            m = Map.open(path, verify=True)
            for i in range(m.n_places):
                m.meta(i)
            m.hamming_row(m.codes([0]) if m.n_places else np.zeros((1, m.code_bytes), np.uint8))
        elif target == "checkpoint":
            import warnings

            from hbvpr.train.checkpoint import load_checkpoint

            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # a version-1 mutant loads with a "no checksum" warning
                load_checkpoint(path)
        elif target == "gt":
            from hbvpr.vpr.groundtruth import load_gt_file

            load_gt_file(path, [f"q{i}.jpg" for i in range(N_QUERY)], [f"r{i}.jpg" for i in range(N_REF)])
        else:
            from hbvpr.vpr.images import read_rgb

            img = read_rgb(path)
            assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
    except HbvprError as exc:
        message = str(exc)
        if "\n" in message.strip() or path.name not in message:
            raise AssertionError(f"HbvprError not one line naming the file: {message[:300]!r}") from None
        return "refused"
    return "ok"


def run_batch(target: str, n_cases: int, seed: int) -> dict:
    """Generate and run ``n_cases`` mutated cases of ``target``; return the summary dict."""
    from hbvpr import limits

    limits.set_limits(**FUZZ_LIMITS)
    rng = random.Random(seed)
    start = time.perf_counter()
    counts = {"ok": 0, "refused": 0}
    failures = []
    with tempfile.TemporaryDirectory(prefix=f"hbvpr-fuzz-{target}-") as tmp:
        tmp = Path(tmp)
        seed_files = seeds(target, tmp / "seeds")
        for path in seed_files:  # the seeds themselves are valid
            assert run_case(target, path) == "ok", path
        for i in range(n_cases):
            case = make_case(target, seed_files, rng, tmp, i)
            try:
                counts[run_case(target, case)] += 1
            except BaseException as exc:  # noqa: BLE001 - every escape is a finding
                if isinstance(exc, KeyboardInterrupt):
                    raise
                failures.append({"case": i, "file": case.name, "error": f"{type(exc).__name__}: {exc}"[:400],
                                 "bytes_hex": case.read_bytes()[:2048].hex()})
            case.unlink()
    return {"target": target, "cases": n_cases, **counts, "failures": failures,
            "seconds": round(time.perf_counter() - start, 2)}


def main(argv: list[str]) -> int:
    target, n_cases, seed = argv[0], int(argv[1]), int(argv[2])
    os.environ["NUMBA_DISABLE_JIT"] = "1"  # plans only allocate here; binding them must not compile kernels
    if len(argv) > 3:
        import resource

        limit = int(argv[3]) << 20
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    sys.stdout.write(json.dumps(run_batch(target, n_cases, seed)) + "\n")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "src"))
    raise SystemExit(main(sys.argv[1:]))
