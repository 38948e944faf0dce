"""The network a training run starts from: ``config.model`` with a fresh head, or a ``config.init`` file's body.

``--init`` takes an LCE ``.tflite``, an engine ``.hbvpr`` file (both through the torch bridge) or a training
checkpoint; its architecture names the model when ``model`` is unset. Errors are ``ConfigError`` naming the
fields (``init``, ``model``), shown by the CLI with their flags.
"""

from __future__ import annotations

from pathlib import Path

from torch import nn

from ..errors import ConfigError, HbvprError
from .checkpoint import load_checkpoint
from .config import DEFAULT_MODEL, TrainConfig, head_spec

__all__ = ["build_model", "init_architecture"]


def _graph_model_name(graph) -> str:
    """Return the registry name of the architecture an engine graph encodes (HB{d}-FN or FloppyNet)."""
    first = graph.ops[0]
    if first.kind == "depthwise_conv2d":
        return f"HB{int(first.params['depth_multiplier'])}-FN"
    if first.kind == "conv2d":
        return "FloppyNet"
    raise HbvprError(f"model {graph.name}: cannot tell its architecture (first op {first.kind})")


def _init_state(path: Path) -> tuple[str | None, dict]:
    """Return (architecture name or None, body state_dict) of a ``--init`` source (.tflite/.hbvpr/.pt)."""
    suffix = path.suffix.lower()
    if not path.is_file():
        raise ConfigError(f"init file not found: {path}", "init")
    if suffix in (".tflite", ".hbvpr"):
        from ..formats.loader import read_model_graph
        from ..models.torch_bridge import graph_to_torch

        graph = read_model_graph(path)
        name = _graph_model_name(graph)
        return name, graph_to_torch(graph, name).state_dict()
    state = load_checkpoint(path)
    return state.get("model_name"), state["model"]


def init_architecture(path: str) -> str:
    """Return the registry name of the network in a ``--init`` file (.tflite / .hbvpr / checkpoint)."""
    name, _ = _init_state(Path(path))
    if not name:
        raise ConfigError(f"init {path} does not name its network; set model", "init", "model")
    return name


def build_model(config: TrainConfig, num_classes: int) -> tuple[nn.Module, str]:
    """Create ``config.model`` with a ``num_classes`` head; load the ``config.init`` body weights if set.

    The head (``head.*``, built per ``config.head``/``head_units``) is always freshly initialised; every
    other parameter/buffer must come from the init source. Returns (model, model name).
    """
    from ..models.registry import create_model

    init_name, init_body = (None, None)
    if config.init:
        init_name, init_body = _init_state(Path(config.init))
    name = config.model or init_name or DEFAULT_MODEL
    if init_name and config.model and config.model != init_name:
        raise ConfigError(f"init {config.init} holds a {init_name} network, but model is {config.model}", "init",
                          "model")
    model = create_model(name, num_classes=num_classes, head=head_spec(config))
    if init_body is not None:
        body = {k: v for k, v in init_body.items() if not k.startswith("head.")}
        expected = {k for k in model.state_dict() if not k.startswith("head.")}
        missing = sorted(expected - set(body))
        if missing:
            raise ConfigError(f"init {config.init} lacks weights for {', '.join(missing[:5])}", "init")
        try:
            model.load_state_dict(body, strict=False)
        except RuntimeError as exc:
            raise ConfigError(f"init {config.init} does not fit {name}: {str(exc).splitlines()[0]}", "init") from None
    return model, name
