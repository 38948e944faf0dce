"""``hbvpr`` command line: one module per subcommand, each with ``add_parser`` and ``run``.

Every subcommand module in ``COMMANDS`` defines
``add_parser(subparsers) -> argparse.ArgumentParser`` (which sets ``func=run`` via set_defaults)
and ``run(args) -> int``. ``run`` parses nothing itself: it calls one library function and prints.
``HbvprError`` is reported as ``hbvpr: error: ...`` with exit status 2, never a traceback; a
``ConfigError`` (a bad setting, named by its config field) is shown with the command-line flags.
"""

from __future__ import annotations

import argparse
import os
import sys
from importlib import import_module

from ..errors import ConfigError, HbvprError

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
    except ConfigError as exc:  # settings named by their command-line flags
        print(f"hbvpr: error: {exc.render(getattr(args, 'config_flags', None) or {})}", file=sys.stderr)
        return 2
    except HbvprError as exc:
        print(f"hbvpr: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("hbvpr: interrupted", file=sys.stderr)
        return 130


def entry() -> None:  # pragma: no cover - the console script; exercised by the subprocess tests
    """Run ``main()`` as the ``hbvpr`` command and exit with its status.

    Once numba is loaded, a normal interpreter exit spends ~0.4 s tearing down LLVM's compiled modules.
    Everything the command writes is closed and flushed when ``main`` returns (cache writes are joined,
    result files are written atomically), so the process then ends with ``os._exit`` after flushing
    stdout/stderr; ``HBVPR_FAST_EXIT=0`` restores the normal exit.
    """
    code = main()
    if "numba" in sys.modules and os.environ.get("HBVPR_FAST_EXIT", "1") != "0":
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):  # a closed pipe (``hbvpr ... | head``): nothing left to write
                pass
        os._exit(code)
    sys.exit(code)


if __name__ == "__main__":  # pragma: no cover
    entry()
