"""File helpers: atomic writes and file hashing (every writer), bounded text lines (CSV readers).

An atomic write goes to a temporary file in the destination folder, is flushed and fsync'ed, and is
then moved over the destination with ``os.replace``; on any failure (including KeyboardInterrupt)
the temporary file is removed and the previous destination file, if any, is untouched. Readers
therefore see either the old complete file or the new complete file, never a torn one.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO, Iterator

from .errors import HbvprError


@contextmanager
def atomic_write(path: str | os.PathLike, what: str = "file") -> Iterator[BinaryIO]:
    """Yield a binary handle whose contents replace ``path`` atomically when the block succeeds.

    ``what`` names the file in the ``HbvprError`` raised for an OSError (e.g. "checkpoint").
    """
    path = Path(path)
    if not path.parent.is_dir():
        raise HbvprError(f"cannot write {what} {str(path)!r}: folder {str(path.parent)!r} does not exist")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name[:40]}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise HbvprError(f"cannot write {what} {str(path)!r}: {exc.strerror or exc}") from None
    try:
        with os.fdopen(fd, "wb") as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        _unlink_quietly(tmp)
        raise HbvprError(f"cannot write {what} {str(path)!r}: {exc.strerror or exc}") from None
    except BaseException:
        _unlink_quietly(tmp)
        raise


def _unlink_quietly(path: str) -> None:
    try:
        os.unlink(path)
    except OSError:
        pass


def sha256_file(path: str | os.PathLike) -> str:
    """Return the hex sha256 of a file's bytes, read in 1 MiB chunks."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


MAX_TEXT_LINE_CHARS = 1 << 16  # one line of a CSV input (ground truth, positions)


def bounded_lines(fh, what: str, max_chars: int = MAX_TEXT_LINE_CHARS) -> Iterator[str]:
    """Yield the lines of text file ``fh``; HbvprError naming ``what`` for a line over ``max_chars``.

    A text file without newlines would otherwise be read into memory whole by ``csv.reader``.
    """
    lineno = 0
    while True:
        line = fh.readline(max_chars + 1)
        if not line:
            return
        lineno += 1
        if len(line) > max_chars:
            raise HbvprError(f"{what} line {lineno} is longer than {max_chars} characters (not a CSV file?)")
        yield line
