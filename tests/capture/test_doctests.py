"""The docstring examples of the capture modules run and hold."""

from __future__ import annotations

import doctest
import importlib

import pytest


@pytest.mark.parametrize("name", ["scan", "hdr_merge", "radiometry", "rectify", "ingest"])
def test_doctests(name):
    mod = importlib.import_module(f"svbrdf_tool.capture.{name}")
    result = doctest.testmod(mod, optionflags=doctest.ELLIPSIS)
    assert result.failed == 0
