"""Places365 data layer: layouts, the authors' preprocessing (vs the golden inputs), augmentation, bad files."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from hbvpr.errors import HbvprError
from hbvpr.train.augment import AugmentSettings, KerasTransform, augment_image, sample_transform
from hbvpr.train.config import TrainConfig, apply_overrides, load_config_file
from hbvpr.train.data import (INPUT_SIZE, PlacesDataset, check_batch, decode_image, preprocess, read_file_list,
                              scan_class_folders, scan_dataset)
from hbvpr.train.recipes import resolve

from .synthetic import make_dataset, make_image


def test_validation_preprocessing_matches_golden_inputs(data_dir, golden_dir):
    """cv2 INTER_LINEAR 227x227 -> RGB -> /255: exactly the inputs the LCE golden outputs were made from."""
    golden = np.load(golden_dir / "lce_outputs.npz")
    names = [str(n) for n in golden["input_names"]]
    checked = 0
    for i, name in enumerate(names):
        if not name.startswith("data/"):
            continue
        path = data_dir / name.removeprefix("data/")
        x = preprocess(decode_image(path))
        assert x.dtype == np.float32 and x.shape == (3, INPUT_SIZE, INPUT_SIZE)
        expected = golden["inputs_uint8"][i].astype(np.float32) / np.float32(255)
        assert np.array_equal(x.transpose(1, 2, 0), expected), name
        checked += 1
    assert checked == 8


def test_augmentation_is_one_keras_warp_of_the_decoded_image():
    """preprocess(rng, settings) = the sampled Keras transform applied with the resize in one warpAffine."""
    img = make_image(2, 4, np.random.default_rng(1), size=80)
    settings = AugmentSettings()
    for seed in range(5):
        t = sample_transform(np.random.default_rng(seed), settings, INPUT_SIZE, INPUT_SIZE)
        expected = augment_image(img, t, INPUT_SIZE)[:, :, ::-1].astype(np.float32) / np.float32(255)
        x = preprocess(img, rng=np.random.default_rng(seed), augment=settings).transpose(1, 2, 0)
        assert np.array_equal(x, expected)
    # the identity transform is the plain resize (up to cv2's 1/32-pixel interpolation table)
    plain = preprocess(img).transpose(1, 2, 0)
    identity = augment_image(img, KerasTransform(), INPUT_SIZE)[:, :, ::-1].astype(np.float32) / 255
    assert np.abs(identity - plain).max() <= 2.5 / 255 and np.abs(identity - plain).mean() < 0.5 / 255


def test_dataset_draws_depend_only_on_seed_epoch_index(synthetic_dataset):
    images = scan_dataset(synthetic_dataset, "train")
    a, b = (PlacesDataset(images, augment=AugmentSettings(), seed=5),
            PlacesDataset(images, augment=AugmentSettings(), seed=5))
    b.set_epoch(0)
    _ = b[3]  # other samples decoded first do not matter
    assert torch.equal(a[7][0], b[7][0])
    b.set_epoch(1)
    assert not torch.equal(a[7][0], b[7][0])
    val = PlacesDataset(images, augment=None)
    expected = preprocess(decode_image(images.paths[7]))
    assert np.array_equal(val[7][0].numpy(), expected)
    assert int(val[7][1]) == images.labels[7] and int(val[7][2]) == 7


def test_class_folders_and_labels(synthetic_dataset):
    train = scan_dataset(synthetic_dataset, "train")
    assert train.classes == ["class_0", "class_1", "class_2", "class_3"] and len(train) == 192
    assert train.labels.count(2) == 48 and all(p.parent.name == f"class_{k}" for p, k in zip(train.paths, train.labels))
    val = scan_dataset(synthetic_dataset, "val", classes=train.classes)
    assert len(val) == 48


def test_official_file_lists(tmp_path):
    root = make_dataset(tmp_path / "places", n_classes=2, n_train=3, n_val=2)
    (root / "train").rename(root / "data_256")
    lines = [f"/class_{k}/{i:05d}.jpg {k}" for k in (0, 1) for i in range(3)]
    (root / "places365_train_standard.txt").write_text("\n".join(lines) + "\n")
    (root / "categories_places365.txt").write_text("/a/abbey 0\n/b/beach 1\n")
    images = scan_dataset(root, "train")
    assert len(images) == 6 and images.labels == [0, 0, 0, 1, 1, 1]
    assert images.classes == ["a/abbey", "b/beach"]
    assert images.paths[4] == root / "data_256" / "class_1" / "00001.jpg"
    bad = tmp_path / "bad.txt"
    bad.write_text("class_0/00000.jpg zero\n")
    with pytest.raises(HbvprError, match="bad.txt:1: expected 'path label'"):
        read_file_list(bad, root)
    out_of_range = tmp_path / "oor.txt"
    out_of_range.write_text("class_0/00000.jpg 5\n")
    with pytest.raises(HbvprError, match="label 5 out of range for 2 classes"):
        read_file_list(out_of_range, root, classes=["a", "b"])


def test_non_image_and_empty_class(tmp_path):
    root = make_dataset(tmp_path / "ds", n_classes=2, n_train=2, n_val=1)
    (root / "train" / "class_0" / "notes.txt").write_text("hello")
    (root / "train" / "class_0" / ".DS_Store").write_bytes(b"\0")
    with pytest.raises(HbvprError, match="non-image file in dataset: .*notes.txt"):
        scan_dataset(root, "train")
    with pytest.warns(UserWarning, match="skipping non-image file .*notes.txt"):
        images = scan_dataset(root, "train", skip_bad_images=True)
    assert len(images) == 4
    (root / "train" / "class_9").mkdir()
    with pytest.raises(HbvprError, match="class folder .*class_9 contains no images"), pytest.warns(UserWarning):
        scan_class_folders(root / "train", skip_bad_images=True)
    with pytest.raises(HbvprError, match="dataset folder not found"):
        scan_class_folders(tmp_path / "nope")


def test_undecodable_image_through_worker_processes(tmp_path):
    root = make_dataset(tmp_path / "ds", n_classes=2, n_train=3, n_val=1)
    (root / "train" / "class_1" / "zz_broken.jpg").write_bytes(b"\xff\xd8 truncated")
    images = scan_dataset(root, "train")
    loader = DataLoader(PlacesDataset(images, augment=AugmentSettings()), batch_size=7, num_workers=2)
    batch = next(iter(loader))
    with pytest.raises(HbvprError, match="cannot decode image .*zz_broken.jpg"):
        check_batch(batch, images, skip_bad_images=False)
    with pytest.warns(UserWarning, match="zz_broken.jpg"):
        x, y = check_batch(batch, images, skip_bad_images=True)
    assert x.shape == (6, 3, 227, 227) and y.tolist() == [0, 0, 0, 1, 1, 1]


def test_config_file_and_flag_precedence(tmp_path):
    toml = tmp_path / "c.toml"
    toml.write_text('model = "HB4-FN"\nepochs = 3\nlr = 0.001\naugment = false\n')
    config = load_config_file(toml)
    assert (config.model, config.epochs, config.lr, config.augment, config.batch_size) == ("HB4-FN", 3, 1e-3, False, None)
    js = tmp_path / "c.json"
    js.write_text(json.dumps({"batch_size": 48, "plateau_patience": 2}))
    config = apply_overrides(load_config_file(js, config), {"epochs": 7}, "command line")
    assert (config.model, config.epochs, config.batch_size, config.plateau_patience) == ("HB4-FN", 7, 48, 2)
    # the recipe fills only what the file and the flags left unset
    resolved = resolve(config)
    assert (resolved.recipe, resolved.lr, resolved.epochs, resolved.batch_size, resolved.plateau_patience,
            resolved.plateau_factor, resolved.min_lr) == ("hbds", 1e-3, 7, 48, 2, 0.5, 1e-5)
    defaults = TrainConfig()
    assert (defaults.lr, defaults.batch_size, defaults.epochs, defaults.clip_latent) == (None, None, None, True)
    with pytest.raises(HbvprError, match="option 'epochs' must be an integer"):
        apply_overrides(defaults, {"epochs": "many"}, "test")
    with pytest.raises(HbvprError, match="unknown recipe 'adam'"):
        resolve(apply_overrides(defaults, {"recipe": "adam"}, "test"))
    (tmp_path / "broken.toml").write_text("epochs = = 3")
    with pytest.raises(HbvprError, match="broken.toml is not valid"):
        load_config_file(tmp_path / "broken.toml")
