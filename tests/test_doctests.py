"""The docstring examples of every module that has them run and hold.

The modules are found from the source files (a line starting with ``>>>``), under
svbrdf_tool/ and models/export/ (installed as svbrdf_tool.export), so a module that
gains an example is tested without being listed here.
"""

from __future__ import annotations

import doctest
import importlib
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = {"svbrdf_tool": ROOT / "svbrdf_tool", "svbrdf_tool.export": ROOT / "models" / "export"}
EXAMPLE = re.compile(r"^\s*>>> ", re.M)


def _modules_with_examples() -> list[str]:
    names = []
    for package, folder in SOURCES.items():
        for f in sorted(folder.rglob("*.py")):
            if EXAMPLE.search(f.read_text(encoding="utf-8")):
                parts = f.relative_to(folder).with_suffix("").parts
                if parts[-1] == "__init__":
                    parts = parts[:-1]
                names.append(".".join((package, *parts)))
    return names


MODULES = _modules_with_examples()


def test_examples_are_found():
    # the finder itself: these modules have examples today (a finder that found none would test nothing)
    assert {"svbrdf_tool.capture.hdr_merge", "svbrdf_tool.physics.ggx", "svbrdf_tool.outputs.textures"} <= set(MODULES)


@pytest.mark.parametrize("name", MODULES)
def test_doctests(name):
    mod = importlib.import_module(name)
    result = doctest.testmod(mod, optionflags=doctest.ELLIPSIS, report=True, verbose=False)
    assert result.attempted > 0, f"{name}: a '>>>' line that doctest does not run (not in a docstring?)"
    assert result.failed == 0, f"{name}: {result.failed} of {result.attempted} examples failed (printed above)"
