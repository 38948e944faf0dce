"""A source's frames as a folder of lossless PNGs, so folder-based tools (``hbvpr evaluate``) take any source.

``frames_folder(spec, options)`` decodes the selected frames once into
``$HBVPR_CACHE/frames/<key>/<stem>_<index>.png`` (``index`` = position among the selected frames, 6 digits),
keyed by the source's path, size and modification time (every file of a ROS 2 bag folder) and the
selection options, and reuses the folder afterwards. Frames whose metadata carry positions (``x``, ``y``:
a bag's ``positions_topic``) are listed in ``positions.csv`` beside them, rows named ``<folder>/<file>``
(the ``--gt-positions`` format). The folder is written under a temporary name and renamed when complete,
so an interrupted run leaves no partial folder behind.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

from ...errors import HbvprError
from ...fileio import write_text
from ...paths import cache_dir
from .base import SourceOptions

MANIFEST = "frames.json"


def _identity(spec: str, options: SourceOptions) -> str:
    p = Path(spec)
    files = sorted(f for f in p.rglob("*") if f.is_file()) if p.is_dir() else [p]
    stats = []
    for f in files:
        st = f.stat()
        stats.append([str(f.resolve()), st.st_size, st.st_mtime_ns])
    key = {"source": str(p.resolve()), "files": stats, "every": options.every, "start": options.start,
           "stop": options.stop, "topic": options.topic, "positions_topic": options.positions_topic, "v": 1}
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:24]


def frames_folder(spec, options: SourceOptions) -> tuple[Path, Path | None]:
    """Return (folder of the source's frames as PNG, ``positions.csv`` or None); decode them once."""
    import cv2

    from . import iter_frames, open_source

    spec = str(spec)
    if not Path(spec).exists():
        raise HbvprError(f"source not found: {spec}")
    folder = cache_dir() / "frames" / _identity(spec, options)
    manifest = folder / MANIFEST
    if not manifest.is_file():
        tmp = folder.with_name(f"{folder.name}.tmp-{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        stem = Path(spec).stem or "frame"
        rows = []
        try:
            for frame in iter_frames(open_source(spec, options), progress=options.progress, what="decoding"):
                name = f"{stem}_{frame.index:06d}.png"
                if not cv2.imwrite(str(tmp / name), frame.image[..., ::-1]):
                    raise HbvprError(f"cannot write frame {name} under {tmp}")
                if "x" in frame.meta and "y" in frame.meta:
                    rows.append(f"{folder.name}/{name},{frame.meta['x']!r},{frame.meta['y']!r}")
            if rows:
                (tmp / "positions.csv").write_text("name,x,y\n" + "\n".join(rows) + "\n")
            (tmp / MANIFEST).write_text(json.dumps({"source": spec, "positions": bool(rows)}))
            if folder.exists():  # another process finished first: keep its folder
                shutil.rmtree(tmp, ignore_errors=True)
            else:
                os.replace(tmp, folder)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    positions = folder / "positions.csv"
    return folder, positions if positions.is_file() else None


def merged_positions(files: list[Path], out_dir: Path) -> Path:
    """Return one positions CSV holding the rows of ``files`` (written once under ``out_dir``)."""
    text = "name,x,y\n" + "".join(f.read_text().split("\n", 1)[1] for f in files)
    digest = hashlib.sha256(text.encode()).hexdigest()[:24]
    out = out_dir / f"positions-{digest}.csv"
    if not out.is_file():
        write_text(out, text, "positions CSV", parents=True)
    return out


def folders_of_sources(c) -> tuple[Path, Path, Path | None]:
    """Return (ref folder, query folder, positions CSV) of an ``EvaluateConfig``'s ``ref``/``query``.

    A ROS bag (``topic``, ``positions_topic``) or a video (``every``) is decoded once into a folder
    (``frames_folder``); with ``positions_topic`` on two bags, their positions become the ``gt_positions``
    file (for ``gt_meters``). Folders are returned as they are.
    """
    from ...errors import ConfigError
    from . import video
    from .rosbag import is_bag

    def is_stream(p) -> bool:
        return is_bag(p) or video.accepts(str(p))

    if not any(is_stream(p) for p in (c.ref, c.query)):
        if c.topic or c.positions_topic or c.every != 1:
            raise ConfigError("topic/positions_topic/every apply to ROS bags or videos as ref/query", "topic",
                              "positions_topic", "every")
        return Path(c.ref), Path(c.query), c.gt_positions
    folders, positions = [], []
    for p in (c.ref, c.query):
        if is_bag(p):
            options = SourceOptions(every=c.every, topic=c.topic, positions_topic=c.positions_topic,
                                    progress=c.progress)
        elif is_stream(p):
            options = SourceOptions(every=c.every, progress=c.progress)
        else:
            folders.append(Path(p))
            positions.append(None)
            continue
        folder, pos = frames_folder(p, options)
        folders.append(folder)
        positions.append(pos)
    gt_positions = c.gt_positions
    if c.positions_topic and gt_positions is None:
        if any(pos is None for pos in positions):
            raise ConfigError("positions_topic gives positions only for ROS bags: give both ref and query as bags "
                              "with that topic, or gt_positions FILE.csv", "positions_topic", "gt_positions")
        gt_positions = merged_positions(positions, cache_dir() / "frames")
    return folders[0], folders[1], gt_positions
