"""Fixtures of the output-writer tests: the Node tools of tools/viewer and the system Chromium.

``node_tools`` installs tools/viewer's npm packages (gltf-validator, three, puppeteer-core, esbuild,
as pinned by package-lock.json) with ``npm ci --prefix tools/viewer`` when they are missing.  It skips (with the reason)
only when node or npm is not installed; a failed install is a test failure.  ``chromium`` skips
without Debian's Chromium, except in CI (``CI`` set, as ``.ci/run`` runs), where the README's test
command installs it and a missing browser is a failure, not a skip.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))  # outputs_samples

VIEWER = Path(__file__).resolve().parents[2] / "tools" / "viewer"
NODE_PACKAGES = ("gltf-validator", "three", "puppeteer-core", "esbuild")


def _installed() -> bool:
    return all((VIEWER / "node_modules" / p / "package.json").is_file() for p in NODE_PACKAGES)


@pytest.fixture(scope="session")
def node_tools() -> Path:
    """tools/viewer with its node_modules installed; skips if Node or npm is unavailable."""
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        pytest.skip(f"needs Node.js and npm for tools/viewer (node: {node}, npm: {npm})")
    if not _installed():
        cmd = [npm, "ci", "--prefix", str(VIEWER), "--no-audit", "--no-fund"]
        try:
            p = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        except (OSError, subprocess.TimeoutExpired) as e:
            pytest.fail(f"`{' '.join(cmd)}` could not run: {e}")
        if p.returncode != 0 or not _installed():
            tail = (p.stderr or p.stdout).strip().splitlines()[-3:]
            pytest.fail(f"`{' '.join(cmd)}` failed: {' | '.join(tail)}")
    return VIEWER


@pytest.fixture(scope="session")
def chromium() -> str:
    """Path of the system Chromium (Debian package `chromium`); skips if absent (fails in CI)."""
    for name in ("chromium", "chromium-browser"):
        path = shutil.which(name)
        if path:
            return path
    reason = "needs the system Chromium for the three.js viewer (apt-get install -y chromium)"
    if os.environ.get("CI"):
        pytest.fail(f"{reason}: the README's test command installs it in CI")
    pytest.skip(reason)
