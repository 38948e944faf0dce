"""PyTorch networks (training time): HB{d}-FN, FloppyNet, the CNN references; complexity accounting.

``create_model(name)`` / ``list_models()`` / ``register_model(name, factory)`` live in
:mod:`hbvpr.models.registry`; ``model_complexity(model)`` in :mod:`hbvpr.models.complexity`.
Importing this package imports torch.
"""

from .registry import create_model, list_models, register_model

__all__ = ["create_model", "list_models", "register_model"]
