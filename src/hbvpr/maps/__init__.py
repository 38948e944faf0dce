"""Persistent place maps, search at scale and loop-closure decisions (no torch).

- ``map.Map``: places (sign-bit codes, optional floats, metadata), model identity, threshold, index;
- ``store`` / ``persist``: the ``.hbmap`` file (versioned, checksummed, atomic appends, memory-mapped);
- ``search``: exact Hamming top-k and causal sequence scores in numba; ``index``: faiss binary indexes;
- ``loop.LoopCloser``: one call per frame -> Event(status, id, score, latency_ms);
- ``truth``: ground truth of queries and loop runs (frame numbers, positions, files) and run scoring;
- ``calibrate``: replaying a traversal and storing the chosen threshold; ``query``: stream queries;
- ``loop_settings``: the loop statuses and the ``exclude_recent`` default;
- ``meta``: pose/GPS columns from CSV; ``distributed``: Ray Data map building.

Submodules are imported on use (``import hbvpr.maps`` loads neither numba nor faiss nor Ray).
"""

__all__: list[str] = []  # a namespace of submodules, each imported on use
