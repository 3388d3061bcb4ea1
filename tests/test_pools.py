"""svbrdf_tool._pools: blas_single_threaded (one OpenBLAS thread inside, the count restored after); end_with_parent."""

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


_ORPHAN_SCRIPT = """
import multiprocessing as mp, os, sys, time
from svbrdf_tool._pools import end_with_parent

def child(ready, action):
    if action == "file":
        end_with_parent(lambda: (open(sys.argv[1], "w").write("ended"), os._exit(0)))
    else:
        end_with_parent()
    ready.set()
    time.sleep(120)  # blocked, as a worker waiting at a barrier or on its task queue

if __name__ == "__main__":
    ctx = mp.get_context("spawn")
    ready = ctx.Event()
    ctx.Process(target=child, args=(ready, sys.argv[2])).start()
    assert ready.wait(60)
    print("child ready", flush=True)
    os._exit(0)  # ends without ending the child (as a parent killed, or interrupted mid-spawn)
"""


@pytest.mark.slow
@pytest.mark.parametrize("action", ["default", "file"])
def test_a_worker_ends_with_its_parent(tmp_path, action):
    """The child of a parent that exits without ending it ends at once, not after its 120 s sleep.

    The child inherits the parent's stdout, so ``communicate`` returns only when both have ended.
    """
    import subprocess
    import sys
    import time

    script = tmp_path / "orphan.py"
    script.write_text(_ORPHAN_SCRIPT)
    flag = tmp_path / "ended.txt"
    t0 = time.monotonic()
    proc = subprocess.Popen([sys.executable, str(script), str(flag), action], stdout=subprocess.PIPE, text=True)
    try:
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert out == "child ready\n"
    assert time.monotonic() - t0 < 60
    assert flag.exists() == (action == "file")


def test_a_ctrl_c_inside_sigint_blocked_is_raised_when_it_ends():
    """A process-directed SIGINT that another thread takes (its handler would raise KeyboardInterrupt in the main
    thread at once) is held until the block ends, then raised there; the handler before is back afterwards."""
    import os
    import signal
    import threading
    import time

    before = signal.getsignal(signal.SIGINT)
    reached_end = False
    with pytest.raises(KeyboardInterrupt):
        with _pools.sigint_blocked():
            th = threading.Thread(target=os.kill, args=(os.getpid(), signal.SIGINT))
            th.start()
            th.join()
            for _ in range(100):  # bytecodes and sleeps in which an undeferred Ctrl-C would be raised
                time.sleep(0.001)
            reached_end = True
    assert reached_end
    assert signal.getsignal(signal.SIGINT) is before
