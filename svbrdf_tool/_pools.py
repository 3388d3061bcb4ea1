"""Helpers shared by the process pools (fitting workers, simulator workers, batch jobs)."""

import contextlib
import os
import threading

THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS",
               "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")
_ENV_LOCK = threading.Lock()


@contextlib.contextmanager
def single_threaded_children():
    """Child processes started inside the block run one BLAS/OpenMP thread each.

    The thread-count variables are set to 1 in this process's environment (which
    spawned children read at start) and restored afterwards, under a lock so that
    concurrent callers do not restore each other's values.
    """
    with _ENV_LOCK:
        old = {k: os.environ.get(k) for k in THREAD_VARS}
        os.environ.update({k: "1" for k in THREAD_VARS})
        try:
            yield
        finally:
            for k, v in old.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v


@contextlib.contextmanager
def sigint_blocked():
    """SIGINT blocked in this thread while the block starts child processes; delivered when it ends.

    Children inherit the signal mask through fork and exec, so a Ctrl-C that arrives
    while a spawned worker still imports (before its initializer ignores SIGINT)
    cannot make it print a traceback; this process gets the Ctrl-C afterwards.
    """
    import signal

    if not hasattr(signal, "pthread_sigmask"):
        yield
        return
    from multiprocessing import resource_tracker

    resource_tracker.ensure_running()  # starting it later would unblock SIGINT again (it does so after its own start)
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)
