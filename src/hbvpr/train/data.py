"""Places365-style training data: folder/file-list scanning, OpenCV decoding, the authors' preprocessing.

Layouts understood by :func:`scan_dataset`:

- **class sub-folders**: ``ROOT/<class>/**/*.jpg`` (any depth below the class folder); class indices are
  the sorted folder names (``0 .. n_classes-1``).
- **official file lists**: a text file of ``relative/path.jpg LABEL`` lines (``places365_train_standard.txt``,
  ``places365_val.txt``); paths are resolved against ``root`` (the image folder). A leading ``/`` is
  stripped, as in the official lists (``/a/abbey/00000000.jpg 0``).

Preprocessing (the authors': Keras ``rescale=1/255`` on RGB, deployed as cv2 INTER_LINEAR → RGB → /255):

- validation / evaluation: ``cv2.resize(img, (227, 227), INTER_LINEAR)``, BGR→RGB, ``x / 255`` float32.
- training (``augment`` settings given): Keras ``ImageDataGenerator``-equivalent random rotation, shifts,
  shear, zoom and horizontal flip (:mod:`hbvpr.train.augment`), composed with the 227x227 resize into one
  ``cv2.warpAffine``, then BGR→RGB, ``/ 255``. The random draws come from
  ``numpy.random.default_rng([seed, epoch, index])``, so they do not depend on the worker that decodes the
  sample nor on any global RNG: a resumed run sees the same transforms.

Samples are CHW float32 tensors ``[3, 227, 227]`` in ``[0, 1]``. An image that cannot be decoded is
returned with label ``-1`` (and a zero image) so that the main process, not a worker, reports it:
:func:`check_batch` raises an :class:`~hbvpr.errors.HbvprError` naming the file, or drops the sample with a
warning when ``skip_bad_images`` is set.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from ..errors import ConfigError, HbvprError
from ..imagefile import BadImageError, read_image
from .augment import AugmentSettings, augment_image, sample_transform
from .config import TrainConfig

INPUT_SIZE = 227
IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff", ".ppm", ".pgm")
FILE_LISTS = {"train": "places365_train_standard.txt", "val": "places365_val.txt"}


@dataclass(frozen=True)
class ImageList:
    """Image paths and integer labels (``labels[i]`` in ``0 .. len(classes)-1``) with class names."""

    paths: list[Path]
    labels: list[int]
    classes: list[str]

    def __len__(self) -> int:
        return len(self.paths)


def _is_image_name(path: Path) -> bool:
    return path.suffix.lower() in IMAGE_EXTENSIONS


def scan_class_folders(root: Path, *, skip_bad_images: bool = False, classes: list[str] | None = None) -> ImageList:
    """Return every image below ``root/<class>/``; class index = position in the sorted folder names.

    Hidden files (``.DS_Store``) are ignored. A file without an image extension is an error naming it, or
    is skipped with a warning when ``skip_bad_images``. A class folder without any image is an error.
    ``classes`` (e.g. the training classes when scanning a validation folder) fixes the class order; a
    folder not in it is an error.
    """
    root = Path(root)
    if not root.is_dir():
        raise HbvprError(f"dataset folder not found: {root}")
    folders = sorted(p.name for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))
    if not folders:
        raise HbvprError(f"dataset folder {root} has no class sub-folders (expected {root}/<class>/*.jpg)")
    order = list(classes) if classes is not None else folders
    index = {name: i for i, name in enumerate(order)}
    paths: list[Path] = []
    labels: list[int] = []
    for name in folders:
        if name not in index:
            raise HbvprError(f"class folder {root / name} is not one of the {len(order)} training classes")
        found = 0
        for dirpath, dirnames, filenames in os.walk(root / name):
            dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
            for fname in sorted(filenames):
                if fname.startswith("."):
                    continue
                path = Path(dirpath) / fname
                if not _is_image_name(path):
                    if skip_bad_images:
                        warnings.warn(f"skipping non-image file {path}", stacklevel=2)
                        continue
                    raise HbvprError(
                        f"non-image file in dataset: {path} (remove it or pass --skip-bad-images)"
                    )
                paths.append(path)
                labels.append(index[name])
                found += 1
        if found == 0:
            raise HbvprError(f"class folder {root / name} contains no images")
    return ImageList(paths, labels, order)


def read_file_list(list_path: Path, root: Path, *, classes: list[str] | None = None) -> ImageList:
    """Return the images of a Places365 file list (``path label`` per line) resolved against ``root``.

    Class names are ``class_<label>`` unless ``classes`` is given (or a ``categories_places365.txt``
    with ``/a/abbey 0`` lines lies beside the list). Labels must be integers in ``0 .. n_classes-1``.
    """
    list_path, root = Path(list_path), Path(root)
    if not list_path.is_file():
        raise HbvprError(f"file list not found: {list_path}")
    paths: list[Path] = []
    labels: list[int] = []
    with open(list_path, encoding="utf-8") as fh:
        for line_no, line in enumerate(fh, 1):
            line = line.strip()
            if not line:
                continue
            parts = line.rsplit(maxsplit=1)
            if len(parts) != 2 or not parts[1].lstrip("-").isdigit():
                raise HbvprError(f"{list_path}:{line_no}: expected 'path label', got {line!r}")
            rel, label = parts[0].lstrip("/"), int(parts[1])
            if label < 0:
                raise HbvprError(f"{list_path}:{line_no}: negative label {label}")
            paths.append(root / rel)
            labels.append(label)
    if not paths:
        raise HbvprError(f"file list {list_path} lists no images")
    if classes is None:
        categories = list_path.parent / "categories_places365.txt"
        if categories.is_file():
            classes = _read_categories(categories)
        else:
            classes = [f"class_{i}" for i in range(max(labels) + 1)]
    if max(labels) >= len(classes):
        raise HbvprError(f"{list_path}: label {max(labels)} out of range for {len(classes)} classes")
    return ImageList(paths, labels, list(classes))


def _read_categories(path: Path) -> list[str]:
    names: dict[int, str] = {}
    with open(path, encoding="utf-8") as fh:
        for line in fh:
            parts = line.split()
            if len(parts) == 2 and parts[1].isdigit():
                names[int(parts[1])] = parts[0].lstrip("/")
    return [names.get(i, f"class_{i}") for i in range(max(names) + 1)] if names else []


def scan_dataset(
    root: Path, split: str, *, skip_bad_images: bool = False, classes: list[str] | None = None
) -> ImageList:
    """Return the ``split`` ("train"/"val") images of ``root``, whichever Places365 layout it uses.

    Looked for in order: ``root/<split>/<class>/`` folders; the official list ``root/<list>`` or
    ``root/filelist/<list>`` (images under ``root/<split>`` or ``root/data_256`` / ``root/val_256``);
    ``root`` itself if it is a file list; ``root/<class>/`` folders when ``split == "train"``.
    """
    root = Path(root)
    if root.is_file():
        return read_file_list(root, root.parent, classes=classes)
    if not root.is_dir():
        raise HbvprError(f"dataset not found: {root}")
    sub = root / split
    list_name = FILE_LISTS[split]
    for candidate in (root / list_name, root / "filelist" / list_name):
        if candidate.is_file():
            for image_root in (sub, root / ("data_256" if split == "train" else "val_256"), root):
                if image_root.is_dir():
                    return read_file_list(candidate, image_root, classes=classes)
    if sub.is_dir():
        return scan_class_folders(sub, skip_bad_images=skip_bad_images, classes=classes)
    if split == "train":
        return scan_class_folders(root, skip_bad_images=skip_bad_images, classes=classes)
    raise HbvprError(f"no '{split}' split in {root} (expected {sub}/<class>/ or {root / list_name})")


def decode_image(path: Path) -> np.ndarray | None:
    """Return the image at ``path`` as uint8 BGR ``[H, W, 3]``, or None if ``hbvpr.imagefile`` rejects it."""
    try:
        return read_image(path, bgr=True)
    except BadImageError:
        return None


def preprocess(
    image_bgr: np.ndarray, *, rng: np.random.Generator | None = None, augment: AugmentSettings | None = None
) -> np.ndarray:
    """Return the model input for one decoded image: float32 CHW ``[3, 227, 227]`` RGB in [0, 1].

    Without ``rng``/``augment``: ``resize(227x227, INTER_LINEAR) → RGB → /255``. With both: one random
    Keras-style transform drawn from ``rng`` (:func:`~hbvpr.train.augment.sample_transform`) applied
    together with the resize by one warp (:func:`~hbvpr.train.augment.augment_image`).
    """
    if rng is None or augment is None:
        img = cv2.resize(image_bgr, (INPUT_SIZE, INPUT_SIZE), interpolation=cv2.INTER_LINEAR)
    else:
        transform = sample_transform(rng, augment, INPUT_SIZE, INPUT_SIZE)
        img = augment_image(image_bgr, transform, INPUT_SIZE)
    rgb = img[:, :, ::-1].astype(np.float32) / np.float32(255.0)
    return np.ascontiguousarray(rgb.transpose(2, 0, 1))


class PlacesDataset(Dataset):
    """Map-style dataset of ``(image float32 [3,227,227], label int64, index int64)`` samples.

    ``augment`` (settings, or None for none) turns on the training augmentation; call :meth:`set_epoch`
    before each epoch so the per-sample random transforms change between epochs (deterministically).
    """

    def __init__(self, images: ImageList, *, augment: AugmentSettings | None, seed: int = TrainConfig.seed):
        self.images = images
        self.augment = augment
        self.seed = int(seed)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch whose augmentation draws are used (takes effect at the next iterator)."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.images)

    def __getitem__(self, index: int):
        image = decode_image(self.images.paths[index])
        if image is None:
            return torch.zeros(3, INPUT_SIZE, INPUT_SIZE), torch.tensor(-1), torch.tensor(index)
        rng = np.random.default_rng([self.seed, self.epoch, index]) if self.augment is not None else None
        x = preprocess(image, rng=rng, augment=self.augment)
        return torch.from_numpy(x), torch.tensor(self.images.labels[index]), torch.tensor(index)


def check_batch(batch, images: ImageList, *, skip_bad_images: bool):
    """Return ``(x, y)`` of a collated batch, dropping or reporting undecodable samples (label -1).

    Raises ``HbvprError`` naming the first bad file unless ``skip_bad_images`` (then a warning).
    """
    x, y, idx = batch
    bad = y < 0
    if bool(bad.any()):
        names = [str(images.paths[int(i)]) for i in idx[bad]]
        if not skip_bad_images:
            raise ConfigError(f"cannot decode image {names[0]} (remove it or set skip_bad_images)", "skip_bad_images")
        for name in names:
            warnings.warn(f"skipping undecodable image {name}", stacklevel=2)
        keep = ~bad
        x, y = x[keep], y[keep]
    return x, y
