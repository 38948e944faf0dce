"""``hbvpr benchmark --map-search N[,N] [--map-backends exact,twostage,...]``: map search at scale, per backend.

For each size N a map is made of real descriptors (the reference traversal of ``nordland_64x32``, or
``nordland_sample`` when it is missing, described with the model) padded with uniformly random codes to N
places; queries are real descriptors of the other traversal. Per backend (``maps.backends``) the map's
backend is built (``build_s`` wall seconds, ``build_cpu_s`` process CPU seconds, on the largest thread
count) and, per thread count, timed
with one query at a time (``batch`` 1, k = 1, ``repeats`` queries: median and p90 ms) and with 64 queries
in one call (``batch`` 64: ms per query = call time / 64, median over max(5, repeats / 5) calls); ``median_ms`` is wall
time, ``median_cpu_ms`` the process's CPU time (all threads; on a shared machine the steadier figure at
one thread). Records are named
``map-<backend>`` with ``map_size``, ``threads``, ``batch``, ``build_s``, ``recall_at_1`` (the fraction of
queries whose top-1 has the exact top-1's Hamming distance: ties count as found), ``memory_mb`` (what
the backend holds beyond the map's own codes, its ``stats()``), ``rss_mb`` (the process's resident
memory after building) with its parts ``rss_anon_mb`` (the process's own memory) and ``rss_file_mb``
(pages of memory-mapped files), and ``on_disk``: maps of more than ``DISK_MAP_PLACES`` places are
written to a temporary ``.hbmap`` (``disk_map``: generated through a memory-mapped scratch file) and
searched from it memory-mapped, as a map opened with ``Map.open`` is (10,000,000 places: 11.5 GB of
codes on disk, twice that free space needed while it is written; only the page cache holds them).
``map-twostage`` also carries ``rerank_curve`` and ``candidates_curve``:
recall@1 and median ms at batch 1 for several re-rank depths R (at the default C) and head-scan depths C
(at the default R). Without ``--map-backends`` the default list is run, leaving out
builds estimated (``BUILD_S_PER_PLACE``) to take over ``MAX_DEFAULT_BUILD_S`` (logged as skipped).
``opened_rss_mb`` (largest size only): the resident memory of a fresh process after ``Map.open`` of the
saved map (an on-disk map's own file) and one exact query, against ``codes_mb`` = N x 1,152 bytes (memory-mapped codes).
``loop-step`` (sizes up to 100,000): ``LoopCloser.step`` on a decoded 640x480 frame at 1 thread
(describe + search + decision), ``--sequence`` 1 and 20.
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


BENCHMARK_IDENTITY = {"model": "benchmark", "weights_sha256": None, "preprocess": None, "descriptor": None,
                      "name": "benchmark"}
DISK_MAP_PLACES = 2_000_000  # larger maps are written to a temporary .hbmap and searched memory-mapped


def padded_map(real: np.ndarray, size: int, seed: int = 0):
    """Return a Map of ``size`` places: ``real`` codes first, then uniformly random codes."""
    from ..maps.map import Map

    m = Map(dict(BENCHMARK_IDENTITY), real.shape[1] * 8)
    _set_codes(m, padded_codes(real, size, seed))
    return m


def disk_map(real: np.ndarray, size: int, folder: Path, seed: int = 0):
    """Return ``padded_map(real, size, seed)`` written to ``folder/padded.hbmap`` and opened (codes memory-mapped).

    The codes are generated into a memory-mapped scratch file (deleted after the save), so neither step
    holds them in the process's own memory: at 10,000,000 places (11.5 GB) only the page cache does.
    """
    import shutil

    from ..maps.map import Map

    need = 2 * size * real.shape[1] + (64 << 20)  # the scratch codes and the map file, side by side
    free = shutil.disk_usage(folder).free
    if free < need:  # a memory map that runs out of disk would kill the process (SIGBUS), not raise
        raise HbvprError(f"--map-search {size}: the map is written to {folder} and needs {need / 2**30:.1f} GiB "
                         f"free there, {free / 2**30:.1f} GiB are (set TMPDIR to a larger disk)")
    scratch = folder / "codes.raw"
    codes = np.memmap(scratch, np.uint8, "w+", shape=(size, real.shape[1]))
    padded_codes(real, size, seed, out=codes)
    codes.flush()
    m = Map(dict(BENCHMARK_IDENTITY), real.shape[1] * 8)
    _set_codes(m, codes)
    m.save(folder / "padded.hbmap")
    del m, codes
    scratch.unlink()
    return Map.open(folder / "padded.hbmap")


def padded_codes(real: np.ndarray, size: int, seed: int = 0, out: np.ndarray | None = None) -> np.ndarray:
    """Return uint8 [size, W]: ``real`` codes first, then uniformly random codes (seeded), in ``out`` if given."""
    rng = np.random.default_rng(seed)
    codes = np.empty((size, real.shape[1]), np.uint8) if out is None else out
    n_real = min(size, len(real))
    codes[:n_real] = real[:n_real]
    for a in range(n_real, size, 1 << 16):
        b = min(size, a + (1 << 16))
        codes[a:b] = rng.integers(0, 256, (b - a, real.shape[1]), dtype=np.uint8)
    return codes


def _set_codes(m, codes: np.ndarray) -> None:
    """Give an empty map ``codes`` as one segment without metadata (no copy)."""
    from ..maps.segments import Segment

    m.places.append_segment(Segment(0, codes, meta_loader=dict))


def _rss_mb(field: str = "VmRSS") -> float:
    """Return a field of /proc/self/status in MiB: VmRSS (resident), RssAnon (own memory), RssFile (mapped files)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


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
    from ..maps.loop_settings import EXCLUDE_RECENT
    from ..maps.map import Map
    from ..vpr.images import list_images, read_rgb

    sample = next((data_dir() / n / "winter" for n in ("nordland_sample", "nordland_64x32")
                   if (data_dir() / n / "winter").is_dir()), None)
    if sample is None:
        return []
    frame = cv2.resize(read_rgb(list_images(sample)[0]), (640, 480), interpolation=cv2.INTER_LINEAR)
    m = Map.create(model, threads=1)
    _set_codes(m, padded_codes(ref, size))
    out = []
    for sequence in (1, 20):
        closer = LoopCloser(m, threshold=0.9, exclude_recent=EXCLUDE_RECENT, sequence=sequence, add=False)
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
        "from hbvpr.maps.map import Map\nfrom hbvpr.vpr import hamming\n"
        "q = np.frombuffer(bytes.fromhex(sys.argv[2]), np.uint8)[None, :]\n"
        "hamming.topk(q, q, 1)\nbefore = rss()\nm = Map.open(sys.argv[1], verify=eval(sys.argv[3]))\nopened = rss()\n"
        "m.search_bits(q, 1, backend='exact')\nprint(before, opened, rss())\n")
    out = subprocess.run([sys.executable, "-c", code, str(path), query.tobytes().hex(), repr(verify)],
                         capture_output=True,
                         text=True, timeout=600, env=dict(os.environ))
    if out.returncode != 0:
        raise HbvprError(f"map-search memory probe failed: {out.stderr.strip()[-500:]}")
    before, opened, after = (float(v) for v in out.stdout.split())
    return {"rss_before_mb": before, "opened_rss_mb": opened, "after_query_rss_mb": after}


