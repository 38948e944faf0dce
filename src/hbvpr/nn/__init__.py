"""PyTorch building blocks of the HB-DS networks (training time): quantizers, binary layers, HB-DS.

Importing this package imports torch; the inference engine (``hbvpr.engine``) never does.
"""

from .layers import (BN_EPS, BN_MOMENTUM, HBDS, HEAD_BN_MOMENTUM, BinaryConv2d, BinaryDense,
                     clip_latent_weights, keras_bn_momentum, same_padding)
from .quantizers import get_quantizer, list_quantizers, register_quantizer, ste_sign

__all__ = ["BN_EPS", "BN_MOMENTUM", "HEAD_BN_MOMENTUM", "HBDS", "BinaryConv2d", "BinaryDense",
           "clip_latent_weights", "keras_bn_momentum", "same_padding", "get_quantizer", "list_quantizers",
           "register_quantizer", "ste_sign"]
