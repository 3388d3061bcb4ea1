"""The heap's free pages go back to the system above a bound (svbrdf_tool._heap)."""

import numpy as np
import pytest

from svbrdf_tool import _heap


def test_below_the_bound_nothing_is_trimmed():
    assert not _heap.trim_heap(1 << 62)


@pytest.mark.skipif(_heap._malloc_trim() is None or _heap.resident_bytes() is None,
                    reason="needs glibc's malloc_trim and /proc/self/statm")
def test_holes_in_the_heap_go_back_to_the_system():
    # 64 KiB blocks stay on the heap (below glibc's mmap threshold); every other one freed leaves
    # holes that the heap keeps resident until it is trimmed
    blocks = [np.ones(8192, np.float64) for _ in range(4096)]  # 256 MiB, touched
    del blocks[::2]
    before = _heap.resident_bytes()
    assert _heap.trim_heap(0)
    after = _heap.resident_bytes()
    assert before - after > 64 << 20, (before, after)
    assert all(b[0] == 1.0 and b[-1] == 1.0 for b in blocks)  # what is in use is untouched


@pytest.mark.skipif(_heap._malloc_trim() is None or _heap.resident_bytes() is None,
                    reason="needs glibc's malloc_trim and /proc/self/statm")
def test_the_bound_is_measured_without_the_holes_earlier_work_left():
    blocks = [np.ones(8192, np.float64) for _ in range(4096)]  # 256 MiB on the heap, touched
    del blocks[::2]  # 128 MiB of holes
    holding = _heap.resident_bytes()
    bound = _heap.heap_bound(1 << 20)
    assert bound - (1 << 20) < holding - (64 << 20), (holding, bound)
    assert bound - (1 << 20) > 0
