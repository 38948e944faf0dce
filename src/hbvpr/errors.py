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
