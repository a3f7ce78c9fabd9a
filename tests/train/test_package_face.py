"""The trainer's face: every name ``fnav_train`` exports (its one list, ``_EXPORTS``) is the
object its module defines, imported on first use."""

from __future__ import annotations

import importlib

import pytest

import fnav_train


@pytest.mark.parametrize("name", fnav_train.__all__)
def test_each_export_is_its_modules_object(name):
    module = importlib.import_module(f"fnav_train.{fnav_train._EXPORTS[name]}")
    assert getattr(fnav_train, name) is getattr(module, name)
    assert name in dir(fnav_train)


def test_an_unknown_name_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no attribute 'preprocess_frames_644'"):
        fnav_train.preprocess_frames_644  # noqa: B018
