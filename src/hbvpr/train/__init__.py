"""Training (PyTorch): Places365 data (``data``), settings (``config``), the loop with DDP (``loop``, ``ddp``),
checkpoints (``checkpoint``) and export to the engine / LCE formats (``export``). Imports torch."""

__all__: list[str] = []  # a namespace of submodules, each imported on use
