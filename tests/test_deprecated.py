"""The old import paths of issue 19's moves keep working for one release, each with a DeprecationWarning
that names the new home (mjx_fable._deprecated): a moved module's old name is the new module itself, a
moved name is the new object, and a name that never existed is still an AttributeError."""

import importlib
import sys
import warnings

import pytest

import mjx_fable
from mjx_fable import _deprecated


def _fresh_import(name: str):
    """Import `name` as a first import would (the shim runs again), returning the module."""
    sys.modules.pop(name, None)
    parent, _, leaf = name.rpartition(".")
    if hasattr(sys.modules[parent], leaf):
        delattr(sys.modules[parent], leaf)
    return importlib.import_module(name)


@pytest.mark.parametrize("old, new", sorted(_deprecated.MOVED.items()))
def test_an_old_module_path_warns_and_is_the_new_module(old, new):
    with pytest.warns(DeprecationWarning, match=f"mjx_fable.{old} moved to mjx_fable.{new}"):
        module = _fresh_import(f"mjx_fable.{old}")
    if old in _deprecated.MOVED_NAMES:  # split over several modules: its names are handed out one by one
        assert module.__name__ == f"mjx_fable.{old}"
    else:
        assert module is importlib.import_module(f"mjx_fable.{new}")
        assert getattr(mjx_fable, old) is module


@pytest.mark.parametrize("module, name, new", sorted((m, n, new) for m, names in _deprecated.MOVED_NAMES.items()
                                                       for n, new in names.items()))
def test_an_old_name_warns_and_is_the_new_object(module, name, new):
    with warnings.catch_warnings():  # (bench_settings warns on import: the test above)
        warnings.simplefilter("ignore", DeprecationWarning)
        old_module = importlib.import_module(f"mjx_fable.{module}")
    where, _, attr = new.rpartition(".")
    with pytest.warns(DeprecationWarning, match=f"mjx_fable.{module}.{name} moved to mjx_fable.{new}"):
        value = getattr(old_module, name)
    assert value is getattr(importlib.import_module(f"mjx_fable.{where}"), attr)


def test_a_name_that_never_moved_is_an_attribute_error():
    from mjx_fable import bench, robot

    for module in (robot, bench):
        with pytest.raises(AttributeError, match="has no attribute 'not_a_name'"):
            module.not_a_name  # noqa: B018


def test_a_shim_that_imports_the_wrong_module_is_refused():
    with pytest.raises(ImportError, match="MOVED says mjx_fable.control.cpg"):
        _deprecated.alias("mjx_fable.cpg", importlib.import_module("mjx_fable.control.pid"))
