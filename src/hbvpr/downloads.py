"""Fetch the authors' model files and the Nordland sample from their public upstreams, sha256-checked.

Upstreams (the two GitHub repositories named in the README), pinned to a commit so a file never changes
under its checksum; files come from ``https://raw.githubusercontent.com/<repo>/<commit>/<path>``:

- models: ``hbvpr.catalog.PAPER_MODELS`` (upstream repository, path and sha256 of each file), installed as
  ``$HBVPR_MODELS/lce/<name>.tflite``;
- ``nordland_sample``: ``HB-DS/datasets/nordland_sample/{summer,winter}/*.jpg`` of the HB-DS repository
  (86 + 33 files, sha256 in ``hbvpr/checksums/nordland_sample.sha256``), installed under
  ``$HBVPR_DATA/nordland_sample/``.

A **mirror** is one root, named by ``$HBVPR_MIRROR`` or by ``--from DIR|URL`` of ``models fetch`` and ``data
fetch`` alike, holding ``models/lce/<name>.tflite`` and ``data/nordland_sample/{summer,winter}/*.jpg`` (the
layout of ``../shared``: ``MIRROR_LAYOUT``). A local folder that is itself the models folder (``lce/`` directly
below it) or the data folder (``nordland_sample/`` below it) is taken as such. Fetching from upstream
without a network names the mirror and its layout in the error. Every file is streamed to a temporary file beside
its destination, hashed, and moved into place only when its sha256 is the catalog's (at most
``MAX_FILE_BYTES``); a file already present with the right sha256 is kept, one with another sha256 is
replaced. A checksum mismatch is an ``HbvprError`` naming the file, the source and both hashes.
"""

from __future__ import annotations

import hashlib
import os
import sys
import urllib.error
import urllib.parse
import urllib.request
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from . import catalog, paths
from .errors import HbvprError, did_you_mean
from .fileio import atomic_write, sha256_file

UPSTREAM_COMMITS = {  # the commits whose files the checksums describe
    "bferrarini/Half-Binary-Depthwise-Separable-Module": "4329dc821a1a4d40ee63563657a31f791234870c",
    "bferrarini/FloppyNet_TRO": "329b3e7527b06105bb546db9b7c8a151742ccf8f",
}
_SAMPLE_REPO = "bferrarini/Half-Binary-Depthwise-Separable-Module"
_SAMPLE_DIR = "HB-DS/datasets/nordland_sample"
FETCHABLE_DATASETS = ("nordland_sample",)
MAX_FILE_BYTES = 64 << 20  # the largest upstream file is 0.3 MB
TIMEOUT_S = 60.0
MIRROR_ENV = "HBVPR_MIRROR"
MIRROR_LAYOUT = "models/lce/<name>.tflite and data/nordland_sample/{summer,winter}/*.jpg"
OFFLINE_HINT = (f"offline? set {MIRROR_ENV}=ROOT, or run `hbvpr models fetch --from ROOT` / `hbvpr data fetch "
                f"--from ROOT`, where ROOT is a folder or URL holding {MIRROR_LAYOUT} (the layout of ../shared)")


@dataclass(frozen=True)
class Download:
    """One file to install: ``rel_path`` below the install root, its upstream ``url`` and ``sha256``."""

    rel_path: str
    url: str
    sha256: str


def raw_url(repo: str, path: str) -> str:
    """Return the raw.githubusercontent.com URL of ``path`` in ``repo`` at its pinned commit."""
    return f"https://raw.githubusercontent.com/{repo}/{UPSTREAM_COMMITS[repo]}/{path}"


def model_downloads(names=None) -> list[Download]:
    """Return the downloads of the paper's models ``names`` (default: all seven) into ``lce/``."""
    known = catalog.paper_model_names()
    names = list(names) if names else known
    out = []
    for name in names:
        model = catalog.catalog_model(name)
        if model is None:
            raise HbvprError(f"unknown model {name!r}: the authors publish {', '.join(known)}"
                             + did_you_mean(name, known))
        out.append(Download(f"lce/{model.file_name}", raw_url(model.upstream_repo, model.upstream_path),
                            model.sha256))
    return out


def dataset_downloads(name: str) -> list[Download]:
    """Return the downloads of a fetchable dataset (``nordland_sample``) below ``$HBVPR_DATA``."""
    if name not in FETCHABLE_DATASETS:
        raise HbvprError(f"dataset {name!r} cannot be fetched by hbvpr (fetchable: {', '.join(FETCHABLE_DATASETS)}; "
                         "`hbvpr data` says where to get the others)" + did_you_mean(name, FETCHABLE_DATASETS))
    text = resources.files("hbvpr").joinpath("checksums", f"{name}.sha256").read_text()
    out = []
    for line in text.splitlines():
        if line.strip() and not line.startswith("#"):
            digest, rel = line.split()
            out.append(Download(f"{name}/{rel}", raw_url(_SAMPLE_REPO, f"{_SAMPLE_DIR}/{rel}"), digest))
    return out


