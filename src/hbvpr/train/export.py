"""Export a trained checkpoint (or convert a model file) to the engine's ``.hbvpr`` or an LCE ``.tflite``.

Sources: a training checkpoint (``.pt``, e.g. ``runs/x/best.pt``: the descriptor network up to ``pool5``
in eval mode, i.e. with the running batch-norm statistics; the classification head is dropped), an LCE
``.tflite`` or an ``.hbvpr`` file. Targets: ``engine`` (``formats.hbvpr_file.write_hbvpr``) or ``tflite``
(``formats.tflite_write.write_tflite``, runnable by LCE's ARM runtime).
"""

from __future__ import annotations

from pathlib import Path

from ..errors import ConfigError, HbvprError
from .config import EXPORT_FORMATS as FORMATS
from .config import ExportConfig
_OLD_HEAD_NAMES = {"bn_fc7": "bn6", "bn_fc8": "bn7", "out_bn": "bn8"}  # binary head before the authors' head


def _renamed_old_head(weights: dict) -> dict:
    """Return ``weights`` with the old binary head's batch-norm names (``head.bn_fc7`` ...) renamed."""
    renamed = {}
    for key, value in weights.items():
        parts = key.split(".")
        if parts[0] == "head" and len(parts) > 2:
            parts[1] = _OLD_HEAD_NAMES.get(parts[1], parts[1])
        renamed[".".join(parts)] = value
    return renamed


def checkpoint_to_torch(path: str | Path):
    """Return the eval-mode torch network stored in a training checkpoint (head included)."""
    from ..models.registry import create_model
    from .checkpoint import load_checkpoint
    from .config import head_spec

    state = load_checkpoint(path)
    name = state.get("model_name")
    if not name:
        raise HbvprError(f"checkpoint {path} does not name its model")
    num_classes = state.get("num_classes")
    config = state.get("config") if isinstance(state.get("config"), dict) else {}
    model = create_model(name, num_classes=num_classes, head=head_spec(config))
    weights = state["model"] if "head" in config else _renamed_old_head(state["model"])
    try:
        model.load_state_dict(weights)
    except RuntimeError as exc:
        raise HbvprError(f"checkpoint {path} does not fit {name}: {str(exc).splitlines()[0]}") from None
    return model.eval()


def load_graph(source: str | Path):
    """Return the ``EngineGraph`` of a checkpoint (``.pt``), ``.tflite`` or ``.hbvpr`` file."""
    source = Path(source)
    if not source.is_file():
        raise HbvprError(f"model file not found: {source}")
    suffix = source.suffix.lower()
    if suffix == ".tflite":
        from ..formats.tflite_read import read_tflite

        return read_tflite(source)
    if suffix == ".hbvpr":
        from ..formats.hbvpr_file import read_hbvpr

        return read_hbvpr(source)
    from ..models.torch_bridge import torch_to_graph

    return torch_to_graph(checkpoint_to_torch(source))


def export_model(source: str | Path, output: str | Path, fmt: str | None = None) -> Path:
    """Write ``source`` (checkpoint / .tflite / .hbvpr) as ``fmt`` ("engine" | "tflite"; default from the
    output suffix) to ``output``; return the path written (the settings of :class:`ExportConfig`)."""
    return run_export(ExportConfig(str(source), str(output), fmt))


def run_export(config: ExportConfig) -> Path:
    """Write ``config.source`` as ``config.output`` in its format; return the path written."""
    fmt = config.resolved_format()
    source, output = config.source, Path(config.output)
    if not output.parent.is_dir():
        raise ConfigError(f"output folder does not exist: {output.parent}", "output")
    graph = load_graph(source)
    if fmt == "engine":
        from ..formats.hbvpr_file import write_hbvpr

        write_hbvpr(graph, output)
    else:
        from ..formats.tflite_write import write_tflite

        write_tflite(graph, output)
    return output
