"""``hbvpr`` command line: one module per subcommand, each with ``add_parser`` and ``run``.

The parser class (:class:`HbvprParser`) adds "did you mean" suggestions (difflib) to argparse's errors for
unknown flags and subcommands, and unknown flags are reported with the subcommand's usage.
Every subcommand module in ``COMMANDS`` defines
``add_parser(subparsers) -> argparse.ArgumentParser`` (which sets ``func=run`` via set_defaults)
and ``run(args) -> int``. ``run`` parses nothing itself: it calls one library function and prints.
``HbvprError`` is reported as ``hbvpr: error: ...`` (one line) with exit status 2, never a traceback; a
``ConfigError`` (a bad setting, named by its config field) is shown with the command-line flags. Any
other exception is a bug: one line ``hbvpr: internal error: ...`` with exit status 1 (``--debug`` or
``HBVPR_DEBUG=1`` shows the traceback). Output into a closed pipe (``hbvpr map info M | head -1``) ends the
command quietly with status 141 (128 + SIGPIPE), like other Unix tools. Every subcommand takes the options of :mod:`hbvpr.cli.common`.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import warnings
from importlib import import_module

from .. import __version__
from ..errors import ConfigError, HbvprError, did_you_mean
from . import common

__all__ = ["COMMANDS", "HbvprParser", "build_parser", "entry", "main"]

COMMANDS = ["demo", "evaluate", "benchmark", "study", "complexity", "train", "export", "models", "data", "map", "loop", "bag"]


DESCRIPTION = (
    "Visual place recognition with the highly-efficient binary neural networks of Ferrarini et al. "
    "(IROS 2022): evaluate methods on datasets with VPR-Bench metrics, time the bit-exact BNN engine, "
    "run the paper's efficiency study, train and export HB-DS networks.")
EPILOG = ("Start with `hbvpr demo`; `hbvpr models fetch` and `hbvpr data fetch` install the authors' models "
          "and the Nordland sample. `hbvpr COMMAND --help` describes each command.")


class HbvprParser(argparse.ArgumentParser):
    """ArgumentParser whose errors suggest the closest flag or subcommand ("did you mean ...?")."""

    def error(self, message: str):
        """Print usage and ``message`` with a suggestion, then exit with status 2 (argparse's contract)."""
        unknown = re.match(r"unrecognized arguments: (.*)", message)
        if unknown:
            flags = [s for action in self._actions for s in action.option_strings
                     if action.help is not argparse.SUPPRESS]
            hints = [f"{tok}{did_you_mean(tok.split('=')[0], flags)}" for tok in unknown.group(1).split()
                     if tok.startswith("-")]
            if hints:
                message = "unrecognized arguments: " + ", ".join(hints)
        choice = re.match(r"argument (\S+): invalid choice: '([^']*)' \(choose from (.*)\)", message)
        if choice:
            options = re.findall(r"'([^']*)'", choice.group(3))
            message = f"{message}{did_you_mean(choice.group(2), options)}"
        super().error(message)


def build_parser() -> argparse.ArgumentParser:
    parser = HbvprParser(prog="hbvpr", description=DESCRIPTION, epilog=EPILOG)
    parser.add_argument("--version", action="version", version=f"hbvpr {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMANDS:
        common.add_arguments(import_module(f"hbvpr.cli.{name}").add_parser(sub))
    return parser


def _parse(parser: argparse.ArgumentParser, argv) -> argparse.Namespace:
    """Parse ``argv``; unknown flags are reported by the subcommand's parser (its usage, its flags)."""
    args, extras = parser.parse_known_args(argv)
    if extras:
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        target = sub.choices.get(args.command, parser)
        for action in target._actions:  # nested subcommands (models fetch, data fetch)
            if isinstance(action, argparse._SubParsersAction):
                nested = next((v for k, v in vars(args).items() if k.endswith("_command") and v), None)
                target = action.choices.get(nested, target)
        target.error(f"unrecognized arguments: {' '.join(extras)}")
    return args


def _format_warning(message, category, filename, lineno, line=None) -> str:
    """Format a warning as one line ``hbvpr: warning: ...`` (no source path; --debug keeps Python's format)."""
    text = " ".join(str(message).split())
    text = text[len("hbvpr: "):] if text.startswith("hbvpr: ") else text
    return f"hbvpr: warning: {text}\n"


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = _parse(parser, argv)
    previous = warnings.formatwarning
    if not common.debug_requested(args):
        warnings.formatwarning = _format_warning  # restored below: main() may run inside a program
    try:
        return _run(args)
    finally:
        warnings.formatwarning = previous


def _run(args: argparse.Namespace) -> int:
    """Run the parsed subcommand; HbvprError/ConfigError/unexpected errors become one-line messages."""
    try:
        common.apply(args)
        return int(args.func(args) or 0)
    except ConfigError as exc:  # settings named by their command-line flags
        message = exc.render(getattr(args, "config_flags", None) or {})
        _close_progress_bars()
        print(f"hbvpr: error: {_one_line(message)}", file=sys.stderr)
        return 2
    except HbvprError as exc:
        _close_progress_bars()
        print(f"hbvpr: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        _close_progress_bars()
        print("hbvpr: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - the last resort: one line instead of a traceback
        if isinstance(exc, BrokenPipeError) and _stdout_closed():
            return EXIT_CLOSED_PIPE  # ``hbvpr ... | head``: quiet; another pipe's error is a bug (below)
        _close_progress_bars()
        if common.debug_requested(args):
            raise
        print(f"hbvpr: internal error: {type(exc).__name__}: {_one_line(exc)} (a bug; run with --debug "
              "for the traceback)", file=sys.stderr)
        return 1


def _close_progress_bars() -> None:
    """Clear every open tqdm bar (``leave=False``), so the error line that follows starts a line of its own."""
    tqdm_module = sys.modules.get("tqdm")
    if tqdm_module is None:
        return
    for bar in list(getattr(tqdm_module.tqdm, "_instances", ())):
        try:
            bar.close()
        except Exception:  # noqa: BLE001 - a bar that cannot close must not hide the error
            pass


EXIT_CLOSED_PIPE = 141  # 128 + SIGPIPE, as ``yes | head -1`` reports for ``yes``


def _stdout_closed() -> bool:
    """Return True when stdout's reader has gone (``hbvpr ... | head``); then point stdout at /dev/null.

    Python ignores SIGPIPE, so a write to a closed pipe raises BrokenPipeError; pointing the descriptor at
    /dev/null keeps the interpreter's own final flush from printing "Exception ignored ... BrokenPipeError".
    """
    try:
        fd = sys.stdout.fileno()
    except (OSError, ValueError, AttributeError):  # no real descriptor (a program's stream): not a pipe of ours
        return False
    try:
        sys.stdout.flush()
        if not _pipe_reader_gone(fd):
            return False
    except BrokenPipeError:
        pass
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except OSError:
        pass
    return True


def _pipe_reader_gone(fd: int) -> bool:
    """Return True when ``fd`` is a pipe's write end whose reader has closed it (poll reports POLLERR)."""
    import select

    if not hasattr(select, "poll"):
        return True  # no poll (Windows): a BrokenPipeError while printing is taken as stdout's
    poller = select.poll()
    poller.register(fd, select.POLLOUT)
    return any(ev & select.POLLERR for _fd, ev in poller.poll(0))


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def entry() -> None:  # pragma: no cover - the console script; exercised by the subprocess tests
    """Run ``main()`` as the ``hbvpr`` command and exit with its status.

    Once numba is loaded, a normal interpreter exit spends ~0.4 s tearing down LLVM's compiled modules.
    Everything the command writes is closed and flushed when ``main`` returns (cache writes are joined,
    result files are written atomically), so the process then ends with ``os._exit`` after flushing
    stdout/stderr; ``HBVPR_FAST_EXIT=0`` restores the normal exit.
    """
    code = main()
    try:
        sys.stdout.flush()
    except BrokenPipeError:  # the last lines met a closed pipe (``hbvpr ... | head``): end quietly
        code = EXIT_CLOSED_PIPE if _stdout_closed() else code
    except (OSError, ValueError):
        pass
    if "numba" in sys.modules and os.environ.get("HBVPR_FAST_EXIT", "1") != "0":
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):  # a closed pipe: nothing left to write
                pass
        os._exit(code)
    sys.exit(code)


if __name__ == "__main__":  # pragma: no cover
    entry()
