"""Ray Data map building equals the local build; without Ray, a clear message how to install it."""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest

from hbvpr.errors import HbvprError
from hbvpr.maps import distributed
from hbvpr.maps.map import Map
from hbvpr.vpr.sources import open_source


def test_without_ray_says_how_to_install(monkeypatch, sample_dir):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(HbvprError, match=r"pip install 'hbvpr\[distributed\]'"):
        distributed.build_with_ray("HB12-FN", open_source(sample_dir / "summer").paths)


@pytest.mark.slow
def test_ray_build_equals_local_build(summer_map, sample_dir):
    ray = pytest.importorskip("ray")
    env = {k: os.environ[k] for k in distributed.ENV_VARS if k in os.environ}
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False,
             runtime_env={"env_vars": env})
    try:
        m = distributed.build_with_ray("HB12-FN", distributed.source_paths(open_source(sample_dir / "summer")),
                                       batch_size=16)
    finally:
        ray.shutdown()
    local = Map.open(summer_map)
    assert len(m) == len(local) == 86
    np.testing.assert_array_equal(m.codes(np.arange(86)), local.codes(np.arange(86)))
    assert [m.meta(i) for i in range(86)] == [local.meta(i) for i in range(86)]
    assert m.identity == local.identity


def test_ray_needs_image_files(tmp_path):
    import cv2

    video = tmp_path / "v.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 5.0, (32, 32))
    for _ in range(3):
        writer.write(np.zeros((32, 32, 3), np.uint8))
    writer.release()
    with pytest.raises(HbvprError, match=r"executor ray reads image files .*use the local one for videos") as err:
        distributed.source_paths(open_source(video))
    assert err.value.render({"executor": "--executor"}).startswith("--executor ray reads image files")
