"""``hbvpr`` command line: one module per subcommand, each with ``add_parser`` and ``run``.

Every subcommand module in ``COMMANDS`` defines
``add_parser(subparsers) -> argparse.ArgumentParser`` (which sets ``func=run`` via set_defaults)
and ``run(args) -> int``. ``run`` parses nothing itself: it calls one library function and prints.
``HbvprError`` is reported as ``hbvpr: error: ...`` with exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import sys
from importlib import import_module

from ..errors import HbvprError

COMMANDS = ["complexity", "benchmark", "evaluate", "study", "train", "export", "demo"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hbvpr", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMANDS:
        import_module(f"hbvpr.cli.{name}").add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except HbvprError as exc:
        print(f"hbvpr: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("hbvpr: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
