"""Mutant campaign: every bit flip or truncation of a map with several appends is an HbvprError, or the map
answers exactly as the intact one; never a different answer, a silent rollback, or places lost by the
next append; and ``repair`` rolls back to exactly the newest generation whose bytes are untouched.

The map (random codes, no model): generation 1 = 40 places, 2 = +5, 3 = +4, 4 = a threshold only (no
new segment), 5 = +3: 52 places; once with metadata only, once with float descriptors and a faiss index
too (searched through the index, as ``map query`` does). The oracle for repair is independent of the
reader: the byte ranges each generation consists of (its manifest and trailer, every blob it lists),
read once from the intact file.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from maps_helpers import synthetic_map

from hbvpr.errors import HbvprError
from hbvpr.maps import repair, store
from hbvpr.maps.map import Map

GENERATIONS = [("add", 40), ("add", 5), ("add", 4), ("threshold", 0.125), ("add", 3)]
N_QUERIES = 16


def _base(variant: str) -> Map:
    """Return generation 1: 40 places of random codes; "floats" also float descriptors and a faiss index."""
    if variant == "plain":
        return synthetic_map(GENERATIONS[0][1], seed=1)
    pytest.importorskip("faiss")
    rng = np.random.default_rng(1)
    m = Map(dict(synthetic_map(0).identity), 256, float_descriptors=True)
    n = GENERATIONS[0][1]
    m.add_codes(rng.integers(0, 256, (n, m.code_bytes), dtype=np.uint8), rng.random((n, 256), np.float32),
                meta=[{"path": f"place_{i}.png"} for i in range(n)])
    m.build_index("faiss-flat")
    return m


def _new_places(m: Map, n: int, rng, g: int) -> None:
    floats = rng.random((n, m.n_bits), np.float32) if m.float_descriptors else None
    m.add_codes(rng.integers(0, 256, (n, m.code_bytes), dtype=np.uint8), floats,
                meta=[{"path": f"gen{g}_{i}.png", "x": float(g * 100 + i)} for i in range(n)])


def _build(path, variant: str):
    """Write the 5-generation map; return the place count and threshold of each generation (1-based)."""
    rng = np.random.default_rng(11)
    _base(variant).save(path)
    places, thresholds = [GENERATIONS[0][1]], [None]
    for g, (kind, value) in enumerate(GENERATIONS[1:], start=2):
        m = Map.open(path)
        if kind == "add":
            _new_places(m, value, rng, g)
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


def _append_two(path) -> int:
    m = Map.open(path)
    _new_places(m, 2, np.random.default_rng(99), 6)
    m.append_to()
    return len(m)


class _Campaign:
    """The intact map's answers per generation, and the counts of what each mutant did."""

    def __init__(self, tmp_path, variant: str):
        self.tmp, self.path = tmp_path, tmp_path / "m.hbmap"
        intact_path = tmp_path / "intact.hbmap"
        places, thresholds = _build(intact_path, variant)
        assert places == [40, 45, 49, 49, 52]
        self.data, self.ranges = intact_path.read_bytes(), _ranges(intact_path)
        assert sorted(self.ranges) == [1, 2, 3, 4, 5]
        self.intact = Map.open(intact_path)
        self.queries = _queries(self.intact)
        self.expected = {}  # generation g as the commands would show it
        for g in self.ranges:
            answer = _answer(intact_path, self.queries, stop=places[g - 1])
            self.expected[g] = (answer[0], thresholds[g - 1], *answer[2:])
        self.counts = dict.fromkeys(["mutants", "detected", "identical", "silent", "lost", "verify_missed",
                                     "repaired", "repair_refused", "repair_wrong"], 0)

    def run(self, label: str, flip, cut, k: int) -> None:
        bad = _mutate(self.data, flip, cut, k)
        self.counts["mutants"] += 1
        errors = self._answers(bad, label)
        assert all("\n" not in e and str(self.path) in e for e in errors), errors
        self.counts["detected" if errors else "identical"] += 1
        self._append(bad, label)
        if errors:
            self._repair(bad, label, _expected_generation(self.ranges, flip, cut))

    def _answers(self, bad: bytes, label: str) -> list[str]:
        """Open, query and verify the mutant: identical answers or HbvprErrors (returned)."""
        self.path.write_bytes(bad)
        errors, got = [], None
        try:
            got = _answer(self.path, self.queries)
        except HbvprError as exc:
            errors.append(str(exc))
        if got is not None and got != self.expected[5]:
            self.counts["silent"] += 1
            print("SILENT", label, got[0])
        try:
            repair.verify_map(self.path)
            self.counts["verify_missed"] += got is None
        except HbvprError as exc:
            errors.append(str(exc))
        return errors

    def _append(self, bad: bytes, label: str) -> None:
        """Append two places: refused without a byte written, or all 52 old places kept."""
        try:
            after = _append_two(self.path)
        except HbvprError:
            assert self.path.read_bytes() == bad, label
            return
        kept = Map.open(self.path, verify=True)
        if after != 54 or not np.array_equal(kept.codes(np.arange(52)), self.intact.codes(np.arange(52))) \
                or kept.meta(51) != self.intact.meta(51) or kept.threshold != 0.125:
            self.counts["lost"] += 1
            print("LOST", label, after)

    def _repair(self, bad: bytes, label: str, want: int | None) -> None:
        """Repair: exactly generation ``want`` (its answers, verified, the backup = the mutant), or refused."""
        self.path.write_bytes(bad)
        try:
            done = repair.repair(self.path)
        except HbvprError:
            self.counts["repair_refused" if want is None else "repair_wrong"] += 1
            return
        self.counts["repaired"] += 1
        try:
            ok = done["changed"] and done["generation"] == want and Path(done["backup"]).read_bytes() == bad
            ok = ok and _answer(self.path, self.queries) == self.expected[want]
            ok = ok and repair.verify_map(self.path)["generation"] == want
        except HbvprError:
            ok = False
        if not ok:
            self.counts["repair_wrong"] += 1
            print("REPAIR", label, want, done)
        if done["backup"]:
            Path(done["backup"]).unlink()


@pytest.mark.parametrize("variant", ["plain", "floats"])
def test_mutant_campaign(tmp_path, capsys, monkeypatch, variant):
    """plain: 9,216-bit codes and metadata; floats: 256-bit codes, float descriptors and a faiss-flat index.

    ``os.fsync`` is a no-op here: durability is not what the campaign checks, and thousands of fsyncs
    would make it take minutes on a busy disk.
    """
    monkeypatch.setattr("os.fsync", lambda fd: None)
    campaign = _Campaign(tmp_path, variant)
    for k, (label, flip, cut) in enumerate(_mutants(campaign.data, campaign.ranges)):
        campaign.run(f"{label} flip={flip} cut={cut}", flip, cut, k)
    counts = campaign.counts
    with capsys.disabled():
        print(f"\nmap mutants ({variant}): {counts}")
    assert counts["mutants"] >= 200
    assert counts["silent"] == 0 and counts["lost"] == 0 and counts["verify_missed"] == 0
    assert counts["repair_wrong"] == 0 and counts["repaired"] + counts["repair_refused"] == counts["detected"]
    assert counts["detected"] >= 150 and counts["identical"] >= 10  # both kinds occur: the campaign bites
