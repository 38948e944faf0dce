"""Output paths of the subcommands (``--json``, ``--per-query``, ``--plot``, ``--out``), checked before any work.

A command that would fail to write its result after minutes of work checks first: the path's extension
(where the format follows from it), that it is not an existing folder (or file, for folders), and that its
parent folders exist or can be created (they are created) and are writable.
"""

from __future__ import annotations

import os
from pathlib import Path

from ..errors import HbvprError


def _make_dir(folder: Path, flag: str, target: Path) -> None:
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise HbvprError(f"{flag} {target}: cannot create folder {folder}: {exc.strerror or exc}") from None
    if not os.access(folder, os.W_OK | os.X_OK):
        raise HbvprError(f"{flag} {target}: folder {folder} is not writable")


def prepare_output_file(path, flag: str, suffixes: tuple[str, ...] = ()) -> Path | None:
    """Return ``path`` (None stays None) after checking it as an output file and creating its parent folders.

    ``suffixes``: the accepted extensions (lower case, with the dot), e.g. ``(".csv", ".json")``.
    """
    if path is None:
        return None
    path = Path(path).expanduser()
    if suffixes and path.suffix.lower() not in suffixes:
        raise HbvprError(f"{flag} {path}: the file name must end in {' or '.join(suffixes)}")
    if path.is_dir():
        raise HbvprError(f"{flag} {path} is a folder; give a file name")
    _make_dir(path.parent, flag, path)
    if path.exists() and not os.access(path, os.W_OK):
        raise HbvprError(f"{flag} {path} exists and is not writable")
    return path


def prepare_output_dir(path, flag: str) -> Path | None:
    """Return ``path`` (None stays None) after creating it as an output folder (checked writable)."""
    if path is None:
        return None
    path = Path(path).expanduser()
    if path.exists() and not path.is_dir():
        raise HbvprError(f"{flag} {path} is a file; give a folder")
    _make_dir(path, flag, path)
    return path