def mirror_from_env(kind: str) -> str | None:
    """Return the ``kind`` folder (``models`` or ``data``) of the mirror ``$HBVPR_MIRROR``, or None when unset."""
    base = os.environ.get(MIRROR_ENV)
    return mirror_folder(base, kind) if base else None


def mirror_folder(root: str, kind: str) -> str:
    """Return the ``kind`` folder (``models`` or ``data``) of a mirror ``root`` (module docstring).

    A URL or a folder with ``<kind>/`` gives ``root/<kind>``; a local folder that is already the models folder
    (holds ``lce/``) or the data folder (holds ``nordland_sample/``) is returned as it is.
    """
    if "://" in root:
        return root.rstrip("/") + "/" + kind
    path = Path(root).expanduser()
    if not (path / kind).is_dir() and (path / ("lce" if kind == "models" else "nordland_sample")).is_dir():
        return str(path)
    return str(path / kind)


def _source_of(item: Download, mirror: str | None) -> str:
    if mirror is None:
        return item.url
    if "://" in mirror:
        return mirror.rstrip("/") + "/" + urllib.parse.quote(item.rel_path)
    return str(Path(mirror).expanduser() / item.rel_path)


def _copy_verified(item: Download, source: str, dest: Path) -> int:
    """Stream ``source`` (URL or path) into ``dest`` atomically if its sha256 is ``item.sha256``; return bytes."""
    digest = hashlib.sha256()
    n = 0
    try:
        if "://" in source:
            if urllib.parse.urlsplit(source).scheme not in ("http", "https", "file"):
                raise HbvprError(f"cannot fetch {source}: only http(s)://, file:// URLs and folders are supported")
            handle = urllib.request.urlopen(source, timeout=TIMEOUT_S)  # noqa: S310 - scheme checked above
        else:
            handle = open(source, "rb")
    except (urllib.error.URLError, OSError, ValueError) as exc:
        if isinstance(exc, urllib.error.HTTPError):
            reason = f"HTTP {exc.code} {exc.reason}"
        else:
            reason = getattr(exc, "reason", None) or getattr(exc, "strerror", None) or exc
        hint = OFFLINE_HINT if source == item.url else f"a mirror holds {MIRROR_LAYOUT} below its root"
        raise HbvprError(f"cannot fetch {item.rel_path} from {source}: {reason} ({hint})") from None
    dest.parent.mkdir(parents=True, exist_ok=True)
    with handle, atomic_write(dest, "downloaded file") as out:
        try:
            for chunk in iter(lambda: handle.read(1 << 16), b""):
                n += len(chunk)
                if n > MAX_FILE_BYTES:
                    raise HbvprError(f"{item.rel_path} from {source} is larger than {MAX_FILE_BYTES >> 20} MiB: "
                                     "refused (not the upstream file)")
                digest.update(chunk)
                out.write(chunk)
        except (OSError, urllib.error.URLError) as exc:
            raise HbvprError(f"cannot fetch {item.rel_path} from {source}: {exc}") from None
        if digest.hexdigest() != item.sha256:
            raise HbvprError(f"sha256 mismatch for {item.rel_path} from {source}: expected {item.sha256}, got "
                             f"{digest.hexdigest()}; the file was not installed")
    return n


def install(items: list[Download], root: Path, *, mirror: str | None = None, progress: bool = True,
            label: str = "fetch") -> dict[str, int]:
    """Install ``items`` below ``root`` (from ``mirror`` or upstream); return counts {fetched, present}.

    Files already present with the right sha256 are kept (nothing is written, so a read-only ``root``
    holding the right files is fine).
    """
    from tqdm import tqdm

    todo = [it for it in items if not ((root / it.rel_path).is_file() and sha256_file(root / it.rel_path) == it.sha256)]
    counts = {"fetched": 0, "present": len(items) - len(todo)}
    bar = tqdm(total=len(todo), desc=label, unit="file", file=sys.stderr, leave=False,
               disable=not (progress and todo and sys.stderr.isatty()))
    try:
        for it in todo:
            bar.set_postfix_str(it.rel_path, refresh=False)
            _copy_verified(it, _source_of(it, mirror), root / it.rel_path)
            counts["fetched"] += 1
            bar.update(1)
    finally:
        bar.close()
    return counts


def fetch_models(names=None, *, mirror: str | None = None, progress: bool = True) -> dict[str, int]:
    """Install the paper's models into ``$HBVPR_MODELS/lce/`` (see the module docstring)."""
    return install(model_downloads(names), paths.models_dir(), mirror=mirror, progress=progress, label="models")


def fetch_dataset(name: str = "nordland_sample", *, mirror: str | None = None,
                  progress: bool = True) -> dict[str, int]:
    """Install a fetchable dataset below ``$HBVPR_DATA`` (see the module docstring)."""
    return install(dataset_downloads(name), paths.data_dir(), mirror=mirror, progress=progress, label=name)
