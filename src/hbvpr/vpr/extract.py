"""Descriptor extraction: threaded decode + ``prepare``, batched ``describe``, cache, T_i timing.

Two schedules, same results:

- **replicas** (describers declaring the ``replicas`` hook, e.g. the engine BNNs): ``threads`` workers (the calling
  thread and ``threads - 1`` others), each with its own single-threaded replica and its own preallocated
  [batch_size, ...] input buffer, take the next batch, decode it, prepare it into the buffer
  (``prepare_into`` when the describer declares it) and describe it. No worker waits on another (no
  fork/join per layer, no oversubscription), which on a small machine shared with other processes is
  faster than one multi-threaded describe fed by decode threads.
- **pipeline** (any other describer): images are decoded (OpenCV releases the GIL) and passed through
  ``describer.prepare`` in a thread pool, at most ``LOOKAHEAD_BATCHES`` batches ahead of the batched
  ``describer.describe`` calls in the calling thread.

Either way memory stays O(threads * batch_size * prepared image size) besides the [N, D] output.

``describe_ms`` (the paper's T_i) = median wall time of ``describer.describe`` on *one* prepared image
(batch 1), decoding and resizing excluded, over up to ``TIMING_SAMPLES`` images spread evenly over the
list, after one untimed warm-up call. It is measured on every run, also when the descriptors come from
the cache, so a cached run still reports the describer's speed on this machine.
"""

from __future__ import annotations

import contextlib
import gc
import statistics
import sys
import threading
import time
import warnings
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import HbvprError
from ..util import usable_cpus
from .cache import CacheEntry, DescriptorCache
from .config import EvaluateConfig, check_run_settings
from .describers import base
from .images import BadImageError, opencv_single_threaded, read_rgb

LOOKAHEAD_BATCHES = 2
TIMING_SAMPLES = 10  # batch-1 calls timed per run (plus one untimed warm-up); T_i = their median


@dataclass
class Extraction:
    """Descriptors of the readable images of a list, in list order.

    ``descriptors`` [n_kept, D]; ``keep`` bool [n_files]; ``bad_files`` the skipped paths;
    ``extract_s`` wall seconds (decode + describe, or cache load); ``cache_hit``.
    """

    descriptors: np.ndarray
    keep: np.ndarray
    bad_files: list[str] = field(default_factory=list)
    extract_s: float = 0.0
    cache_hit: bool = False


def default_threads() -> int:
    """Return the default decode thread count (the CPUs this process may use)."""
    return usable_cpus()


@contextlib.contextmanager
def _gc_paused():
    """Pause Python's cyclic garbage collector (as ``timeit`` does) while images are described.

    Each image allocates a few hundred small objects (kernel-call argument tuples) and every ~700 of
    them trigger a collection that walks the interpreter's (numba-sized) heap: ~4% of extraction time in
    a profile. Reference counting still frees everything that is not in a cycle.
    """
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


def _prepare(describer, path: Path):
    return describer.prepare(read_rgb(path))


def _check_output(describer, out, n: int) -> np.ndarray:
    out = np.asarray(out)
    if out.ndim != 2 or out.shape[0] != n:
        raise HbvprError(f"describer {describer.name} returned shape {out.shape} for a batch of {n}; expected [{n}, D]")
    return out


def _progress(total: int, label: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=label, unit="img", file=sys.stderr, delay=1.0, leave=False,
                disable=not (enabled and sys.stderr.isatty()))


