"""Complexity accounting: the paper's Table II first-stage figures, per-layer rules, the CLI JSON."""

import json

import pytest

from hbvpr.cli import main
from hbvpr.models.complexity import complexity_of, format_millions
from hbvpr.models.heads import HeadSpec

# Ferrarini et al., IROS 2022, Table II: params 32-bit, params 1-bit, MAC 32-bit (M), MAC 1-bit (M)
TABLE_II = {
    "HB1-FN": (372, 288, "1.1", "0.9"),
    "HB4-FN": (1488, 1152, "4.4", "3.5"),
    "HB8-FN": (2976, 2304, "8.8", "7.0"),
    "HB12-FN": (4464, 3456, "13.2", "10.5"),
    "HB24-FN": (8928, 6912, "26.4", "20.9"),
    "HB48-FN": (17856, 13824, "52.7", "41.8"),
    "FloppyNet": (34848, 0, "105.4", "0.0"),
}


@pytest.mark.parametrize("name", list(TABLE_II))
def test_first_stage_reproduces_table_ii(name):
    first = complexity_of(name).first_stage
    got = (first["params_32"], first["params_1"], format_millions(first["macs_32"]),
           format_millions(first["macs_1"]))
    assert got == TABLE_II[name]


def test_hb12_layers_hand_counted():
    result = complexity_of("HB12-FN")
    layers = {layer.name: layer for layer in result.layers}
    assert [layer.name for layer in result.layers] == [
        "first_stage.depthwise", "first_stage.bn", "first_stage.pointwise", "pool1", "bn2", "conv2",
        "pool2", "bn3", "conv3", "pool5"]
    assert layers["first_stage.depthwise"].kind == "depthwise_conv2d"
    assert layers["first_stage.depthwise"].macs_32 == 55 * 55 * 36 * 11 * 11
    assert layers["first_stage.pointwise"].kind == "bconv2d"
    assert layers["conv2"].params_1 == 256 * 96 * 25
    assert layers["conv2"].macs_1 == 27 * 27 * 256 * 96 * 25
    assert layers["conv3"].macs_1 == 13 * 13 * 256 * 256 * 9
    assert layers["bn3"].params_32 == 3 * 256 and layers["bn3"].macs_32 == 0
    assert layers["pool5"].output_shape == [256, 6, 6]
    assert result.total["params_1"] == 36 * 96 + 256 * 96 * 25 + 256 * 256 * 9
    assert result.total["params_32"] == 36 * 121 + 3 * (36 + 96 + 256)


def test_floppynet_first_layer_binary_weights_count_as_32_bit():
    layer = complexity_of("FloppyNet").layers[0]
    assert (layer.name, layer.kind, layer.params_32, layer.params_1) == ("first_stage", "conv2d", 34848, 0)


def test_head_only_with_flag():
    without = complexity_of("HB1-FN")
    with_head = complexity_of("HB1-FN", include_head=True)
    assert not any(layer.name.startswith("head.") for layer in without.layers)
    layers = {layer.name: layer for layer in with_head.layers}
    # the authors' head: float dense layers with bias (32-bit), BN = 3 values per channel, ReLU free
    assert (layers["head.fc6"].kind, layers["head.fc6"].params_32, layers["head.fc6"].macs_32,
            layers["head.fc6"].params_1) == ("dense", 9216 * 256 + 256, 9216 * 256, 0)
    assert (layers["head.fc7"].params_32, layers["head.fc7"].macs_32) == (256 * 256 + 256, 256 * 256)
    assert (layers["head.fc8"].params_32, layers["head.fc8"].macs_32) == (256 * 365 + 365, 256 * 365)
    assert layers["head.bn6"].params_32 == 3 * 256 and layers["head.pool5_bn"].params_32 == 3 * 256
    assert (layers["head.act6"].kind, layers["head.act6"].params_32) == ("relu", 0)
    head_32 = sum(layer.params_32 for name, layer in layers.items() if name.startswith("head."))
    assert head_32 == (9216 * 256 + 256) + (256 * 256 + 256) + (256 * 365 + 365) + 3 * (256 + 256 + 256 + 365)
    assert with_head.total["params_1"] == without.total["params_1"]
    assert with_head.first_stage == without.first_stage
    binary = {layer.name: layer for layer in
              complexity_of("HB1-FN", include_head=True, head=HeadSpec("binary", 512)).layers}
    assert (binary["head.fc6"].kind, binary["head.fc6"].params_1, binary["head.fc6"].macs_1) == \
        ("bdense", 9216 * 512, 9216 * 512)


def test_cli_json_has_documented_keys(tmp_path, capsys):
    out = tmp_path / "out.json"
    assert main(["complexity", "HB12-FN", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert list(data) == ["HB12-FN"]
    entry = data["HB12-FN"]
    keys = {"params_32", "params_1", "macs_32", "macs_1"}
    assert set(entry) >= {"layers", "first_stage", "total"}
    assert set(entry["first_stage"]) == keys and set(entry["total"]) == keys
    for layer in entry["layers"]:
        assert set(layer) >= keys | {"name", "kind"}
    assert entry["first_stage"]["params_32"] == 4464
    printed = capsys.readouterr().out
    assert "first_stage.depthwise" in printed and "13.2" in printed


def test_cli_bad_model_and_bad_json_path(tmp_path, capsys):
    assert main(["complexity", "NoSuchNet"]) == 2
    assert "unknown model 'NoSuchNet'" in capsys.readouterr().err
    assert main(["complexity", "HB1-FN", "--json", str(tmp_path / "missing" / "x.json")]) == 2
    assert "--json" in capsys.readouterr().err


def test_demo_prints_table_ii(capsys):
    assert main(["demo", "--complexity-only"]) == 0
    out = capsys.readouterr().out
    for name, (p32, p1, m32, m1) in TABLE_II.items():
        row = next(line for line in out.splitlines() if line.startswith(name + " "))
        assert row.split()[1:] == [str(p32), str(p1), m32, m1]
