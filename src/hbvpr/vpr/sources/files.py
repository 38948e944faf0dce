"""Image-file sources: a folder (natural order), a glob pattern, a text file listing image paths.

- folder: ``images.list_images`` (image extensions, hidden files skipped, natural order);
- glob: ``*``, ``?`` or ``[`` in the spec; matches that are image files, in natural order of their path;
- list file (``.txt``/``.lst``/``.list``): one path per line, relative paths taken from the list's folder,
  blank lines and lines starting with ``#`` skipped, order kept.

Decoding is ``images.read_rgb`` (content decides the format). ``--start/--stop`` select positions.
With ``skip_bad_images`` an unreadable image is skipped with a warning (its frame ``index`` is left out,
so the others keep their positions) and listed in ``skipped``.
"""

from __future__ import annotations

import glob as globmod
import os
import warnings
from pathlib import Path
from typing import Iterator

from ...errors import ConfigError, HbvprError
from ..images import IMAGE_EXTENSIONS, BadImageError, list_images, natural_key, read_rgb
from .base import Frame, SourceOptions, select_positions

LIST_SUFFIXES = (".txt", ".lst", ".list")
GLOB_CHARS = "*?["


class FileSource:
    """Frames decoded from a list of image files (``paths`` in traversal order)."""

    def __init__(self, paths: list[Path], label: str, options: SourceOptions):
        if not paths:
            raise HbvprError(f"source {label} holds no images")
        self.all_paths = list(paths)
        self.positions = select_positions(len(self.all_paths), options)
        if len(self.positions) == 0:
            raise ConfigError(f"source {label}: start/stop/every select no frames of {len(paths)}", "start", "stop",
                              "every")
        self.label = label
        self.skip_bad_images, self.skipped = options.skip_bad_images, []

    @property
    def paths(self) -> list[Path]:
        """The selected image files, in order."""
        return [self.all_paths[i] for i in self.positions]

    def __len__(self) -> int:
        return len(self.positions)

    def __iter__(self) -> Iterator[Frame]:
        for index, pos in enumerate(self.positions):
            path = self.all_paths[pos]
            try:
                image = read_rgb(path)
            except BadImageError as exc:
                if not self.skip_bad_images:
                    raise
                self.skipped.append(str(path))
                warnings.warn(f"hbvpr: skipping unreadable image {path}: {exc.reason}", stacklevel=2)
                continue
            yield Frame(image, index, path=str(path))

    def close(self) -> None:
        """Nothing to release."""


def _is_list_file(spec: str) -> bool:
    return Path(spec).suffix.lower() in LIST_SUFFIXES and not Path(spec).is_dir()


def accepts(spec: str) -> bool:
    """Return True for a folder, a glob pattern or a list file."""
    return Path(spec).is_dir() or any(c in spec for c in GLOB_CHARS) or _is_list_file(spec)


def read_list_file(path: Path) -> list[Path]:
    """Return the image paths listed in a text file (relative to its folder); HbvprError if unreadable."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise HbvprError(f"cannot read list file {path}: {getattr(exc, 'strerror', None) or exc}") from None
    out = []
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        p = Path(line)
        out.append(p if p.is_absolute() else path.parent / p)
    if not out:
        raise HbvprError(f"list file {path} lists no images")
    return out


def open(spec: str, options: SourceOptions) -> FileSource:  # noqa: A001 - the source-module protocol
    """Open a folder, glob or list file as a FileSource."""
    p = Path(spec)
    if p.is_dir():
        return FileSource(list_images(p, "image folder"), str(p), options)
    if _is_list_file(spec):
        if not p.is_file():
            raise HbvprError(f"list file not found: {p}")
        return FileSource(read_list_file(p), str(p), options)
    matches = [Path(m) for m in globmod.glob(spec, recursive=True)
               if os.path.splitext(m)[1].lower() in IMAGE_EXTENSIONS and Path(m).is_file()]
    if not matches:
        raise HbvprError(f"glob {spec!r} matches no image files ({', '.join(IMAGE_EXTENSIONS)})")
    return FileSource(sorted(matches, key=lambda m: natural_key(str(m))), spec, options)
