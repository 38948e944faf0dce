"""Mutant campaign: every bit flip or truncation of a map with several appends is an HbvprError, or the map
answers exactly as the intact one; never a different answer, a silent rollback, or places lost by the
next append; and ``repair`` rolls back to exactly the newest generation whose bytes are untouched.

The map (random codes, no model): generation 1 = 40 places, 2 = +5, 3 = +4, 4 = a threshold only (no
new segment), 5 = +3: 52 places. The oracle for repair is independent of the reader: the byte ranges each
generation consists of (its manifest and trailer, every blob it lists), read once from the intact file.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from maps_helpers import synthetic_map

from hbvpr.errors import HbvprError
from hbvpr.maps import repair, store
from hbvpr.maps.map import Map

GENERATIONS = [("add", 40), ("add", 5), ("add", 4), ("threshold", 0.125), ("add", 3)]
N_QUERIES = 16


def _build(path):
    """Write the 5-generation map; return the place count and threshold of each generation (1-based)."""
    rng = np.random.default_rng(11)
    synthetic_map(GENERATIONS[0][1], seed=1).save(path)
    places, thresholds = [GENERATIONS[0][1]], [None]
    for g, (kind, value) in enumerate(GENERATIONS[1:], start=2):
        m = Map.open(path)
        if kind == "add":
            m.add_codes(rng.integers(0, 256, (value, m.code_bytes), dtype=np.uint8),
                        meta=[{"path": f"gen{g}_{i}.png", "x": float(g * 100 + i)} for i in range(value)])
        else:
            m.set_threshold(value, {"note": f"generation {g}"})
        m.append_to()
        places.append(len(m))
        thresholds.append(m.threshold)
    return places, thresholds


def _queries(m: Map) -> np.ndarray:
    """Return uint8 [N_QUERIES, W]: noisy copies of places from every segment, and random codes."""
    rng = np.random.default_rng(5)
    ids = np.array([0, 7, 39, 40, 44, 45, 48, 49, 50, 51, 20, 46])
    q = m.codes(ids)
    q ^= (rng.random(q.shape) < 0.02).astype(np.uint8) << rng.integers(0, 8, q.shape).astype(np.uint8)
    return np.concatenate([q, rng.integers(0, 256, (N_QUERIES - len(ids), m.code_bytes), dtype=np.uint8)])


def _answer(path, queries, stop=None) -> tuple:
    """Return what the commands show: places, threshold, top-1 ids, scores and metadata of each query."""
    m = Map.open(path)
    stop = len(m) if stop is None else stop
    scores, ids = m.search_bits(queries, k=1, stop=stop)
    metas = [json.dumps(m.meta(int(i)), sort_keys=True) for i in ids[:, 0]]
    return stop, m.threshold, ids[:, 0].tolist(), scores[:, 0].tolist(), metas


def _ranges(path) -> dict:
    """Return {generation: (data ranges, trailer range)}: data = its manifest and every blob it lists."""
    out = {}
    with open(path, "rb") as fh:
        head = store.read_head(fh, path)
        ref = head.commit.ref
        while ref is not None:
            manifest, problem = store.read_manifest(fh, ref, head.size)
            assert problem is None
            spans = [(ref.offset, ref.offset + ref.length)]
            spans += [(b.offset, b.offset + b.length) for _, _, b in store.manifest_blobs(manifest)]
            end = store.append_end(ref)
            out[ref.generation] = spans, (end - store.SLOT_SIZE, end)
            ref = store.ManifestRef.from_json(manifest["previous"]) if manifest["previous"] else None
    return out


def _expected_generation(ranges: dict, flip: int | None, cut: int | None) -> int | None:
    """Return the generation repair must restore: the newest whose data the mutation left untouched.

    After a cut, a generation older than the two the head names (4 and 5) is found by its trailer only,
    so its trailer must survive too. A single flip leaves every generation findable (head, links, trailers).
    """
    if (cut is not None and cut < store.HEAD_BYTES) or (flip is not None and 8 <= flip < 12):
        return None  # the head is gone, or the format version differs (maybe a newer format): hands off
    for g in sorted(ranges, reverse=True):
        data, trailer = ranges[g]
        if flip is not None and any(a <= flip < b for a, b in data):
            continue
        if cut is not None and (any(b > cut for _, b in data) or (g < 4 and trailer[1] > cut)):
            continue
        return g
    return None


def _mutants(data: bytes, ranges: dict) -> list[tuple[str, int | None, int | None]]:
    """Return (label, flip offset, cut length): flips in head, slots, commit record, manifests, blobs, gaps; cuts."""
    flips = [("header", o) for o in range(0, 64, 3)]
    flips += [(f"slot {'AB'[i]}", o + d) for i, o in enumerate(store.SLOT_OFFSETS) for d in range(0, 128, 5)]
    flips += [("commit record", store.COMMIT_OFFSET + d) for d in range(0, 128, 6)]
    flips += [("head gap", o) for o in (448, 1000, 4000)]
    for g, (spans, trailer) in ranges.items():
        (m0, m1), blobs = spans[0], spans[1:]
        flips += [(f"manifest g{g}", m0 + (m1 - m0) * k // 8) for k in range(8)]
        flips += [(f"trailer g{g}", trailer[0] + d) for d in (0, 9, 40, 70)]
        for a, b in blobs:
            flips += [(f"blob g{g}", a + (b - a) * k // 4) for k in range(4)]
            flips += [(f"padding g{g}", b)] if b % store.ALIGN else []
    flips = sorted({o: (label, o) for label, o in flips if o < len(data)}.values(), key=lambda t: t[1])
    edges = {e for spans, trailer in ranges.values() for a, b in [*spans, trailer] for e in (a, a + 1, b - 1, b)}
    cuts = sorted({*range(0, len(data), len(data) // 48), *edges})
    return [(label, o, None) for label, o in flips] + [("truncation", None, c) for c in cuts if c < len(data)]


def _mutate(data: bytes, flip, cut, k: int) -> bytes:
    if cut is not None:
        return data[:cut]
    b = bytearray(data)
    b[flip] ^= 1 << (k % 8)
    return bytes(b)


def _append_two(path, codes) -> int:
    m = Map.open(path)
    m.add_codes(codes, meta=[{"path": "after_0.png"}, {"path": "after_1.png"}])
    m.append_to()
    return len(m)


def test_mutant_campaign(tmp_path, capsys):
    intact_path = tmp_path / "intact.hbmap"
    places, thresholds = _build(intact_path)
    data, ranges = intact_path.read_bytes(), _ranges(intact_path)
    assert sorted(ranges) == [1, 2, 3, 4, 5] and places == [40, 45, 49, 49, 52]
    intact = Map.open(intact_path)
    queries = _queries(intact)
    expected = {g: _answer(intact_path, queries, stop=places[g - 1]) for g in ranges}
    for g in ranges:  # generation g as the commands would show it
        expected[g] = (expected[g][0], thresholds[g - 1], *expected[g][2:])
    extra = np.random.default_rng(99).integers(0, 256, (2, intact.code_bytes), dtype=np.uint8)
    counts = dict.fromkeys(["mutants", "detected", "identical", "silent", "lost", "verify_missed",
                            "repaired", "repair_refused", "repair_wrong"], 0)
    mutant = tmp_path / "m.hbmap"
    for k, (label, flip, cut) in enumerate(_mutants(data, ranges)):
        bad = _mutate(data, flip, cut, k)
        counts["mutants"] += 1
        mutant.write_bytes(bad)
        errors = []
        try:
            got = _answer(mutant, queries)
        except HbvprError as exc:
            errors.append(str(exc))
            got = None
        if got is not None and got != expected[5]:
            counts["silent"] += 1
            print("SILENT", label, flip, cut, got[0])
        try:
            repair.verify_map(mutant)
            if got is None:
                counts["verify_missed"] += 1
        except HbvprError as exc:
            errors.append(str(exc))
        assert all("\n" not in e and str(mutant) in e for e in errors), errors
        counts["detected" if errors else "identical"] += 1
        try:
            after = _append_two(mutant, extra)
            kept = Map.open(mutant, verify=True)
            if after != 54 or not np.array_equal(kept.codes(np.arange(52)), intact.codes(np.arange(52))) \
                    or kept.meta(51) != intact.meta(51) or kept.threshold != 0.125:
                counts["lost"] += 1
                print("LOST", label, flip, cut, after)
        except HbvprError:
            assert mutant.read_bytes() == bad, (label, flip, cut)  # refused: not a byte written
        if not errors:
            continue
        mutant.write_bytes(bad)
        want = _expected_generation(ranges, flip, cut)
        try:
            done = repair.repair(mutant)
        except HbvprError:
            counts["repair_refused"] += 1
            if want is not None:
                counts["repair_wrong"] += 1
                print("REFUSED", label, flip, cut, want)
            continue
        counts["repaired"] += 1
        ok = done["generation"] == want and _answer(mutant, queries) == expected[want]
        ok = ok and repair.verify_map(mutant)["generation"] == want
        ok = ok and (not done["changed"] or (tmp_path / done["backup"]).read_bytes() == bad)
        if not ok:
            counts["repair_wrong"] += 1
            print("REPAIR", label, flip, cut, want, done)
        if done["changed"]:
            (tmp_path / done["backup"]).unlink()
    with capsys.disabled():
        print(f"\nmap mutants: {counts}")
    assert counts["mutants"] >= 200
    assert counts["silent"] == 0 and counts["lost"] == 0 and counts["verify_missed"] == 0
    assert counts["repair_wrong"] == 0
    assert counts["detected"] >= 150 and counts["identical"] >= 10  # both kinds occur: the campaign bites