DEFAULT_BACKENDS = ("exact", "twostage", "faiss-ivf", "faiss-hnsw")
BUILD_S_PER_PLACE = {"faiss-hnsw": 1.1e-3, "faiss-ivf": 1e-4, "twostage": 5e-6, "exact": 0.0}  # 1 thread, here
MAX_DEFAULT_BUILD_S = 600.0
BATCH = 64
BATCH_CALLS_MIN = 5  # timed calls of BATCH queries: max(5, repeats / 5) (a median of 3 calls was one busy moment)
RERANK_CURVE = (16, 64, 256, 1024, 4096)  # twostage R at the default C
CANDIDATES_CURVE = (2048, 4096, 8192, 16384, 32768)  # twostage C at the default R


def default_backends(size: int, log=None) -> list[str]:
    """Return ``DEFAULT_BACKENDS`` less those whose build is estimated over ``MAX_DEFAULT_BUILD_S`` at ``size``."""
    keep = []
    for kind in DEFAULT_BACKENDS:
        estimate = BUILD_S_PER_PLACE.get(kind, 0.0) * size
        if estimate > MAX_DEFAULT_BUILD_S:
            if log:
                log(f"map-{kind} N={size}: skipped, its build would take about {estimate / 60:.0f} minutes "
                    f"(name it in --map-backends to run it)")
            continue
        keep.append(kind)
    return keep


def _time_single(m, kind: str, qry: np.ndarray, repeats: int, params=None) -> tuple[list[float], list[float]]:
    """Return (wall ms, process CPU ms) of ``repeats`` one-query searches."""
    m.search(qry[:1], 1, backend=kind, params=params)  # warm-up (compile, page in)
    times, cpu = [], []
    for r in range(repeats):
        q = qry[r % len(qry) : r % len(qry) + 1]
        t0, c0 = time.perf_counter(), time.process_time()
        m.search(q, 1, backend=kind, params=params)
        times.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
    return times, cpu