def _extract_files(describer, files: list[Path], *, batch_size: int, threads: int, skip_bad_images: bool,
                   progress: bool, label: str) -> tuple[np.ndarray, np.ndarray, list[str]]:
    n = len(files)
    keep = np.ones(n, dtype=bool)
    bad: list[str] = []
    out: np.ndarray | None = None  # preallocated [n, D] once D is known (no concatenation copy)
    filled = 0
    starts = list(range(0, n, batch_size))
    with ThreadPoolExecutor(max_workers=threads) as pool, _progress(n, label, progress) as bar:
        pending: deque = deque()

        def submit(i: int) -> None:
            a = starts[i]
            pending.append((a, [pool.submit(_prepare, describer, p) for p in files[a : a + batch_size]]))

        for i in range(min(LOOKAHEAD_BATCHES, len(starts))):
            submit(i)
        next_batch = len(pending)
        try:
            while pending:
                a, futures = pending.popleft()
                if next_batch < len(starts):
                    submit(next_batch)
                    next_batch += 1
                items = []
                for j, fut in enumerate(futures):
                    try:
                        items.append(fut.result())
                    except BadImageError as exc:
                        if not skip_bad_images:
                            raise
                        keep[a + j] = False
                        bad.append(str(exc.path))
                        warnings.warn(f"hbvpr: skipping unreadable image {exc.path}", stacklevel=2)
                if items:
                    desc = _check_output(describer, describer.describe(np.stack(items)), len(items))
                    if out is None:
                        out = np.empty((n, desc.shape[1]), dtype=desc.dtype)
                    elif desc.shape[1] != out.shape[1]:
                        raise HbvprError(f"describer {describer.name} changed its descriptor size "
                                         f"from {out.shape[1]} to {desc.shape[1]}")
                    out[filled : filled + len(desc)] = desc
                    filled += len(desc)
                bar.update(len(futures))
        except BaseException:
            for _, futures in pending:
                for fut in futures:
                    fut.cancel()
            raise
    if out is None:
        raise HbvprError(f"no readable images in {label or 'the image list'} ({len(bad)} skipped)")
    return (out if filled == n else out[:filled].copy()), keep, bad


def _replica_workers(describer, threads: int) -> list | None:
    workers = base.replicas(describer, threads) if threads >= 2 else None
    return workers if workers is not None and len(workers) > 1 else None


