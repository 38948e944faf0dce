"""The one exception type users see: every expected failure is an ``HbvprError``.

The CLI prints ``hbvpr: error: <message>`` and exits with status 2; it never shows a traceback
for an ``HbvprError``. Messages name the thing at fault (file, model, option).
"""


class HbvprError(Exception):
    """A user-facing error: bad input file, missing dataset, unsupported model, bad option."""
