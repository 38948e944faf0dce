"""The sequence step's modes and defaults, importable without numba (``EvaluateConfig`` and ``vpr.sequence``)."""

SEQUENCE_MODES = ("causal", "centred")
DEFAULT_MODE = "causal"  # frames q-L+1..q only: usable online
DEFAULT_VELOCITIES = (1.0,)  # relative speeds searched: the traversals' own speed only
