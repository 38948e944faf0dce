"""Generate argparse options from a settings dataclass (``hbvpr.settings.option`` fields), and back.

One place for each setting: its default and help text are the dataclass field's (``action="boolean_optional"``
gives ``--flag``/``--no-flag``, ``positional``/``required`` a required argument); the help shows the default as ``(default: X)`` and other settings named ``{field}`` in a help text as their flags. Every generated option has ``default=None`` on the command line, so "not
given" keeps the dataclass default (or a value from a file/checkpoint). ``config_flags`` (field -> flag)
is stored in the parsed namespace, so ``hbvpr.cli.main`` shows a ConfigError with the flags, and so are the
``config_classes`` the options came from (``tests/test_settings_once.py`` checks each option against its field).
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import sys

__all__ = ["add_config_options", "add_config_parser", "config_from_args", "flag_of", "library_default",
           "log_to_stderr"]


def flag_of(field: dataclasses.Field) -> str:
    """Return the long command-line flag of a settings field (``--batch-size`` for ``batch_size``).

    A ``positional`` field has no flag: its metavar (e.g. ``CHECKPOINT``) names it in messages.
    """
    if field.metadata.get("positional"):
        return field.metadata.get("metavar") or field.name.upper()
    return field.metadata.get("flag") or "--" + field.name.replace("_", "-")


def _with_flags(text: str, flags: dict[str, str]) -> str:
    """Return ``text`` with ``{field}`` references replaced by their flags and ``%`` escaped for argparse."""
    return re.sub(r"\{(\w+)\}", lambda m: flags.get(m.group(1), m.group(0)), text).replace("%", "%%")


def _help(field: dataclasses.Field, flags: dict[str, str]) -> str:
    """Return the help text: ``{other_field}`` references become flags, then ``(default: X)``."""
    meta = field.metadata
    text = _with_flags(meta["help"], flags)
    shown = meta.get("default_text")
    if shown is not None:
        shown = _with_flags(shown, flags)
    elif meta.get("action") == "boolean_optional":  # --flag / --no-flag
        shown = "on" if field.default else "off"
    elif not meta.get("negate") and field.default is not None and field.default is not False \
            and field.default not in ((), ""):
        default = field.default
        shown = ",".join(map(str, default)) if isinstance(default, (tuple, list)) else str(default)
    return f"{text} (default: {shown})" if shown is not None else text


def _argparse_kwargs(field: dataclasses.Field, flags: dict[str, str]) -> dict:
    meta = field.metadata
    kwargs = {"dest": field.name, "default": None, "help": _help(field, flags)}
    action = meta.get("action")
    if meta.get("negate"):
        kwargs.update(action="store_const", const=not field.default)
    elif action == "boolean_optional":
        kwargs.update(action=argparse.BooleanOptionalAction)
    elif action == "store_true" or (action is None and isinstance(field.default, bool)):
        kwargs.update(action="store_const", const=True)
    else:
        if action is not None:
            kwargs["action"] = action
        kind = meta.get("type") or (type(field.default) if field.default not in (None, ()) else str)
        if kind is not str or "type" in meta:
            kwargs["type"] = kind
        for key in ("metavar", "choices"):
            if key in meta:
                kwargs[key] = meta[key]
        if callable(kwargs.get("choices")):  # a registry read when the parser is built (e.g. backend names)
            kwargs["choices"] = list(kwargs["choices"]())
    return kwargs


def add_config_options(parser: argparse.ArgumentParser, config_cls, *, exclude: tuple[str, ...] = (),
                       only: tuple[str, ...] | None = None, title: str | None = None,
                       choose_one: bool = False) -> dict:
    """Add one option per CLI field of ``config_cls`` to ``parser``; return the argument groups by title.

    ``exclude``: fields left out; ``only``: just these fields. Fields with a ``group`` (or every field, given
    ``title``) go into an argument group of that title (created in first-use order); fields with the same
    ``exclusive`` key into one mutually exclusive group, which must be given when ``choose_one``.
    """
    groups: dict[str, argparse._ArgumentGroup] = {}
    exclusive: dict[str, argparse._MutuallyExclusiveGroup] = {}
    fields = [f for f in dataclasses.fields(config_cls)
              if "help" in f.metadata and f.metadata.get("cli") is not False and f.name not in exclude
              and (only is None or f.name in only)]
    flags = {f.name: flag_of(f) for f in fields}
    for field in fields:
        meta = field.metadata
        section = title or meta.get("group")
        if section is not None and section not in groups:
            groups[section] = parser.add_argument_group(section)
        target = parser if section is None else groups[section]
        if meta.get("exclusive") is not None:
            if meta["exclusive"] not in exclusive:
                exclusive[meta["exclusive"]] = target.add_mutually_exclusive_group(required=choose_one)
            target = exclusive[meta["exclusive"]]
        names = [flags[field.name]] + ([meta["short"]] if "short" in meta else [])
        kwargs = _argparse_kwargs(field, flags)
        if meta.get("positional"):  # a required positional argument (no dest keyword: its name is the dest)
            names = [kwargs.pop("dest")]
            kwargs.pop("default")
        elif meta.get("required"):
            kwargs["required"] = True
        target.add_argument(*names, **kwargs)
        if meta.get("aliases"):  # old spellings, accepted but not shown (one release)
            target.add_argument(*meta["aliases"], **{**kwargs, "help": argparse.SUPPRESS})
    known = parser.get_default("config_flags") or {}
    classes = parser.get_default("config_classes") or ()
    parser.set_defaults(config_flags={**known, **flags}, config_classes=(*classes, config_cls))
    return groups


def config_from_args(config_cls, args: argparse.Namespace, base=None, **fixed):
    """Return ``base`` (default ``config_cls()``) with every option given on the command line, and ``fixed``."""
    values = {}
    for field in dataclasses.fields(config_cls):
        value = getattr(args, field.name, None)
        if value is not None and field.name in (args.config_flags or {}):
            values[field.name] = tuple(value) if isinstance(value, list) else value
    base = base if base is not None else config_cls()
    return dataclasses.replace(base, **values, **fixed)



def add_config_parser(sub, name: str, config_cls, *, help: str, description: str):  # noqa: A002 - argparse's
    """Return the subcommand parser ``name`` with one option per field of ``config_cls`` (func set by the caller)."""
    parser = sub.add_parser(name, help=help, description=description)
    add_config_options(parser, config_cls)
    return parser


def library_default(function, name: str):
    """Return the default of parameter ``name`` of a library ``function`` (shown in help: declared there only)."""
    import inspect

    return inspect.signature(function).parameters[name].default


def log_to_stderr(line: str) -> None:
    """Print one progress line to stderr at once (the ``log`` callback of the long-running commands)."""
    print(line, file=sys.stderr, flush=True)


def add_fetch_arguments(fetch, names_help: str, upstream: str = "") -> None:
    """Add the arguments every ``fetch`` subcommand takes: NAME..., ``--from DIR|URL``, ``--quiet``.

    ``upstream`` (e.g. " (default: ...)") is appended to the ``--from`` help.
    """
    from ..downloads import MIRROR_ENV, MIRROR_LAYOUT

    fetch.add_argument("names", nargs="*", metavar="NAME", help=names_help)
    fetch.add_argument("--from", dest="mirror", metavar="DIR|URL",
                       help=f"a mirror root (the same as ${MIRROR_ENV}), a folder or an http(s):// URL holding "
                            f"{MIRROR_LAYOUT}{upstream}")
    fetch.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
