"""Registry: every registered model builds and maps [N, *input_shape] -> [N, *output_shape]."""

import pytest
import torch

import hbvpr
from hbvpr.errors import HbvprError
from hbvpr.models import register_model
from hbvpr.catalog import is_bnn_family

PAPER = ["HB1-FN", "HB4-FN", "HB8-FN", "HB12-FN", "HB24-FN", "HB48-FN", "FloppyNet"]


def test_list_models_starts_with_the_paper_seven():
    assert hbvpr.list_models()[:7] == PAPER


@pytest.mark.parametrize("name", hbvpr.list_models())
def test_forward_shape_of_every_registered_model(name):
    torch.manual_seed(0)
    model = hbvpr.create_model(name).eval()
    shape = tuple(model.input_shape)
    with torch.no_grad():
        y = model(torch.rand(2, *shape))
    assert tuple(y.shape) == (2, *model.output_shape)
    assert torch.isfinite(y).all()


def test_bnn_family_shapes_and_head():
    model = hbvpr.create_model("HB12-FN")
    assert model.input_shape == (3, 227, 227) and model.output_shape == (256, 6, 6)
    x = torch.rand(2, 3, 227, 227)
    assert model(x).shape == (2, 256, 6, 6)
    assert model.classify(x).shape == (2, 365)
    assert hbvpr.create_model("FloppyNet", num_classes=10).classify(x).shape == (2, 10)
    bare = hbvpr.create_model("HB2-FN", num_classes=None)
    assert bare.head is None and bare(x).shape == (2, 256, 6, 6)
    with pytest.raises(HbvprError, match="no classification head"):
        bare.classify(x)


def test_pool5_values_are_even_integers_in_range():
    model = hbvpr.create_model("HB4-FN").eval()
    with torch.no_grad():
        y = model(torch.rand(1, 3, 227, 227))
    assert torch.equal(y, torch.round(y)) and torch.all(y % 2 == 0)
    assert y.abs().max() <= 256 * 9


@pytest.mark.parametrize("name", ["HB1-FN", "HB12-FN", "FloppyNet"])
def test_gradients_reach_every_parameter(name):
    torch.manual_seed(1)
    model = hbvpr.create_model(name, num_classes=7).train()
    logits = model.classify(torch.rand(3, 3, 227, 227))
    torch.nn.functional.cross_entropy(logits, torch.tensor([0, 3, 6])).backward()
    for pname, param in model.named_parameters():
        assert param.grad is not None, pname
        assert torch.isfinite(param.grad).all(), pname
        assert param.grad.abs().sum() > 0, pname


def test_any_depth_multiplier_and_bad_names():
    assert hbvpr.create_model("HB6-FN").first_stage.depthwise.out_channels == 18
    assert is_bnn_family("HB6-FN") and is_bnn_family("FloppyNet") and not is_bnn_family("HB-FN")
    with pytest.raises(HbvprError, match="unknown model 'HB12FN'"):
        hbvpr.create_model("HB12FN")
    with pytest.raises(HbvprError, match="depth multiplier"):
        hbvpr.create_model("HB0-FN")
    with pytest.raises(HbvprError, match="num_classes"):
        hbvpr.create_model("HB1-FN", num_classes=0)


def test_register_model_rules():
    def factory():
        return hbvpr.create_model("HB1-FN", num_classes=None)

    register_model("test-registry-dummy", factory)
    register_model("test-registry-dummy", factory)  # idempotent for the same factory
    assert "test-registry-dummy" in hbvpr.list_models()
    assert hbvpr.create_model("test-registry-dummy").name == "HB1-FN"
    with pytest.raises(HbvprError, match="already registered"):
        register_model("test-registry-dummy", lambda: None)
    with pytest.raises(HbvprError, match="reserved"):
        register_model("HB3-FN", factory)
