"""The describer protocol: declared hooks (and only those) are used; the registry is one table."""

from __future__ import annotations

import importlib

import numpy as np
import pytest

from hbvpr.errors import HbvprError
from hbvpr.vpr.describers import METHODS, BaseDescriber, check_describer, get_describer, list_methods, method_kind
from hbvpr.vpr.describers import base
from hbvpr.vpr.extract import extract
from hbvpr.vpr.images import list_images


@pytest.fixture
def tiny_class(tiny):
    return type(tiny)


def test_a_declared_hook_must_be_defined_and_known(tiny_class):
    with pytest.raises(TypeError, match="declares hooks \\['replicas'\\]"):
        type("NoReplicas", (tiny_class,), {"hooks": frozenset({"replicas"})})
    with pytest.raises(TypeError, match="unknown hooks \\['fast_describe'\\]"):
        type("Unknown", (tiny_class,), {"hooks": frozenset({"fast_describe"})})


def test_objects_that_do_not_follow_the_protocol_are_refused(tiny):
    class Half:
        name, kind = "half", "custom"

        def describe(self, batch):
            return batch

    with pytest.raises(HbvprError, match="'half' is not a describer: it lacks hooks, cache_key, prepare"):
        check_describer(Half())
    Half.hooks = frozenset({"similarity"})
    Half.cache_key = Half.prepare = lambda self, *a: {}
    with pytest.raises(HbvprError, match="declares hooks it does not implement.*similarity"):
        check_describer(Half())
    assert check_describer(tiny) is tiny


def test_undeclared_hooks_are_never_called(small_folders, tiny_class):
    calls = []

    class Undeclared(tiny_class):
        def replicas(self, n):
            calls.append("replicas")
            return [type(self)() for _ in range(n)]

        def prepare_into(self, image, out):
            calls.append("prepare_into")
            out[...] = self.prepare(image)

        def similarity(self, query, ref):
            calls.append("similarity")
            return query @ ref.T

    d = Undeclared()
    assert base.replicas(d, 2) is None and base.own_similarity(d) is None
    ref, _ = small_folders
    got = extract(d, list_images(ref), batch_size=2, threads=2, progress=False)
    assert calls == [] and got.descriptors.shape[1] == 128
    out = np.empty((8, 16), np.float32)
    base.prepare_into(d, np.zeros((10, 10, 3), np.uint8), out)
    assert calls == [] and not out.any()


def test_every_registered_method_names_an_importable_factory():
    assert list_methods() == list(METHODS)
    for name, spec in METHODS.items():
        module_name, func = spec.factory.split(":")
        if spec.kind == "CNN":
            assert module_name.startswith("hbvpr.models."), name  # torch stays out of vpr
        assert callable(getattr(importlib.import_module(module_name), func)), name
        assert method_kind(name) == spec.kind == method_kind(name.lower())
    assert method_kind("some/model.hbvpr") == "BNN"


def test_registry_errors():
    with pytest.raises(HbvprError, match="unknown method 'NoSuchNet'"):
        get_describer("NoSuchNet")
    with pytest.raises(HbvprError, match="method HOG has no weights"):
        get_describer("hog", weights="x.pth")
    with pytest.raises(HbvprError, match="model file not found: nope.tflite"):
        get_describer("nope.tflite")
    assert get_describer("cohog-VPRbench").name == "CoHOG-vprbench"
