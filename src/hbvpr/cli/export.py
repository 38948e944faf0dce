"""`hbvpr export`: placeholder until its issue lands (prints that it is not available yet)."""

from __future__ import annotations

from ..errors import HbvprError


def add_parser(sub):
    p = sub.add_parser("export", help="(not available yet)")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    raise HbvprError("'hbvpr export' is not implemented yet")
