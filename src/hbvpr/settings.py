"""Settings dataclasses (``EvaluateConfig``, ``BenchmarkConfig``, ``StudyConfig``, ``TrainConfig``, ...): field
metadata, updates.

A settings field is declared once, with its default and its help text, by :func:`option`; the CLI
generates its options from these fields (``hbvpr.cli._options``), so defaults and their help text live
in one place. Metadata keys (all optional besides ``help``): ``flag`` (default ``--field-name``),
``short``, ``metavar``, ``type`` (argparse type; default: the default value's type), ``choices`` (or a function
returning them when the parser is built, for a registry that can grow),
``action`` (``"append"``, ``"store_true"`` or ``"boolean_optional"`` for ``--flag``/``--no-flag``; booleans
default to ``store_true``), ``negate`` (the flag
sets the field to False, e.g. ``--no-cache`` for ``use_cache``), ``group`` (help section), ``exclusive``
(a key: the fields sharing it form one mutually exclusive group), ``cli``
(False: library only), ``positional`` (a positional argument, named by its ``metavar``), ``required``, ``aliases`` (old flag spellings: accepted, hidden from ``--help``) and
``default_text`` (the "(default: ...)" wording when the value is not telling).
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from .errors import ConfigError

__all__ = ["int_list", "name_list", "option", "split_list", "updated"]


def option(default, help: str, **meta):  # noqa: A002 - the argparse name
    """Return a dataclass field with ``default`` and the CLI metadata (module docstring)."""
    return dataclasses.field(default=default, metadata={"help": help, **meta})


def updated(config, values: dict, what: str):
    """Return ``config`` with ``values`` (field name -> value) replaced; unknown names raise ConfigError."""
    known = [f.name for f in dataclasses.fields(config)]
    unknown = [name for name in values if name not in known]
    if unknown:
        raise ConfigError(f"unknown {what} setting {unknown[0]!r} (known: {', '.join(known)})")
    return dataclasses.replace(config, **values) if values else config


def split_list(values) -> list:
    """Return a flat list from None, one value, or a list/tuple; strings split at commas ("a,b" -> a, b).

    Non-string items (paths, describer objects) are kept as they are; empty names are dropped.
    """
    if values is None:
        return []
    if isinstance(values, (str, Path)) or not isinstance(values, (list, tuple)):
        values = [values]
    out = []
    for v in values:
        if isinstance(v, str):
            out.extend(s.strip() for s in v.split(",") if s.strip())
        elif isinstance(v, (list, tuple)):
            out.extend(split_list(v))
        else:
            out.append(v)
    return out


def name_list(text: str) -> tuple[str, ...]:
    """Parse "a,b" into ("a", "b") (an argparse type)."""
    return tuple(split_list(text))


def int_list(text: str) -> tuple[int, ...]:
    """Parse "1,2,4" into (1, 2, 4) (an argparse type): positive integers only."""
    try:
        values = tuple(int(v) for v in split_list(text))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not values or any(v < 1 for v in values):
        raise argparse.ArgumentTypeError(f"expected positive integers, got {text!r}")
    return values
