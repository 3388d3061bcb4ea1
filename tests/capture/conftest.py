"""Fixtures of the capture tests (helpers in ``_synth.py``)."""

from __future__ import annotations

from pathlib import Path

import pytest

from ._synth import write_scan


@pytest.fixture
def scan_dir(tmp_path) -> Path:
    """A valid two-pattern, two-exposure scan of 16-bit TIFFs on lightstage-mini."""
    d = tmp_path / "scan"
    write_scan(d)
    return d