def _extract_replicas(workers: list, files: list[Path], *, batch_size: int, skip_bad_images: bool,
                      progress: bool, label: str) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Run the "replicas" schedule (module docstring); return (descriptors, keep, bad files)."""
    n = len(files)
    keep = np.ones(n, dtype=bool)
    starts = list(range(0, n, batch_size))
    lock = threading.Lock()
    state: dict = {"next": 0, "out": None, "error": None, "bad": []}

    def take() -> int | None:
        with lock:
            if state["error"] is not None or state["next"] >= len(starts):
                return None
            state["next"] += 1
            return starts[state["next"] - 1]

    def store(rows: list[int], desc: np.ndarray, describer) -> None:
        with lock:
            out = state["out"]
            if out is None:
                out = state["out"] = np.empty((n, desc.shape[1]), dtype=desc.dtype)
            elif desc.shape[1] != out.shape[1]:
                raise HbvprError(f"describer {describer.name} changed its descriptor size "
                                 f"from {out.shape[1]} to {desc.shape[1]}")
            out[rows] = desc

    def work(describer, bar) -> None:
        buf = None
        try:
            while (a := take()) is not None:
                rows = []
                for i in range(a, min(a + batch_size, n)):
                    try:
                        image = read_rgb(files[i])
                    except BadImageError as exc:
                        if not skip_bad_images:
                            raise
                        with lock:
                            keep[i] = False
                            state["bad"].append((i, str(exc.path)))
                        continue
                    if buf is None:
                        first = np.asarray(describer.prepare(image))
                        buf = np.empty((batch_size, *first.shape), dtype=first.dtype)
                        buf[0] = first
                    else:
                        base.prepare_into(describer, image, buf[len(rows)])
                    rows.append(i)
                if rows:
                    desc = _check_output(describer, describer.describe(buf[: len(rows)]), len(rows))
                    store(rows, desc, describer)
                with lock:
                    bar.update(min(a + batch_size, n) - a)
        except BaseException as exc:  # noqa: BLE001 - handed to the calling thread, re-raised there
            with lock:
                if state["error"] is None:
                    state["error"] = exc

    with _progress(n, label, progress) as bar:
        others = [threading.Thread(target=work, args=(w, bar), name=f"hbvpr-extract-{k}", daemon=True)
                  for k, w in enumerate(workers[1:], 1)]
        for t in others:
            t.start()
        try:
            work(workers[0], bar)
            for t in others:
                t.join()
        except BaseException as exc:  # e.g. Ctrl-C while joining: stop the workers after their batch
            with lock:
                state["error"] = state["error"] or exc
            raise
    if state["error"] is not None:
        raise state["error"]
    bad = [path for _, path in sorted(state["bad"])]
    for path in bad:
        warnings.warn(f"hbvpr: skipping unreadable image {path}", stacklevel=3)
    out = state["out"]
    if out is None:
        raise HbvprError(f"no readable images in {label or 'the image list'} ({len(bad)} skipped)")
    return (out if not bad else out[keep]), keep, bad


def extract(describer, files: list[Path], *, batch_size: int = EvaluateConfig.batch_size, threads: int | None = None,
            skip_bad_images: bool = False, cache: DescriptorCache | None = None, progress: bool = True,
            label: str = "", store_in_background: bool = False, key: str | None = None) -> Extraction:
    """Return the descriptors [n_kept, D] of ``files`` (cache first; computed and stored on a miss).

    ``store_in_background``: write a new cache entry in a thread (``cache.flush()`` waits for it);
    ``key``: ``cache.key(describer.cache_key(), files)`` if the caller has just computed it.

    Unreadable images raise :class:`~hbvpr.vpr.images.BadImageError` naming the file, or are skipped
    (``keep[i] = False``) with ``skip_bad_images``.
    """
    base.check_describer(describer)
    check_run_settings(batch_size, threads)
    threads = default_threads() if threads is None else int(threads)
    files = [Path(f) for f in files]
    t0 = time.perf_counter()
    if cache is not None:
        key = cache.key(describer.cache_key(), files) if key is None else key
        entry = cache.load(key)
        if entry is not None and len(entry.keep) == len(files):
            if entry.bad_files and not skip_bad_images:
                raise BadImageError(entry.bad_files[0], "not a decodable image (recorded in the descriptor cache)")
            return Extraction(entry.descriptors, entry.keep, entry.bad_files, time.perf_counter() - t0, True)
    workers = _replica_workers(describer, threads)
    with opencv_single_threaded(), _gc_paused():
        if workers is not None:
            desc, keep, bad = _extract_replicas(workers, files, batch_size=batch_size,
                                                skip_bad_images=skip_bad_images, progress=progress, label=label)
        else:
            desc, keep, bad = _extract_files(describer, files, batch_size=batch_size, threads=threads,
                                             skip_bad_images=skip_bad_images, progress=progress, label=label)
    if cache is not None and store_in_background:
        cache.store_in_background(key, CacheEntry(desc, keep, bad))
    elif cache is not None:
        try:
            cache.store(key, CacheEntry(desc, keep, bad))
        except OSError as exc:
            warnings.warn(f"hbvpr: could not write the descriptor cache under {cache.root}: {exc}", stacklevel=2)
    return Extraction(desc, keep, bad, time.perf_counter() - t0, False)


def measure_describe_ms(describer, files: list[Path], samples: int = TIMING_SAMPLES) -> float:
    """Return the median ms of ``describer.describe`` on one prepared image (batch 1), decode excluded.

    Uses up to ``samples`` readable images spread evenly over ``files``; one untimed warm-up call first.
    """
    files = [Path(f) for f in files]
    idx = np.unique(np.linspace(0, len(files) - 1, num=min(samples, len(files))).round().astype(int))
    prepared = []
    for i in idx:
        try:
            prepared.append(_prepare(describer, files[i]))
        except BadImageError:
            continue
    if not prepared:
        raise HbvprError("no readable image to time the describer on")
    describer.describe(prepared[0][None])
    times_ms = []
    for x in prepared:
        batch = x[None]
        t = time.perf_counter()
        describer.describe(batch)
        times_ms.append((time.perf_counter() - t) * 1e3)
    return float(statistics.median(times_ms))
