"""svbrdf_tool._pools.blas_single_threaded: one OpenBLAS thread inside, the previous count restored after."""

from __future__ import annotations

import numpy as np
import pytest

from svbrdf_tool import _pools


def _counts():
    return [get() for _, get in _pools._BLAS_STATE["controls"] or []]


def test_one_thread_inside_restored_after_and_nested():
    with _pools.blas_single_threaded():
        pass
    if not _pools._BLAS_STATE["controls"]:
        pytest.skip("no OpenBLAS found in this process (another BLAS: the context is a no-op)")
    before = _counts()
    inside = []
    with _pools.blas_single_threaded():
        inside.append(_counts())
        with _pools.blas_single_threaded():  # nested: still one thread, and leaving it does not restore yet
            inside.append(_counts())
        inside.append(_counts())
        np.ones((64, 64)) @ np.ones((64, 64))
    assert all(c == [1] * len(before) for c in inside)
    assert _counts() == before
