"""CNN references: architectures (shapes, parameter counts, torchvision keys), weight files (incl. .caffemodel), describers."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import hbvpr
from hbvpr.errors import HbvprError
from hbvpr.fileio import sha256_file
from hbvpr.models import reference_describers as rd
from hbvpr.models import references as refs


def test_calc_descriptor_is_1064_with_ceil_mode_and_936_without():
    x = torch.rand(2, 1, 120, 160)
    ceil = refs.CalcEncoder(ceil_mode=True).eval()
    floor = refs.CalcEncoder(ceil_mode=False).eval()
    with torch.no_grad():
        assert tuple(ceil(x).shape) == (2, 4, 14, 19) == (2, *ceil.output_shape)
        assert tuple(floor(x).shape) == (2, 4, 13, 18) == (2, *floor.output_shape)
    assert np.prod(ceil.output_shape) == 1064 and np.prod(floor.output_shape) == 936


def test_parameter_counts_and_torchvision_keys():
    counts = {"VGG16": 14_714_688, "AlexNet": 2_469_696, "CALC": 137_476}  # CALC: spec section 5.1
    for name, count in counts.items():
        model = hbvpr.create_model(name)
        assert sum(p.numel() for p in model.parameters()) == count, name
    vgg_convs = [0, 2, 5, 7, 10, 12, 14, 17, 19, 21, 24, 26, 28]
    vgg = list(refs.vgg16_features().state_dict())
    assert vgg == [f"features.{i}.{k}" for i in vgg_convs for k in ("weight", "bias")]
    alex = refs.alexnet_features().state_dict()
    assert list(alex) == [f"features.{i}.{k}" for i in (0, 3, 6, 8, 10) for k in ("weight", "bias")]
    assert tuple(alex["features.0.weight"].shape) == (64, 3, 11, 11)
    assert list(refs.calc_encoder().state_dict()) == [f"conv{i}.{k}" for i in (1, 2, 3) for k in ("weight", "bias")]


def test_layers_and_output_shapes_at_224():
    with torch.no_grad():
        alex = refs.alexnet_features("pool5").eval()
        assert alex(torch.rand(1, 3, 224, 224)).shape == (1, 256, 6, 6)
        conv5 = refs.alexnet_features("conv5").eval()
        assert conv5(torch.rand(1, 3, 224, 224)).shape == (1, 256, 13, 13)
    assert refs.vgg16_features("conv5_3").output_shape == (512, 14, 14)
    assert refs.vgg16_features("pool5").output_shape == (512, 7, 7)
    with pytest.raises(HbvprError, match="unknown VGG16 descriptor layer 'fc7'"):
        refs.vgg16_features("fc7")


def test_lrn_is_caffe_across_channel_lrn():
    # Caffe: b_c = a_c / (1 + alpha/n * sum_{|c'-c| <= 2} a_c'^2) ** beta, zero outside the channels.
    a = torch.rand(1, 7, 3, 3, dtype=torch.float64) * 20
    want = torch.empty_like(a)
    for c in range(7):
        window = a[:, max(0, c - 2):min(7, c + 3)]
        want[:, c] = a[:, c] / (1 + 1e-4 / 5 * (window ** 2).sum(dim=1)) ** 0.75
    got = refs.CalcEncoder().norm1(a)
    torch.testing.assert_close(got, want, rtol=1e-12, atol=0)


def test_no_weights_refuses_unless_random_is_allowed():
    for name in refs.ARCHS:
        with pytest.raises(HbvprError, match="needs real weights"):
            rd.create_describer(name)
    describer = rd.create_describer("calc", allow_random_weights=True)
    assert describer.name == "CALC" and describer.kind == "CNN" and describer.random_weights
    assert describer.cache_key()["weights_sha256"] == "random-seed-0"
    with pytest.raises(HbvprError, match="unknown reference CNN 'ResNet'"):
        rd.create_describer("ResNet")


def _random_state(model: torch.nn.Module, seed: int) -> dict:
    gen = torch.Generator().manual_seed(seed)
    return {k: torch.randn(v.shape, generator=gen) * 0.05 for k, v in model.state_dict().items()}


def test_weights_round_trip_from_a_places365_style_checkpoint(tmp_path):
    state = _random_state(refs.alexnet_features(), 7)
    wrapped = {"state_dict": {f"module.{k}": v for k, v in state.items()}, "epoch": 90}
    wrapped["state_dict"]["module.classifier.6.weight"] = torch.zeros(365, 4096)  # ignored
    path = tmp_path / "alexnet_places365.pth.tar"
    torch.save(wrapped, path)
    describer = rd.create_describer("AlexNet", weights=path)
    assert not describer.random_weights
    for key, value in describer.network.state_dict().items():
        torch.testing.assert_close(value, state[key], rtol=0, atol=0)
    assert describer.cache_key()["weights_sha256"] == sha256_file(path)

    rgb = np.random.default_rng(0).integers(0, 256, (100, 180, 3), dtype=np.uint8)
    x = describer.prepare(rgb)
    assert x.shape == (3, 224, 224) and x.dtype == np.float32 and 0 <= x.min() and x.max() <= 1
    got = describer.describe(x[None])
    mean = torch.tensor(refs.IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(refs.IMAGENET_STD).view(1, 3, 1, 1)
    manual = refs.alexnet_features()
    manual.load_state_dict(state)
    with torch.no_grad():
        want = manual.features((torch.from_numpy(x[None]) - mean) / std).reshape(1, -1)
    want = (want / want.norm()).numpy()
    assert got.shape == (1, 9216) and got.dtype == np.float32
    np.testing.assert_allclose(got, want, atol=1e-6)


def test_calc_describer_preprocessing_and_unit_norm(tmp_path):
    path = tmp_path / "calc_encoder.pt"
    torch.save(_random_state(refs.calc_encoder(), 3), path)
    describer = rd.create_describer("CALC", weights=path)
    # two grey levels: equalizeHist stretches them to 0 and 255, so the 160x120 input spans [0, 1]
    rgb = np.full((240, 320, 3), 100, np.uint8)
    rgb[:, 160:] = 110
    x = describer.prepare(rgb)
    assert x.shape == (1, 120, 160) and x.dtype == np.float32
    assert x[:, :, :70].max() == 0.0 and x[:, :, 90:].min() == 1.0
    desc = describer.describe(np.stack([x, x]))
    assert desc.shape == (2, 1064)
    np.testing.assert_allclose(np.linalg.norm(desc, axis=1), 1.0, atol=1e-6)


def test_bad_weight_files_name_the_file_and_key(tmp_path):
    missing = tmp_path / "nope.pth"
    with pytest.raises(HbvprError, match="CALC weights file not found: .*nope.pth"):
        rd.create_describer("CALC", weights=missing)
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"this is not a checkpoint")
    with pytest.raises(HbvprError, match="cannot read VGG16 weights file .*garbage.pth"):
        rd.create_describer("VGG16", weights=garbage)
    state = _random_state(refs.calc_encoder(), 1)
    del state["conv2.bias"]
    partial = tmp_path / "partial.pt"
    torch.save(state, partial)
    with pytest.raises(HbvprError, match="partial.pt has no key 'conv2.bias'"):
        rd.create_describer("CALC", weights=partial)
    state = _random_state(refs.calc_encoder(), 1)
    state["conv3.weight"] = torch.zeros(8, 128, 3, 3)
    wrong = tmp_path / "wrong.pt"
    torch.save(state, wrong)
    shapes = r"wrong.pt: key 'conv3.weight' has shape \(8, 128, 3, 3\), expected \(4, 128, 3, 3\)"
    with pytest.raises(HbvprError, match=shapes):
        rd.create_describer("CALC", weights=wrong)
    listed = tmp_path / "list.pt"
    torch.save([1, 2, 3], listed)
    with pytest.raises(HbvprError, match="holds a list, not a state dict"):
        rd.create_describer("AlexNet", weights=listed)


def test_vgg16_describer_with_random_weights():
    describer = rd.create_describer("VGG16", allow_random_weights=True)
    rgb = np.random.default_rng(1).integers(0, 256, (60, 80, 3), dtype=np.uint8)
    desc = describer.describe(describer.prepare(rgb)[None])
    assert desc.shape == (1, 25088) and describer.descriptor_dim == 25088
    assert np.linalg.norm(desc) == pytest.approx(1.0, abs=1e-5)
    with pytest.raises(HbvprError, match="\\[N, 3, 224, 224\\]"):
        describer.describe(np.zeros((1, 3, 227, 227), np.float32))


# --- a hand-written protobuf encoder, independent of the reader, to build small .caffemodel files ---
def _varint(value: int) -> bytes:
    out = bytearray()
    while True:
        byte = value & 0x7F
        value >>= 7
        out.append(byte | (0x80 if value else 0))
        if not value:
            return bytes(out)


def _field(number: int, payload: bytes) -> bytes:
    return _varint(number << 3 | 2) + _varint(len(payload)) + payload


def _int_field(number: int, value: int) -> bytes:
    return _varint(number << 3) + _varint(value)


def _blob(array: np.ndarray, legacy: bool) -> bytes:
    data = array.astype("<f4")
    if legacy:  # num/channels/height/width, unpacked floats (old Caffe writers)
        dims = [1] * (4 - array.ndim) + list(array.shape)
        head = b"".join(_int_field(f, d) for f, d in zip((1, 2, 3, 4), dims))
        return head + b"".join(_varint(5 << 3 | 5) + v.tobytes() for v in data.reshape(-1))
    shape = _field(1, b"".join(_varint(d) for d in array.shape))
    return _field(7, shape) + _field(5, data.tobytes())


def _caffemodel(state: dict, v1: bool = False, legacy_blobs: bool = False) -> bytes:
    layers = []
    fc4 = {"weight": np.ones((3, 2), np.float32), "bias": np.zeros(3, np.float32)}
    names = [("data", None), ("conv1", "conv1"), ("relu1", None), ("conv2", "conv2"), ("conv3", "conv3"), ("fc4", fc4)]
    for name, source in names:
        if isinstance(source, str):
            blobs = [state[f"{source}.weight"].numpy(), state[f"{source}.bias"].numpy()]
        elif source is not None:
            blobs = [source["weight"], source["bias"]]
        else:
            blobs = []
        encoded = b"".join(_field(6 if v1 else 7, _blob(b, legacy_blobs)) for b in blobs)
        body = _field(4 if v1 else 1, name.encode()) + (b"" if v1 else _field(2, b"Convolution")) + encoded
        layers.append(_field(2 if v1 else 100, body))
    return _field(1, b"CALC") + b"".join(layers)


@pytest.mark.parametrize("v1,legacy_blobs", [(False, False), (True, True)])
def test_calc_weights_from_a_caffemodel(tmp_path, v1, legacy_blobs):
    state = _random_state(refs.calc_encoder(), 11)
    path = tmp_path / "calc.caffemodel"
    path.write_bytes(_caffemodel(state, v1=v1, legacy_blobs=legacy_blobs))
    describer = rd.create_describer("CALC", weights=path)
    for key, value in describer.network.state_dict().items():
        torch.testing.assert_close(value, state[key], rtol=0, atol=0)
    assert describer.cache_key()["weights_sha256"] == sha256_file(path)


def test_bad_caffemodels_raise_hbvpr_errors(tmp_path):
    state = _random_state(refs.calc_encoder(), 11)
    good = _caffemodel(state)
    truncated = tmp_path / "cut.caffemodel"
    truncated.write_bytes(good[: len(good) // 2])
    with pytest.raises(HbvprError, match="cut.caffemodel is not a readable Caffe model"):
        rd.create_describer("CALC", weights=truncated)
    one_blob = tmp_path / "oneblob.caffemodel"  # conv1 with a single blob, no other layers
    one_blob.write_bytes(_field(1, b"x") + _field(100, _field(1, b"conv1") + _field(7, _blob(np.ones(3), False))))
    with pytest.raises(HbvprError, match="has no layer 'conv1' with weight and bias"):
        rd.create_describer("CALC", weights=one_blob)
    with pytest.raises(HbvprError, match="read for CALC only"):
        rd.create_describer("VGG16", weights=truncated)
