"""Persistent place maps, search at scale and loop-closure decisions (no torch).

- ``map.Map``: the facade: places (``segments.SegmentStore``: codes, optional floats, metadata), model
  identity, threshold, search backend;
- ``store`` / ``persist``: the ``.hbmap`` file (versioned, checksummed, atomic appends, memory-mapped);
- ``backends``: the search-backend protocol and registry (exact, twostage, faiss-*, milvus);
  ``search``: the loop closer's causal sequence scores in numba (Hamming: ``vpr.hamming``);
- ``loop.LoopCloser``: one call per frame -> Event(status, id, score, latency_ms);
- ``truth``: ground truth of queries and loop runs (frame numbers, positions, files) and run scoring;
- ``calibrate``: replaying a traversal and storing the chosen threshold; ``query``: stream queries;
- ``config``: the settings of loop, calibrate, map build/query and ground truth (numpy-free; the CLI's
  options are generated from them); ``loop_settings``: the loop statuses;
- ``meta``: pose/GPS columns from CSV; ``distributed``: Ray Data map building.

Submodules are imported on use (``import hbvpr.maps`` loads neither numba nor faiss nor Ray).
"""

__all__: list[str] = []  # a namespace of submodules, each imported on use
