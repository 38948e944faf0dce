"""``hbvpr benchmark --map-search 10000,1000000``: query time of map search at scale, exact vs faiss HNSW.

For each size N a map is made of real descriptors (the reference traversal of ``nordland_64x32``, or
``nordland_sample`` when it is missing, described with the model) padded with uniformly random codes to N
places; queries are real descriptors of the other traversal. Per backend and thread count, one query at
a time (k = 1) is timed ``repeats`` times (median and p90 in ms). ``map-faiss-hnsw`` also reports
``recall_at_1``: the fraction of queries whose HNSW top-1 has the exact top-1's Hamming distance (the
exact search's own result, ties included), and ``build_s``. ``opened_rss_mb`` (largest size only): the
resident memory of a fresh process after ``Map.open`` of the saved map and one exact query, against
``codes_mb`` = N x 1,152 bytes (the codes are memory-mapped, not read into new copies). ``loop-step``
(sizes up to 100,000): ``LoopCloser.step`` on a decoded 640x480 frame at 1 thread (describe + search +
decision), ``--sequence`` 1 and 20.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ..errors import HbvprError
from ..paths import data_dir

REAL_DATASETS = ("nordland_64x32", "nordland_sample")
N_QUERIES = 100


def real_codes(model: str, log=None, dataset: str | None = None) -> tuple[np.ndarray, np.ndarray, str]:
    """Return (reference codes uint8 [n_ref, W], query codes uint8 [n_q, W], dataset name)."""
    from ..maps.describe import iter_described, load_describer
    from ..vpr.sources import SourceOptions, open_source

    describer = load_describer(model, 2)
    for name in (dataset,) if dataset else REAL_DATASETS:
        root = data_dir() / name
        if (root / "summer").is_dir() and (root / "winter").is_dir():
            if log:
                log(f"describing {name} with {model} for the map-search benchmark")
            ref = [c for c, _, _ in iter_described(describer, open_source(root / "summer"))]
            winter = open_source(root / "winter", SourceOptions(stop=N_QUERIES))
            qry = [c for c, _, _ in iter_described(describer, winter)]
            return np.concatenate(ref), np.concatenate(qry), name
    raise HbvprError(f"--map-search needs real descriptors: none of {', '.join(REAL_DATASETS)} under {data_dir()}")


def padded_map(real: np.ndarray, size: int, seed: int = 0):
    """Return a Map of ``size`` places: ``real`` codes first, then uniformly random codes."""
    from ..maps.map import Map, _Segment

    rng = np.random.default_rng(seed)
    codes = np.empty((size, real.shape[1]), np.uint8)
    n_real = min(size, len(real))
    codes[:n_real] = real[:n_real]
    for a in range(n_real, size, 1 << 16):
        b = min(size, a + (1 << 16))
        codes[a:b] = rng.integers(0, 256, (b - a, real.shape[1]), dtype=np.uint8)
    m = Map({"model": "benchmark", "weights_sha256": None, "preprocess": None, "descriptor": None,
             "name": "benchmark"}, real.shape[1] * 8)
    m._segments.append(_Segment(0, codes, meta_loader=lambda: {}))
    return m


def _time_queries(m, queries: np.ndarray, backend: str, repeats: int) -> tuple[list[float], np.ndarray]:
    m.search_bits(queries[:1], 1, backend=backend)  # warm-up (compile, page in)
    times, found = [], []
    for r in range(repeats):
        q = queries[r % len(queries) : r % len(queries) + 1]
        t0 = time.perf_counter()
        scores, _ids = m.search_bits(q, 1, backend=backend)
        times.append((time.perf_counter() - t0) * 1e3)
        found.append(scores[0, 0])
    return times, np.asarray(found)


def _record(backend: str, size: int, threads: int, times: list[float], **extra) -> dict:
    return {"backend": backend, "map_size": int(size), "threads": int(threads),
            "median_ms": float(np.median(times)), "p90_ms": float(np.percentile(times, 90)),
            "repeats": len(times), **extra}


LOOP_STEP_MAX_PLACES = 100_000


def loop_step_records(model: str, ref: np.ndarray, size: int, repeats: int, log=None) -> list[dict]:
    """Return ``loop-step`` records: ``LoopCloser.step`` on a decoded 640x480 frame, 1 thread, sequence 1 and 20.

    The map holds ``size`` places (the real codes padded with random ones) under the real model, so a
    step is describe (the model's preprocessing resizes 640x480 to 227x227) + search + decision;
    ``add=False`` keeps the map at ``size`` places.
    """
    import cv2

    from ..maps.loop import LoopCloser
    from ..maps.map import Map, _Segment
    from ..vpr.images import list_images, read_rgb

    sample = next((data_dir() / n / "winter" for n in ("nordland_sample", "nordland_64x32")
                   if (data_dir() / n / "winter").is_dir()), None)
    if sample is None:
        return []
    frame = cv2.resize(read_rgb(list_images(sample)[0]), (640, 480), interpolation=cv2.INTER_LINEAR)
    m = Map.create(model, threads=1)
    m._segments.append(_Segment(0, padded_map(ref, size)._segments[0].codes, meta_loader=lambda: {}))
    out = []
    for sequence in (1, 20):
        closer = LoopCloser(m, threshold=0.9, exclude_recent=50, sequence=sequence, add=False)
        for _ in range(3):
            closer.step(frame)
        times = []
        for _ in range(max(repeats, sequence + 5)):
            times.append(closer.step(frame).latency_ms)
        out.append(_record("loop-step", size, 1, times, sequence=sequence, frame="640x480"))
        if log:
            log(f"loop-step N={size:>8} threads=1 sequence={sequence}: {out[-1]['median_ms']:.3f} ms")
    return out


def opened_rss_mb(path: Path, query: np.ndarray, verify: bool | None = None) -> dict:
    """Return {"rss_before_mb", "opened_rss_mb", "after_query_rss_mb"} of a fresh process opening ``path``.

    ``verify`` as ``Map.open`` (None: codes checksummed only up to ``store.VERIFY_CODES_BYTES``; the
    checksum pass maps the codes only while it reads them, so they do not stay resident).
    """
    code = (
        "import sys, numpy as np\n"
        "def rss():\n"
        "    for line in open('/proc/self/status'):\n"
        "        if line.startswith('VmRSS:'): return int(line.split()[1]) / 1024\n"
        "from hbvpr.maps.map import Map\nfrom hbvpr.maps import persist, search\n"
        "q = np.frombuffer(bytes.fromhex(sys.argv[2]), np.uint8)[None, :]\n"
        "search.topk(q, q, 1)\nbefore = rss()\nm = Map.open(sys.argv[1], verify=eval(sys.argv[3]))\nopened = rss()\n"
        "m.search_bits(q, 1, backend='exact')\nprint(before, opened, rss())\n")
    out = subprocess.run([sys.executable, "-c", code, str(path), query.tobytes().hex(), repr(verify)],
                         capture_output=True,
                         text=True, timeout=600, env=dict(os.environ))
    if out.returncode != 0:
        raise HbvprError(f"map-search memory probe failed: {out.stderr.strip()[-500:]}")
    before, opened, after = (float(v) for v in out.stdout.split())
    return {"rss_before_mb": before, "opened_rss_mb": opened, "after_query_rss_mb": after}


def run_map_search(sizes, model: str = "HB12-FN", threads=(1, 2), repeats: int = 30, hnsw: bool = True,
                   memory: bool = True, log=None, dataset: str | None = None) -> list[dict]:
    """Return the benchmark records (module docstring) for maps of the given sizes."""
    ref, qry, dataset = real_codes(model, log, dataset)
    records = []
    for size in sorted(int(s) for s in sizes):
        m = padded_map(ref, size)
        exact_best = None
        for t in threads:
            m.threads = int(t)
            times, found = _time_queries(m, qry, "exact", repeats)
            exact_best = found if exact_best is None else exact_best
            records.append(_record("map-exact", size, t, times, dataset=dataset, n_real=min(size, len(ref))))
            if log:
                log(f"map-exact  N={size:>8} threads={t}: {records[-1]['median_ms']:.3f} ms")
        if hnsw:
            t0 = time.perf_counter()
            m.threads = max(threads)
            m.build_index("faiss-hnsw")
            build_s = time.perf_counter() - t0
            exact_scores, _ = m.search_bits(qry, 1, backend="exact")
            hnsw_scores, _ = m.search_bits(qry, 1, backend="faiss-hnsw")
            recall = float(np.mean(hnsw_scores[:, 0] == exact_scores[:, 0]))
            for t in threads:
                m.threads = int(t)
                times, _ = _time_queries(m, qry, "faiss-hnsw", repeats)
                records.append(_record("map-faiss-hnsw", size, t, times, recall_at_1=recall, build_s=build_s,
                                       params=m.index.params, dataset=dataset, n_real=min(size, len(ref))))
                if log:
                    log(f"map-faiss-hnsw N={size:>8} threads={t}: {records[-1]['median_ms']:.3f} ms, "
                        f"recall@1 {recall:.3f}")
            m.index = None
        if size <= LOOP_STEP_MAX_PLACES:
            records.extend(loop_step_records(model, ref, size, repeats, log))
        if memory and size == max(int(s) for s in sizes):
            with tempfile.TemporaryDirectory(prefix="hbvpr-mapsearch-") as tmp:
                path = Path(tmp) / "big.hbmap"
                m.save(path)
                mem = opened_rss_mb(path, qry[0])
            records.append({"backend": "map-open", "map_size": size, "threads": 1,
                            "codes_mb": size * m.code_bytes / 2**20, **mem})
            if log:
                log(f"map-open N={size}: RSS {mem['opened_rss_mb']:.1f} MB after open, "
                    f"{mem['after_query_rss_mb']:.1f} MB after a query (codes {size * m.code_bytes / 2**20:.0f} MB)")
        del m
    return records


def format_records(records: list[dict]) -> str:
    """Return a plain-text table of the records."""
    lines = [f"{'backend':16s} {'map_size':>9s} {'threads':>7s} {'median_ms':>10s} {'p90_ms':>9s} {'recall@1':>8s}"]
    for r in records:
        if r["backend"] == "loop-step":
            lines.append(f"{'loop-step L=' + str(r['sequence']):16s} {r['map_size']:>9d} {r['threads']:>7d} "
                         f"{r['median_ms']:>10.3f} {r['p90_ms']:>9.3f}")
            continue
        if r["backend"] == "map-open":
            lines.append(f"{'map-open':16s} {r['map_size']:>9d} {'':>7s} RSS {r['opened_rss_mb']:.1f} MB opened, "
                         f"{r['after_query_rss_mb']:.1f} MB after a query (codes {r['codes_mb']:.0f} MB)")
            continue
        rec = f"{r['recall_at_1']:.3f}" if "recall_at_1" in r else ""
        lines.append(f"{r['backend']:16s} {r['map_size']:>9d} {r['threads']:>7d} {r['median_ms']:>10.3f} "
                     f"{r['p90_ms']:>9.3f} {rec:>8s}")
    return "\n".join(lines)


def records_json(records: list[dict]) -> str:
    """Return the records as JSON text."""
    return json.dumps({"map_search": records}, indent=2)
