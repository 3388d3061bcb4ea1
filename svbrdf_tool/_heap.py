"""Giving the C heap's free pages back to the system in a long run.

A reconstruction decodes and fits thousands of chunks whose temporaries differ in size from one chunk
to the next (the sparse LED sets, the texels each fit stage keeps).  glibc's malloc keeps the blocks
below its mmap threshold (at most 32 MiB) on its heap, and the holes they leave are only partly
reused: measured on a 4096² run, the main arena held 1.97 GB of which 0.58 GB was in use after 50
minutes, and the process's resident set grew from 2.37 to 2.84 GB over those minutes, which a
``malloc_trim(0)`` took back to 1.51 GB at once (docs/performance.md, "Resolution and memory").

:func:`heap_bound` sets the bound for a run's chunks: what the process holds once the free pages
left by what ran before them (ingest's temporaries, which grow with the resolution) are given back,
plus a headroom.  :func:`trim_heap` returns the free pages (``malloc_trim(0)`` releases whole free
pages inside the heap too, not only its top) when the resident set is above a bound; below it, it
costs one read of ``/proc/self/statm``.  Where the C library is not glibc (macOS, musl, Windows) it does nothing.
"""

import ctypes
import ctypes.util
import os

_LIBC = None


def _malloc_trim():
    """glibc's ``malloc_trim``, or None where there is none."""
    global _LIBC
    if _LIBC is None:
        try:
            lib = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            _LIBC = lib.malloc_trim
            _LIBC.argtypes, _LIBC.restype = [ctypes.c_size_t], ctypes.c_int
        except (OSError, AttributeError):
            _LIBC = False
    return _LIBC or None


def resident_bytes() -> int | None:
    """This process's resident set in bytes (None where ``/proc`` does not say)."""
    try:
        with open("/proc/self/statm", "rb") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return None


def trim_heap(above: int) -> bool:
    """Give the heap's free pages back to the system if this process holds more than ``above`` bytes.

    Returns whether it trimmed.  What was given back costs a page fault when it is used again, so
    a bound that a run reaches rarely keeps the cost to a few trims per hour.
    """
    rss = resident_bytes()
    trim = _malloc_trim() if rss is not None and rss > above else None
    if trim is None:
        return False
    trim(0)
    return True


def heap_bound(headroom: int) -> int:
    """The resident-set bound for :func:`trim_heap` in the work that follows: what this process holds now,
    its heap's free pages given back first, plus ``headroom`` bytes.

    Measured after a trim, the bound does not carry the holes earlier work (ingest, whose temporaries grow
    with the resolution) left on the heap (docs/performance.md, "Resolution and memory").
    """
    trim_heap(0)
    return (resident_bytes() or 0) + int(headroom)