def _time_batch(m, kind: str, qry: np.ndarray, repeats: int) -> tuple[list[float], list[float]]:
    """Return (wall ms, process CPU ms) per query of searches of ``BATCH`` queries in one call."""
    batch = np.ascontiguousarray(np.resize(qry, (BATCH, qry.shape[1])))
    m.search(batch[:4], 1, backend=kind)
    times, cpu = [], []
    for _ in range(max(BATCH_CALLS_MIN, repeats // 5)):
        t0, c0 = time.perf_counter(), time.process_time()
        m.search(batch, 1, backend=kind)
        times.append((time.perf_counter() - t0) * 1e3 / BATCH)
        cpu.append((time.process_time() - c0) * 1e3 / BATCH)
    return times, cpu


def _recall(m, kind: str, qry: np.ndarray, exact_dist: np.ndarray, params=None) -> float:
    _, dist = m.search(qry, 1, backend=kind, params=params)
    return float(np.mean(dist[:, 0] == exact_dist[:, 0]))


def backend_records(m, kind: str, qry: np.ndarray, exact_dist: np.ndarray, threads, repeats: int,
                    log=None, **common) -> list[dict]:
    """Return the ``map-<kind>`` records of one map: build, batch 1 and 64 per thread count, recall, memory."""
    from ..maps.search import numba_threads

    size = len(m)
    m.threads = max(threads)
    t0, c0 = time.perf_counter(), time.process_time()
    with numba_threads(m.threads):
        backend = m.search_backend(kind)
    build_s, build_cpu_s = time.perf_counter() - t0, time.process_time() - c0
    recall = _recall(m, kind, qry, exact_dist)
    extra = {"build_s": build_s, "build_cpu_s": build_cpu_s, "recall_at_1": recall,
             "memory_mb": backend.stats()["memory_bytes"] / 2**20, "rss_mb": _rss_mb(),
             "rss_anon_mb": _rss_mb("RssAnon"), "rss_file_mb": _rss_mb("RssFile"),
             "params": backend.stats().get("params", {}), **common}
    out = []
    for t in threads:
        m.threads = int(t)
        for batch, (times, cpu) in ((1, _time_single(m, kind, qry, repeats)),
                                    (BATCH, _time_batch(m, kind, qry, repeats))):
            out.append(_record(f"map-{kind}", size, t, times, batch=batch, median_cpu_ms=float(np.median(cpu)),
                               **extra))
            if log:
                log(f"map-{kind} N={size:>8} threads={t} batch={batch}: {out[-1]['median_ms']:.3f} ms/query "
                    f"(CPU {out[-1]['median_cpu_ms']:.3f} ms), recall@1 {recall:.3f}, build {build_s:.1f} s")
    if kind == "twostage":
        m.threads = int(threads[0])
        curves = {"rerank_curve": [_curve_point(m, qry, exact_dist, repeats, rerank=r) for r in RERANK_CURVE],
                  "candidates_curve": [_curve_point(m, qry, exact_dist, repeats, candidates=c)
                                       for c in CANDIDATES_CURVE]}
        for rec in out:
            rec.update(curves)
        if log:
            for name, curve in curves.items():
                key = name.split("_")[0]
                log(f"map-twostage {key} curve: " + ", ".join(
                    f"{key[0].upper()}={c[key]} recall {c['recall_at_1']:.3f} {c['median_ms']:.2f} ms" for c in curve))
    return out


def _curve_point(m, qry, exact_dist, repeats: int, **depth) -> dict:
    """Return {depth name: value, "recall_at_1", "median_ms", "median_cpu_ms"} at batch 1 for one twostage depth."""
    from ..maps.backends import SearchParams

    params = SearchParams(**depth)
    times, cpu = _time_single(m, "twostage", qry, repeats, params)
    return {**depth, "recall_at_1": _recall(m, "twostage", qry, exact_dist, params),
            "median_ms": float(np.median(times)), "median_cpu_ms": float(np.median(cpu))}


def run_map_search(sizes, model: str = "HB12-FN", threads=(1, 2), repeats: int = 30, backends=None,
                   memory: bool = True, log=None, dataset: str | None = None) -> list[dict]:
    """Return the benchmark records (module docstring) for maps of the given sizes.

    ``backends``: the backend kinds to run (None: ``default_backends`` of each size).
    """
    ref, qry, dataset = real_codes(model, log, dataset)
    threads = sorted({int(t) for t in threads})
    records = []
    for size in sorted(int(s) for s in sizes):
        with tempfile.TemporaryDirectory(prefix="hbvpr-mapsearch-") as tmp:
            on_disk = size > DISK_MAP_PLACES
            if on_disk and log:
                log(f"map N={size}: writing it to a temporary map file in {tmp} (searched memory-mapped)")
            t0 = time.perf_counter()
            m = disk_map(ref, size, Path(tmp)) if on_disk else padded_map(ref, size)
            common = {"dataset": dataset, "n_real": min(size, len(ref)), "on_disk": on_disk}
            if on_disk and log:
                log(f"map N={size}: written and opened in {time.perf_counter() - t0:.0f} s")
            _, exact_dist = m.search(qry, 1, backend="exact")
            kinds = list(backends) if backends else default_backends(size, log)
            for kind in (["exact"] + [k for k in kinds if k != "exact"]) if "exact" in kinds else kinds:
                records.extend(backend_records(m, kind, qry, exact_dist, threads, repeats, log, **common))
                m.forget_backends()  # free the backend before the next one is built
            if size <= LOOP_STEP_MAX_PLACES:
                records.extend(loop_step_records(model, ref, size, repeats, log))
            if memory and size == max(int(s) for s in sizes):
                records.append(_open_record(m, qry, log, m.path if on_disk else None))
            del m
    return records


def _open_record(m, qry, log=None, path: Path | None = None) -> dict:
    """Return the ``map-open`` record: a fresh process opens the map saved at ``path`` (None: saved here first)."""
    size = len(m)
    with tempfile.TemporaryDirectory(prefix="hbvpr-mapsearch-") as tmp:
        if path is None:
            path = Path(tmp) / "big.hbmap"
            m.save(path)
        mem = opened_rss_mb(path, qry[0])
    rec = {"backend": "map-open", "map_size": size, "threads": 1, "codes_mb": size * m.code_bytes / 2**20, **mem}
    if log:
        log(f"map-open N={size}: RSS {mem['opened_rss_mb']:.1f} MB after open, "
            f"{mem['after_query_rss_mb']:.1f} MB after a query (codes {rec['codes_mb']:.0f} MB)")
    return rec


def format_records(records: list[dict]) -> str:
    """Return a plain-text table of the records."""
    lines = [f"{'backend':16s} {'map_size':>9s} {'threads':>7s} {'batch':>5s} {'median_ms':>10s} {'p90_ms':>9s} "
             f"{'cpu_ms':>8s} {'recall@1':>8s} {'build_s':>8s} {'memory_mb':>9s}"]
    for r in records:
        if r["backend"] == "loop-step":
            lines.append(f"{'loop-step L=' + str(r['sequence']):16s} {r['map_size']:>9d} {r['threads']:>7d} "
                         f"{1:>5d} {r['median_ms']:>10.3f} {r['p90_ms']:>9.3f}")
            continue
        if r["backend"] == "map-open":
            lines.append(f"{'map-open':16s} {r['map_size']:>9d} {'':>7s} RSS {r['opened_rss_mb']:.1f} MB opened, "
                         f"{r['after_query_rss_mb']:.1f} MB after a query (codes {r['codes_mb']:.0f} MB)")
            continue
        lines.append(f"{r['backend']:16s} {r['map_size']:>9d} {r['threads']:>7d} {r['batch']:>5d} "
                     f"{r['median_ms']:>10.3f} {r['p90_ms']:>9.3f} {r['median_cpu_ms']:>8.3f} {r['recall_at_1']:>8.3f} "
                     f"{r['build_s']:>8.1f} "
                     f"{r['memory_mb']:>9.1f}")
        first = r["batch"] == 1 and r["threads"] == min(x["threads"] for x in records if x["backend"] == r["backend"])
        for key, curve in (("rerank", r.get("rerank_curve", [])), ("candidates", r.get("candidates_curve", []))):
            for c in curve if first else []:
                lines.append(f"{'  ' + key[0].upper() + '=' + str(c[key]):16s} {'':>9s} {'':>7s} {1:>5d} "
                             f"{c['median_ms']:>10.3f} {'':>9s} {c['median_cpu_ms']:>8.3f} {c['recall_at_1']:>8.3f}")
    return "\n".join(lines)


def records_json(records: list[dict]) -> str:
    """Return the records as JSON text."""
    return json.dumps({"map_search": records}, indent=2)
