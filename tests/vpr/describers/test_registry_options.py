"""``get_describer(name, **options)`` checks the options against the method's spec; run-wide ones are filtered."""

from __future__ import annotations

import pytest

from hbvpr.errors import HbvprError
from hbvpr.vpr.describers import applicable_options, get_describer


def test_options_a_method_does_not_take_are_refused_by_name():
    with pytest.raises(HbvprError, match=r"method HOG does not take threads \(it takes: no options\)"):
        get_describer("HOG", threads=2)
    with pytest.raises(HbvprError, match=r"method SeqSLAM does not take allow_random_weights \(it takes: seqslam_size\)"):
        get_describer("SeqSLAM", allow_random_weights=True)
    with pytest.raises(HbvprError, match="unknown describer option 'thread'.*did you mean 'threads'"):
        get_describer("HB12-FN", thread=1)
    with pytest.raises(HbvprError, match="method CoHOG has no weights"):
        get_describer("CoHOG", weights="w.pth")
    assert get_describer("SeqSLAM", seqslam_size="64x32", threads=None).size == (64, 32)  # None: not given


def test_run_wide_options_keep_what_each_method_takes():
    run = {"weights": None, "allow_random_weights": False, "threads": 2, "seqslam_size": "64x32"}
    assert applicable_options("HB12-FN", **run) == {"threads": 2}
    assert applicable_options("seqslam", **run) == {"seqslam_size": "64x32"}
    assert applicable_options("VGG16", **run) == {"allow_random_weights": False}
    assert applicable_options("HOG", **run) == {}
    assert applicable_options("HOG", **{**run, "weights": "w.pth"}) == {"weights": "w.pth"}  # refused, not dropped
    assert applicable_options("some/model.hbvpr", **{**run, "weights": "w.pth"}) == {"threads": 2}
    assert get_describer("HOG", run_wide=True, **run).name == "HOG"
    with pytest.raises(HbvprError, match="method HOG has no weights"):
        get_describer("HOG", run_wide=True, **{**run, "weights": "w.pth"})
