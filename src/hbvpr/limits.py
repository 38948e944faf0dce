"""Resource limits checked before any allocation an input file asks for (one place for all of them).

Every reader checks what a file *declares* (image header size, ``.npy`` header shape, zip member
``file_size``, graph tensor shapes) against these limits before it allocates, so a small hostile file
cannot make ``hbvpr`` allocate gigabytes. Each limit has a default, an environment variable and a CLI flag
(on every subcommand); precedence: flag > environment > default.

=====================  ======================  ==========================  =========================
limit                  default                 environment                 flag
=====================  ======================  ==========================  =========================
``max_image_pixels``   100,000,000 (100 MP)    ``HBVPR_MAX_IMAGE_PIXELS``  ``--max-image-pixels``
``max_array_bytes``    1 GiB                   ``HBVPR_MAX_ARRAY_BYTES``   ``--max-array-bytes``
``max_tensor_bytes``   256 MiB (per image)     ``HBVPR_MAX_TENSOR_BYTES``  ``--max-tensor-bytes``
=====================  ======================  ==========================  =========================

``max_array_bytes`` bounds one array read from a ``.npy``/``.npz``/``.hbvpr`` file (and the sum of a
``.hbvpr`` file's arrays); ``max_tensor_bytes`` bounds every tensor and kernel intermediate of one image
in an engine graph (a batch of N images uses N times that).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, fields, replace

from .errors import HbvprError

MAX_JSON_DEPTH = 32  # nesting depth of graph JSON documents (a real one is 5 deep)


@dataclass(frozen=True)
class Limits:
    """The resource limits (see the module docstring for defaults, variables and flags)."""

    max_image_pixels: int = 100_000_000
    max_array_bytes: int = 1 << 30
    max_tensor_bytes: int = 256 << 20


_ENV = {f.name: "HBVPR_" + f.name.upper() for f in fields(Limits)}
_overrides: dict = {}


def _parse(name: str, text: str, source: str) -> int:
    try:
        value = int(str(text).replace("_", ""))
    except ValueError:
        raise HbvprError(f"{source} must be a positive integer, got {text!r}") from None
    if value < 1:
        raise HbvprError(f"{source} must be a positive integer, got {text!r}")
    return value


def current() -> Limits:
    """Return the limits in force: defaults, overridden by ``HBVPR_MAX_*`` variables, then by ``set_limits``."""
    values = {}
    for name, var in _ENV.items():
        if os.environ.get(var):
            values[name] = _parse(name, os.environ[var], var)
    values.update(_overrides)
    return replace(Limits(), **values)


def set_limits(**values) -> None:
    """Override limits for this process (the CLI flags); ``None`` values are ignored."""
    for name, value in values.items():
        if name not in _ENV:
            raise HbvprError(f"unknown limit {name!r}; known: {', '.join(_ENV)}")
        if value is not None:
            _overrides[name] = _parse(name, value, "--" + name.replace("_", "-"))


def reset_limits() -> None:
    """Forget every ``set_limits`` override (tests)."""
    _overrides.clear()


def format_bytes(n: int) -> str:
    """Return ``n`` bytes as a short human string (``1.5 GiB``)."""
    value = float(n)
    for unit in ("bytes", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if value < 1024 or unit == "PiB":
            return f"{int(value)} {unit}" if unit == "bytes" else f"{value:.1f} {unit}"
        value /= 1024
    return f"{n} bytes"  # pragma: no cover
