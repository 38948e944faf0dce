"""Ground truth of map queries and loop runs (maps/truth.py): numbering schemes, positions, candidate stop."""

from __future__ import annotations

import numpy as np
import pytest
from maps_helpers import synthetic_map

from hbvpr.errors import HbvprError
from hbvpr.maps.calibrate import CalibrationConfig, run_records
from hbvpr.maps.loop import LoopCloser, candidate_stop
from hbvpr.maps.truth import PlaceTruth, numbering, score_run
from hbvpr.maps.map import Map


class _Metas:
    """A stand-in map: only ``meta(i)`` (PlaceTruth reads nothing else)."""

    def __init__(self, rows):
        self.rows = rows

    def meta(self, i):
        return self.rows[i]

    def __len__(self):
        return len(self.rows)


def test_same_numbering_compares_frame_numbers():
    folder = _Metas([{"path": f"/s/{17900 + i}.jpg"} for i in range(10)])
    t = PlaceTruth(tolerance=2)
    got = t.correct(folder, 0, {"path": "/w/17905.jpg"}, np.arange(10))
    assert got.tolist() == [abs(17900 + i - 17905) <= 2 for i in range(10)]
    video = _Metas([{"video": "/a/run.mp4", "frame": i} for i in range(10)])
    got = PlaceTruth(tolerance=1).correct(video, 0, {"video": "/elsewhere/run.mp4", "frame": 4}, np.arange(10))
    assert np.flatnonzero(got).tolist() == [3, 4, 5]


@pytest.mark.parametrize("frame", [{"path": "/w/17905.jpg"}, {"video": "/b/other.mp4", "frame": 3},
                                   {"video": "/a/run.mp4", "frame": 3, "topic": "/cam"}])
def test_other_numbering_is_an_error_naming_what_to_use(frame):
    video = _Metas([{"video": "/a/run.mp4", "frame": i} for i in range(10)])
    with pytest.raises(HbvprError) as exc:
        PlaceTruth(tolerance=5).correct(video, 0, frame, np.arange(10))
    msg = str(exc.value)
    assert "--gt FILE" in msg and "--gt-meters" in msg and "--tolerance" in msg
    assert f"numbered by {numbering(frame)}" in msg and "map place 0 (/a/run.mp4#0) by frames of run.mp4" in msg


def test_mixed_map_refused_only_where_compared():
    rows = [{"path": f"/s/{i}.jpg"} for i in range(5)] + [{"video": "/v.mp4", "frame": i} for i in range(5)]
    m, t = _Metas(rows), PlaceTruth(tolerance=0)
    assert t.correct(m, 0, {"path": "/q/3.jpg"}, np.arange(5)).tolist() == [False, False, False, True, False]
    with pytest.raises(HbvprError, match="map place 5"):
        t.correct(m, 0, {"path": "/q/3.jpg"}, np.arange(10))


def test_gt_meters_needs_positions_on_both_sides():
    with_xy = _Metas([{"path": f"{i}.jpg", "x": 10.0 * i, "y": 0.0} for i in range(4)])
    t = PlaceTruth(meters=5.0)
    assert t.correct(with_xy, 0, {"path": "q.jpg", "x": 21.0, "y": 3.0}, np.arange(4)).tolist() == \
        [False, False, True, False]  # |(21, 3) - (20, 0)| = 3.2 m
    with pytest.raises(HbvprError, match=r"--gt-meters needs x, y positions .* frame q.jpg has none"):
        t.correct(with_xy, 0, {"path": "q.jpg"}, np.arange(4))
    without = _Metas([{"path": f"{i}.jpg"} for i in range(4)])
    with pytest.raises(HbvprError, match=r"map place 0 0.jpg has none .*--meta CSV"):
        PlaceTruth(meters=5.0).correct(without, 0, {"path": "q.jpg", "x": 1.0, "y": 1.0}, np.arange(4))
    # a bag frame in a gap of its positions topic has no ground truth: it matches nothing, no error
    gap = {"video": "r.bag", "frame": 7, "topic": "/cam", "stamp_ns": 5}
    assert not t.correct(with_xy, 0, gap, np.arange(4)).any()


def test_candidate_stop_spares_the_prior_map():
    assert candidate_stop(86, 86, 50) == 86  # the prior map's last 50 places are not "recent"
    assert candidate_stop(100, 86, 50) == 86
    assert candidate_stop(150, 86, 50) == 100
    assert candidate_stop(30, 0, 50) == 0 and candidate_stop(60, 0, 50) == 10


def test_calibration_scores_frames_matching_the_prior_maps_newest_places():
    """A prior map of 86 places; the traversal revisits places 40..79 (codes equal to theirs): with
    exclude_recent 50 every frame has a match (the prior map's places 36..85 were once excluded)."""
    prior = synthetic_map(86, seed=3)
    codes = prior.codes(np.arange(86))
    frames_codes = codes[40:80]
    m = Map(dict(prior.identity), prior.n_bits)
    m.add_codes(codes, meta=[prior.meta(i) for i in range(86)])
    closer = LoopCloser(m, threshold=0.99, exclude_recent=50, add=True)
    records = []
    for i, c in enumerate(frames_codes):
        n_before = len(m)
        ev = closer.step_codes(c, None, {"path": f"q/place_{40 + i}.png"})
        records.append(({"path": f"q/place_{40 + i}.png"}, ev, candidate_stop(n_before, 86, 50), np.zeros(0, int),
                        np.zeros(0)))
    assert all(r[1].status == "loop" and r[1].id == 40 + i for i, r in enumerate(records))
    scored = score_run(m, PlaceTruth(tolerance=0), records)
    assert scored.has_match.all() and scored.correct.all()
