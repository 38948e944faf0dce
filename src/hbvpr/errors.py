"""The one exception type users see: every expected failure is an ``HbvprError``.

The CLI prints ``hbvpr: error: <message>`` and exits with status 2; it never shows a traceback
for an ``HbvprError``. Messages name the thing at fault (file, model, option).
"""


class HbvprError(Exception):
    """A user-facing error: bad input file, missing dataset, unsupported model, bad option."""


class ConfigError(HbvprError):
    """An invalid setting; the message names settings by their config field names (``batch_size``).

    ``fields``: the field names the message mentions. The CLI shows the same message with each field
    replaced by its command-line flag (``--batch-size``), see :meth:`render`.
    """

    def __init__(self, message: str, *fields: str):
        super().__init__(message)
        self.fields = fields

    def render(self, flags: dict[str, str]) -> str:
        """Return the message with every mentioned field ``name`` replaced by ``flags[name]`` when present."""
        import re

        text = str(self)
        for name in self.fields:
            if name in flags:
                text = re.sub(rf"(?<![\w-]){re.escape(name)}(?![\w-])", flags[name], text)
        return text


def did_you_mean(name: str, choices) -> str:
    """Return ``" (did you mean 'X'?)"`` for the closest of ``choices`` to ``name`` (difflib), else ``""``.

    Compared case-insensitively (``hb12fn`` finds ``HB12-FN``); cutoff 0.6 (``difflib.get_close_matches``).
    """
    import difflib

    by_lower = {str(c).lower(): str(c) for c in choices}
    close = difflib.get_close_matches(str(name).lower(), list(by_lower), n=1, cutoff=0.6)
    return f" (did you mean '{by_lower[close[0]]}'?)" if close else ""


def printable(value, limit: int = 80) -> str:
    """Return ``value`` as a short one-line string for an error message (escapes, cut at ``limit`` chars).

    For names read from untrusted files (tensor names, op names), so a message stays one readable line.
    """
    text = str(value)
    short = "".join(c if c.isprintable() else repr(c)[1:-1] for c in text[:limit])
    return short + ("..." if len(text) > limit else "")
