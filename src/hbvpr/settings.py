"""Settings dataclasses (``EvaluateConfig``, ``BenchmarkConfig``, ``StudyConfig``): field metadata, updates.

A settings field is declared once, with its default and its help text, by :func:`option`; the CLI
generates its options from these fields (``hbvpr.cli._options``), so defaults and their help text live
in one place. Metadata keys (all optional besides ``help``): ``flag`` (default ``--field-name``),
``short``, ``metavar``, ``type`` (argparse type; default: the default value's type), ``choices``,
``action`` (``"append"`` or ``"store_true"``; booleans default to ``store_true``), ``negate`` (the flag
sets the field to False, e.g. ``--no-cache`` for ``use_cache``), ``group`` (help section), ``cli``
(False: library only) and ``default_text`` (the "(default: ...)" wording when the value is not telling).
"""

from __future__ import annotations

import dataclasses

from .errors import ConfigError

__all__ = ["option", "updated"]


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
