"""Describers (images -> descriptors) and the method registry.

- :mod:`.base`: the one describer protocol (``Describer``, ``BaseDescriber``, the declared optional hooks);
- :mod:`.registry`: method name -> describer factory (``METHODS``, ``get_describer``, ``list_methods``,
  ``method_kind``);
- one module per describer: :mod:`.engine` (the BNNs on the bit-packed engine), :mod:`.hog` (OpenCV HOG,
  ``HOG``/``HOG-vprbench``), :mod:`.cohog` (CoHOG with its region matcher, ``CoHOG``/``CoHOG-vprbench``), :mod:`.seqslam` (SeqSLAM's patch-normalised thumbnails, SAD matcher and
  its own sequence step, ``SeqSLAM``).
  The CNN references (VGG16, AlexNet, CALC) need torch: :mod:`hbvpr.models.reference_describers`, reached
  by the registry by module name only.

Importing this package loads neither numba, OpenCV nor torch (the describer modules are imported on use).
"""

from __future__ import annotations

from .base import HOOKS, BaseDescriber, Describer, check_describer
from .registry import METHODS, MethodSpec, applicable_options, get_describer, list_methods, method_kind

__all__ = ["HOOKS", "METHODS", "BaseDescriber", "Describer", "MethodSpec", "applicable_options", "check_describer",
           "get_describer", "list_methods", "method_kind"]
