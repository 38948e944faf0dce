"""Options every subcommand has: the resource limits (``hbvpr.limits``) and ``--debug``."""

from __future__ import annotations

import argparse
import os

from .. import limits


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add ``--max-image-pixels``, ``--max-array-bytes``, ``--max-tensor-bytes`` and ``--debug``."""
    g = parser.add_argument_group("limits and debugging")
    defaults = limits.Limits()
    g.add_argument("--max-image-pixels", metavar="N", help="refuse images whose header declares more "
                   f"pixels (default {defaults.max_image_pixels:,}; env HBVPR_MAX_IMAGE_PIXELS)")
    g.add_argument("--max-array-bytes", metavar="N", help="refuse .npy/.npz/.hbvpr arrays declaring more "
                   f"bytes (default {defaults.max_array_bytes:,}; env HBVPR_MAX_ARRAY_BYTES)")
    g.add_argument("--max-tensor-bytes", metavar="N", help="refuse model graphs with a tensor of one image "
                   f"above this size (default {defaults.max_tensor_bytes:,}; env HBVPR_MAX_TENSOR_BYTES)")
    g.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                   help="show the Python traceback of an unexpected error (also HBVPR_DEBUG=1)")
    return parser


def apply(args: argparse.Namespace) -> None:
    """Put the limit flags in force for this process (``limits.set_limits``), replacing earlier ones."""
    limits.reset_limits()
    limits.set_limits(**{name: getattr(args, name, None) for name in ("max_image_pixels", "max_array_bytes",
                                                                     "max_tensor_bytes")})


def debug_requested(args) -> bool:
    """Return True when ``--debug`` or ``HBVPR_DEBUG=1`` asks for tracebacks."""
    return bool(getattr(args, "debug", False)) or os.environ.get("HBVPR_DEBUG", "") not in ("", "0")
