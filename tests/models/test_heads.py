"""The authors' full-precision head vs a hand-written PyTorch transcription of their Keras head (copied weights)."""

from __future__ import annotations

import pytest
import torch
from torch import nn

import hbvpr
from hbvpr.errors import HbvprError
from hbvpr.models.heads import HeadSpec

KERAS_EPS = 1e-3


def _keras_bn(x, gamma, beta, mean, var, training, momentum):
    """Keras BatchNormalization on the last axis; returns (y, new moving mean) (Keras' update formula)."""
    axes = tuple(range(x.dim() - 1))
    if training:
        mu, sigma2 = x.mean(axes), x.var(axes, unbiased=False)
        new_mean = mean * momentum + mu * (1 - momentum)  # moving = moving * m + batch * (1 - m)
    else:
        mu, sigma2, new_mean = mean, var, mean
    return gamma * (x - mu) / torch.sqrt(sigma2 + KERAS_EPS) + beta, new_mean


def keras_head_reference(pool5_nhwc, w, training=False):
    """The authors' Keras head (``_fully_connected`` after ``bnf``) written out: NHWC pool5 -> logits, moving means.

    ``w``: Keras-layout weights: ``bnf``/``bn6``/``bn7``/``bn8`` = (gamma, beta, moving_mean, moving_var);
    ``fc6``/``fc7``/``fc8`` = (kernel [in, out], bias [out]). Flatten is Keras' (HWC order); ReLU after
    bn6 and bn7; the softmax of ``act_8`` is left to the loss, so this returns bn8's output.
    """
    x, m_bnf = _keras_bn(pool5_nhwc, *w["bnf"], training, momentum=0.9)
    x = x.reshape(x.shape[0], -1)
    moving = {"bnf": m_bnf}
    for layer, bn, relu in (("fc6", "bn6", True), ("fc7", "bn7", True), ("fc8", "bn8", False)):
        kernel, bias = w[layer]
        x, moving[bn] = _keras_bn(x @ kernel + bias, *w[bn], training, momentum=0.99)
        if relu:
            x = torch.relu(x)
    return x, moving


def _random_keras_weights(gen, classes):
    def bn(c):
        return (torch.rand(c, generator=gen) + 0.5, torch.randn(c, generator=gen) * 0.1,
                torch.randn(c, generator=gen) * 0.1, torch.rand(c, generator=gen) + 0.5)

    def dense(i, o):
        return torch.randn(i, o, generator=gen) / i ** 0.5, torch.randn(o, generator=gen) * 0.1

    return {"bnf": bn(256), "fc6": dense(9216, 256), "bn6": bn(256), "fc7": dense(256, 256), "bn7": bn(256),
            "fc8": dense(256, classes), "bn8": bn(classes)}


def _copy_into(head, w):
    """Copy Keras-layout weights into our head: kernels transposed, fc6's input axis from HWC to CHW order."""
    def set_bn(module, values):
        for tensor, value in zip((module.weight, module.bias, module.running_mean, module.running_var), values):
            tensor.data.copy_(value)

    with torch.no_grad():
        set_bn(head.pool5_bn, w["bnf"])
        kernel6 = w["fc6"][0].reshape(6, 6, 256, 256).permute(2, 0, 1, 3).reshape(9216, 256)  # HWC -> CHW rows
        for layer, kernel in ((head.fc6, kernel6), (head.fc7, w["fc7"][0]), (head.fc8, w["fc8"][0])):
            layer.weight.copy_(kernel.T)
        for layer, name in ((head.fc6, "fc6"), (head.fc7, "fc7"), (head.fc8, "fc8")):
            layer.bias.copy_(w[name][1])
        for module, name in ((head.bn6, "bn6"), (head.bn7, "bn7"), (head.bn8, "bn8")):
            set_bn(module, w[name])


def test_default_head_is_the_authors_full_precision_head():
    model = hbvpr.create_model("HB12-FN")
    head = model.head
    dense = [head.fc6, head.fc7, head.fc8]
    assert all(type(layer) is nn.Linear and layer.bias is not None for layer in dense)
    assert [(layer.in_features, layer.out_features) for layer in dense] == [(9216, 256), (256, 256), (256, 365)]
    assert [type(m).__name__ for m in head.children()] == [
        "BatchNorm2d", "Flatten", "Linear", "BatchNorm1d", "ReLU", "Linear", "BatchNorm1d", "ReLU",
        "Linear", "BatchNorm1d"]
    # Keras momentum 0.9 (bnf, conv part) -> PyTorch 0.1; Keras default 0.99 (head) -> 0.01; eps 1e-3 everywhere
    assert head.pool5_bn.momentum == 0.1 and model.bn2.momentum == 0.1 and model.first_stage.bn.momentum == 0.1
    assert (head.bn6.momentum, head.bn7.momentum, head.bn8.momentum) == (0.01, 0.01, 0.01)
    assert all(m.eps == 1e-3 for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm))
    # Keras Dense initialisers: Glorot-uniform kernel, zero bias
    bound = (6 / (9216 + 256)) ** 0.5
    assert head.fc6.weight.abs().max() <= bound and head.fc6.bias.abs().max() == 0
    assert hbvpr.create_model("FloppyNet").head.fc7.out_features == 256


@pytest.mark.parametrize("training", [False, True])
def test_head_matches_keras_reference_with_copied_weights(training):
    gen = torch.Generator().manual_seed(7)
    classes = 11
    w = _random_keras_weights(gen, classes)
    head = hbvpr.create_model("HB1-FN", num_classes=classes).head
    _copy_into(head, w)
    head.train(training)
    pool5_nhwc = torch.randn(32, 6, 6, 256, generator=gen) * 3
    with torch.no_grad():
        ours = head(pool5_nhwc.permute(0, 3, 1, 2).contiguous())
        ref, moving = keras_head_reference(pool5_nhwc, w, training)
    assert ours.shape == (32, classes)
    torch.testing.assert_close(ours, ref, rtol=1e-4, atol=1e-4)
    assert (ours - ref).abs().max() < 1e-3 * ref.abs().max()
    # running means follow Keras' moving-average update (momentum conversion)
    for module, name in ((head.pool5_bn, "bnf"), (head.bn6, "bn6"), (head.bn7, "bn7"), (head.bn8, "bn8")):
        torch.testing.assert_close(module.running_mean, moving[name], rtol=1e-5, atol=1e-6)


def test_binary_head_option_and_bad_specs():
    head = hbvpr.create_model("HB1-FN", num_classes=5, head=HeadSpec("binary", 64)).head
    assert type(head.fc6).__name__ == "BinaryDense" and head.fc6.out_features == 64 and head.fc8.out_features == 5
    assert not any(isinstance(m, nn.ReLU) for m in head.modules())
    assert hbvpr.create_model("FloppyNet", num_classes=3, head=HeadSpec(units=32)).classify(
        torch.rand(2, 3, 227, 227)).shape == (2, 3)
    with pytest.raises(HbvprError, match="head must be one of authors, binary"):
        HeadSpec("fancy")
    with pytest.raises(HbvprError, match="head units must be an integer"):
        HeadSpec("authors", 0)
