"""The loop closer's statuses, importable without numpy or numba (``hbvpr loop --help``).

The settings and their defaults are the fields of ``maps.config.LoopRunConfig``.
"""

from .config import LoopRunConfig

STATUSES = ("loop", "new_place", "too_recent", "low_score", "inconsistent")
EXCLUDE_RECENT = LoopRunConfig.exclude_recent  # the field's default (declared there): newest places never candidates
STATUS_HELP = {  # one line per status, for ``hbvpr loop --help`` and its summary
    "loop": "the best candidate's score reaches the threshold: a loop closure",
    "new_place": "no candidate yet (no place old enough, or fewer than L frames seen); not a count of places",
    "too_recent": "only places among the newest --exclude-recent reach the threshold",
    "low_score": "no place reaches the threshold",
    "inconsistent": "(--sequence > 1) a single image reaches the threshold but no sequence score does",
}
