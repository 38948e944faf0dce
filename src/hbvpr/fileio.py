"""File helpers: atomic writes (bytes, text, JSON, figures; every writer), file hashing, bounded text lines
(CSV readers).

An atomic write goes to a temporary file ``.<name>.<pid>.<random>.tmp`` in the destination folder,
flock'ed while it is written, is flushed and fsync'ed, and is then moved over the destination with
``os.replace``; on any failure (including KeyboardInterrupt)
the temporary file is removed and the previous destination file, if any, is untouched. Readers
therefore see either the old complete file or the new complete file, never a torn one. The file gets
the permissions a plain ``open(path, "w")`` would give it (``0o666 & ~umask``), not ``mkstemp``'s 0600.
Every file hbvpr writes goes through ``atomic_write`` or one of ``write_bytes``/``write_text``/
``write_json``/``save_figure`` built on it. A process killed meanwhile leaves its temporary file behind:
``remove_stale_temps`` removes those that are certainly stale (the map store calls it on open and build).
"""

from __future__ import annotations

import csv
import fcntl
import hashlib
import json
import os
import re
import sys
import tempfile
import threading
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
        fd, tmp = tempfile.mkstemp(prefix=_temp_prefix(path) + f"{os.getpid()}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise HbvprError(f"cannot write {what} {str(path)!r}: {exc.strerror or exc}") from None
    try:
        _lock_quietly(fd)  # held until closed: remove_stale_temps leaves a locked file alone
        os.fchmod(fd, 0o666 & ~current_umask())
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


def _temp_prefix(path: Path) -> str:
    return f".{path.name[:40]}."


def remove_stale_temps(path: str | os.PathLike) -> list[Path]:
    """Remove the temporary files that killed ``atomic_write`` calls for ``path`` left; return them.

    A temporary file is ``.<name>.<pid>.<random>.tmp`` in the destination folder. It is certainly stale,
    and removed, when no process holds its flock (the writer holds it from creation until the rename) and
    no live process on this machine has that pid. Anything else (a live writer, names without a pid
    written by older versions, files that vanish meanwhile, a read-only folder) is left alone, quietly.
    """
    path = Path(path)
    pattern = re.compile(re.escape(_temp_prefix(path)) + r"(\d+)\.[A-Za-z0-9_]+\.tmp")
    removed = []
    try:
        names = [e.name for e in os.scandir(path.parent) if pattern.fullmatch(e.name)]
    except OSError:
        return removed
    for name in names:
        tmp = path.parent / name
        if _pid_alive(int(pattern.fullmatch(name).group(1))):
            continue
        try:
            fd = os.open(tmp, os.O_RDONLY | os.O_NOFOLLOW)
        except OSError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            os.unlink(tmp)
            removed.append(tmp)
        except OSError:
            pass
        finally:
            os.close(fd)
    return removed


def _lock_quietly(fd: int) -> None:
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        pass  # a file system without flock: the pid in the name still guards the file on this machine


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, ValueError):
        return pid > 0  # another user's live process (or a name we cannot judge): keep
    return True


_UMASK_LOCK = threading.Lock()


def current_umask() -> int:
    """Return the process umask (read from /proc where possible; else set and restored under a lock)."""
    try:
        with open("/proc/self/status", encoding="ascii", errors="replace") as status:
            for line in status:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    with _UMASK_LOCK:
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


def write_bytes(path: str | os.PathLike, data: bytes, what: str = "file", parents: bool = False) -> Path:
    """Write ``data`` to ``path`` atomically (``parents``: create missing folders); return the path."""
    path = Path(path)
    if parents:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise HbvprError(f"cannot write {what} {str(path)!r}: {exc.strerror or exc}") from None
    with atomic_write(path, what) as fh:
        fh.write(data)
    return path


def write_text(path: str | os.PathLike, text: str, what: str = "file", parents: bool = False) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; return the path."""
    return write_bytes(path, text.encode("utf-8"), what, parents)


def json_text(obj, indent: int = 2) -> str:
    """Return ``obj`` as indented JSON text, lists of plain values (numbers, strings) kept on one line.

    ``json.loads(json_text(obj)) == json.loads(json.dumps(obj))``; PR curves of thousands of points then
    take two lines instead of thousands.
    """

    def enc(o, level: int) -> str:
        pad, end = " " * (indent * (level + 1)), " " * (indent * level)
        if isinstance(o, dict):
            if not o:
                return "{}"
            items = [f"{pad}{json.dumps(str(k))}: {enc(v, level + 1)}" for k, v in o.items()]
            return "{\n" + ",\n".join(items) + "\n" + end + "}"
        if isinstance(o, (list, tuple)):
            if all(o_ is None or isinstance(o_, (bool, int, float, str)) for o_ in o):
                return json.dumps(list(o))
            return "[\n" + ",\n".join(pad + enc(v, level + 1) for v in o) + "\n" + end + "]"
        return json.dumps(o)

    return enc(obj, 0)


def write_json(path: str | os.PathLike, obj, what: str = "JSON file", parents: bool = False) -> Path:
    """Write ``obj`` as ``json_text(obj)`` plus a newline to ``path`` atomically; return the path.

    Values JSON cannot hold (sets, numpy scalars, ...) raise an HbvprError naming the file; nothing is
    written then.
    """
    try:
        text = json_text(obj) + "\n"
    except (TypeError, ValueError) as exc:
        raise HbvprError(f"cannot write {what} {str(path)!r}: {exc}") from None
    return write_text(path, text, what, parents)


def save_figure(fig, path: str | os.PathLike, what: str = "figure") -> Path:
    """Write a matplotlib figure (format from the suffix, tight bounding box) to ``path`` atomically.

    The figure is closed afterwards (also in pyplot's registry, when pyplot made it), written or not.
    """
    path = Path(path)
    try:
        with atomic_write(path, what) as fh:
            fig.savefig(fh, format=path.suffix.lstrip(".").lower() or "png", bbox_inches="tight")
    finally:
        pyplot = sys.modules.get("matplotlib.pyplot")
        if pyplot is not None:
            pyplot.close(fig)
    return path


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


def csv_records(path: str | os.PathLike, what: str) -> Iterator[tuple[int, list[str]]]:
    """Yield (line number, cells) of each row of a CSV text file, skipping blank rows and ``#`` comments.

    Lines are read through ``bounded_lines``; an OS, decoding or CSV error is an HbvprError naming ``what``
    and ``path`` (errors raised by the caller while it handles a row pass through untouched).
    """
    try:
        with open(path, newline="") as fh:
            for lineno, row in enumerate(csv.reader(bounded_lines(fh, f"{what} {path}")), start=1):
                if row and "".join(row).strip() and not row[0].strip().startswith("#"):
                    yield lineno, row
    except OSError as exc:
        raise HbvprError(f"cannot read {what} {path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise HbvprError(f"{what} {path} is not a text CSV file") from None
    except csv.Error as exc:
        raise HbvprError(f"{what} {path} is not a readable CSV file: {exc}") from None


def make_folder(path, what: str) -> Path:
    """Create folder ``path`` (and parents) and return it; HbvprError naming ``what`` if it cannot be made."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise HbvprError(f"{what} {str(out)!r} exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise HbvprError(f"cannot create {what} {str(out)!r}: {exc.strerror or exc}") from None
    return out
