"""Distributed map building with Ray Data (``pip install 'hbvpr[distributed]'``).

``build_with_ray`` turns the image paths of a file source into a Ray dataset and runs ``map_batches`` with an
actor class, :class:`DescribeActor`: each actor loads the model once (one single-threaded engine per
actor) and describes batches of images read from the paths (the files must be readable from every node:
a shared file system). The batches come back with their positions and are put in frame order, so the
map equals the local build place for place (the engine's output does not depend on batching or
threads). Each actor reports the weights sha256 it loaded; a node with a different model file is an error.

Without ``address`` a local Ray is started with ``num_cpus`` CPUs (default: all) and stopped afterwards.
"""

from __future__ import annotations

import os

import numpy as np

from ..errors import ConfigError, HbvprError
from .config import MapBuildConfig

INSTALL_HINT = "--executor ray needs Ray: pip install 'hbvpr[distributed]' (or pip install 'ray[data]')"
ENV_VARS = ("HBVPR_MODELS", "HBVPR_DATA", "HBVPR_CACHE", "NUMBA_CACHE_DIR", "PYTHONPATH")


class DescribeActor:
    """Ray Data actor: one engine describer per actor; ``__call__`` describes a batch of image paths."""

    def __init__(self, model: str, float_descriptors: bool):
        from .describe import identity_of, load_describer

        self.describer = load_describer(model, 1)
        self.sha = identity_of(self.describer)["weights_sha256"]
        self.float_descriptors = float_descriptors

    def __call__(self, batch: dict) -> dict:
        from ..vpr.images import read_rgb
        from .describe import describe_batch, pack_codes

        desc = describe_batch(self.describer, [read_rgb(str(p)) for p in batch["path"]])
        out = {"position": np.asarray(batch["position"]), "codes": pack_codes(desc),
               "sha": np.asarray([self.sha] * len(desc))}
        if self.float_descriptors:
            out["floats"] = desc
        return out


def _ray():
    try:
        import ray
        import ray.data  # noqa: F401
    except ImportError:
        raise HbvprError(INSTALL_HINT) from None
    return ray


def source_paths(source) -> list:
    """Return the image paths of a file source (not decoded here); HbvprError for other sources."""
    if not hasattr(source, "paths"):
        raise ConfigError(f"executor ray reads image files on the workers; {source.label} is not a list of "
                          "image files (use the local one for videos)", "executor")
    return [str(p) for p in source.paths]


def build_with_ray(model: str, paths: list, metas: list | None = None, *, threads: int = MapBuildConfig.threads,
                   float_descriptors: bool = MapBuildConfig.float_descriptors, address: str | None = None,
                   num_cpus: int | None = None, batch_size: int = 16):
    """Return a Map of the images at ``paths`` (metadata rows ``metas``, default ``{"path"}``) described by Ray."""
    from .map import Map

    ray = _ray()
    if not paths:
        raise HbvprError("no images to build a map from")
    metas = [{"path": str(p)} for p in paths] if metas is None else metas
    m = Map.create(model, threads=threads, float_descriptors=float_descriptors)
    started = not ray.is_initialized()
    if started:
        env = {k: os.environ[k] for k in ENV_VARS if k in os.environ}
        try:
            ray.init(address=address, num_cpus=None if address else num_cpus, include_dashboard=False,
                     log_to_driver=False, configure_logging=False, runtime_env={"env_vars": env})
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise HbvprError(f"cannot start or reach Ray{' at ' + address if address else ''}: {exc}") from None
    try:
        ctx = ray.data.DataContext.get_current()
        ctx.enable_progress_bars = False
        items = [{"position": i, "path": str(p)} for i, p in enumerate(paths)]
        actors = max(1, int(ray.available_resources().get("CPU", 1)))
        ds = ray.data.from_items(items).map_batches(
            DescribeActor, fn_constructor_kwargs={"model": model, "float_descriptors": float_descriptors},
            batch_size=batch_size, concurrency=min(actors, -(-len(items) // batch_size)), num_cpus=1,
            batch_format="numpy")
        parts = list(ds.iter_batches(batch_size=None, batch_format="numpy"))
    finally:
        if started:
            ray.shutdown()
    positions = np.concatenate([p["position"] for p in parts])
    order = np.argsort(positions, kind="stable")
    if not np.array_equal(positions[order], np.arange(len(paths))):
        raise HbvprError("the Ray build lost or duplicated images")
    shas = set(np.concatenate([p["sha"] for p in parts]).tolist())
    if shas != {m.identity["weights_sha256"]}:
        raise HbvprError(f"Ray workers loaded other weights for {model}: {sorted(shas)}")
    codes = np.concatenate([p["codes"] for p in parts])[order]
    floats = np.concatenate([p["floats"] for p in parts])[order] if float_descriptors else None
    m.add_codes(codes, floats, metas)
    return m
