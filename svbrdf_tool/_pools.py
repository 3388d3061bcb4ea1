"""Helpers shared by the process pools (fitting workers, simulator workers, batch jobs).

What every pool of the package needs from the operating system, whatever it runs:
children that start with one BLAS thread (:func:`single_threaded_children`) and
without a Ctrl-C of their own (:func:`sigint_blocked`, :func:`worker_signals`), that
end with their parent (:func:`end_with_parent`), a spawn context that records the
processes an executor starts so that they can be ended at once
(:class:`RecordingSpawnContext`), and one BLAS thread in the in-process paths
(:func:`blas_single_threaded`).  The fit's own pool (its shared pool, shared memory
and tasks) is :mod:`svbrdf_tool.fitting.pool`.
"""

import contextlib
import ctypes
import multiprocessing
import os
import signal
import threading
from multiprocessing import resource_tracker
from multiprocessing.connection import wait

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
    """A Ctrl-C held off while the block starts child processes, and raised when it ends.

    Two layers.  SIGINT is blocked in this thread: children inherit the signal mask
    through fork and exec, so a Ctrl-C that arrives while a spawned worker still imports
    (before its initializer ignores SIGINT) cannot make it print a traceback.  And in the
    main thread Python's SIGINT handler is replaced by one that only records the signal:
    the kernel delivers a process-directed SIGINT to any thread that does not block it,
    whose C handler would otherwise raise KeyboardInterrupt here between two bytecodes of
    a start -- a worker started but not yet recorded by its pool, which then neither the
    pool nor this process could end (it would be left reading its start-up data, or
    waiting at a barrier, holding the terminal's pipes).  A recorded SIGINT is raised
    again, through the handler in place before, when the block ends.
    """
    deferred = []
    handler = None
    if threading.current_thread() is threading.main_thread():
        handler = signal.signal(signal.SIGINT, lambda signum, frame: deferred.append(signum))
    mask = hasattr(signal, "pthread_sigmask")
    if mask:
        resource_tracker.ensure_running()  # starting it later would unblock SIGINT again (it does so after its own start)
        previous = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        if mask:
            signal.pthread_sigmask(signal.SIG_SETMASK, previous)
        if handler is not None:
            signal.signal(signal.SIGINT, handler)
            if deferred:
                signal.raise_signal(signal.SIGINT)


class RecordingSpawnContext:
    """The ``spawn`` multiprocessing context, recording every process started through it.

    Give it as ``mp_context`` to a ``concurrent.futures.ProcessPoolExecutor``: the
    executor starts its workers with the context's ``Process``, so :attr:`processes`
    holds them (the executor keeps its own list private) and they can be ended at once,
    which ``shutdown`` does not do to a running task.  Everything else is the spawn
    context's.
    """

    def __init__(self):
        self._base = multiprocessing.get_context("spawn")
        self.processes: list = []

    def Process(self, *args, **kwargs):  # noqa: N802  (the context's name)
        proc = self._base.Process(*args, **kwargs)
        self.processes.append(proc)
        return proc

    def __getattr__(self, name):
        return getattr(self._base, name)


def end_processes(processes, timeout_s: float = 10.0) -> None:
    """Terminate each live process of ``processes`` (SIGTERM), then wait up to ``timeout_s`` for each."""
    processes = list(processes)
    for proc in processes:
        if proc.is_alive():
            proc.terminate()
    for proc in processes:
        proc.join(timeout=timeout_s)


def end_with_parent(action=None) -> None:
    """In a pool worker: end this process as soon as its parent process has ended.

    A worker's parent ends it on every path it sees (normal exit, error, Ctrl-C), but
    a parent can end without seeing one: killed, or interrupted between starting a
    worker and recording it (a Ctrl-C lands between any two bytecodes).  Such a worker
    would live on, blocked at a barrier or on its task queue, holding the terminal's
    pipes open.  A daemon thread here waits on the parent's sentinel (end of file on
    the pipe the worker was started through, closed when the parent exits or lets go
    of the worker's ``Process`` object, which a live pool holds) and then
    calls ``action``, by default ``os._exit(1)`` (pool workers write nothing that
    needs cleaning up).  A no-op in a process that is not a multiprocessing child.
    """
    parent = multiprocessing.parent_process()
    if parent is None:
        return

    def watch():
        wait([parent.sentinel])
        if action is None:
            os._exit(1)
        action()

    threading.Thread(target=watch, name="svbrdf-end-with-parent", daemon=True).start()


def worker_signals(on_parent_end=None) -> None:
    """The start of every pool worker: Ctrl-C is left to the parent (SIGINT ignored), which
    ends the workers itself; and the worker ends with its parent (:func:`end_with_parent`)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    end_with_parent(on_parent_end)


_BLAS_LOCK = threading.Lock()
_BLAS_STATE = {"users": 0, "saved": [], "controls": None}
_OPENBLAS_SYMBOLS = (("scipy_openblas_set_num_threads64_", "scipy_openblas_get_num_threads64_"),
                     ("scipy_openblas_set_num_threads", "scipy_openblas_get_num_threads"),
                     ("openblas_set_num_threads64_", "openblas_get_num_threads64_"),
                     ("openblas_set_num_threads", "openblas_get_num_threads"))


def _openblas_controls() -> list:
    """``(set, get)`` ctypes functions of each OpenBLAS library loaded in this process (Linux; else [])."""
    found = []
    try:
        with open("/proc/self/maps") as f:
            paths = sorted({line.split()[-1] for line in f if "openblas" in line.lower() and "/" in line})
    except OSError:
        return found
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for set_name, get_name in _OPENBLAS_SYMBOLS:
            if hasattr(lib, set_name) and hasattr(lib, get_name):
                setter, getter = getattr(lib, set_name), getattr(lib, get_name)
                setter.argtypes, setter.restype, getter.restype = [ctypes.c_int], None, ctypes.c_int
                found.append((setter, getter))
                break
    return found


@contextlib.contextmanager
def blas_single_threaded():
    """OpenBLAS runs one thread inside the block (each OpenBLAS loaded in this process; elsewhere a no-op).

    Multi-threaded OpenBLAS splits a matrix product differently from one thread, which
    changes the last bit of some sums.  The pool workers run one thread each
    (:func:`single_threaded_children`); the in-process paths of the fit and the
    renderer use this, so that every path gives the same values.  The setting is
    process-wide: nested and concurrent users share it, and the last to leave
    restores the previous thread counts.
    """
    with _BLAS_LOCK:
        if _BLAS_STATE["users"] == 0:
            import numpy  # noqa: F401  (loads numpy's OpenBLAS before the libraries are looked up)

            if _BLAS_STATE["controls"] is None:
                _BLAS_STATE["controls"] = _openblas_controls()
            _BLAS_STATE["saved"] = [(s, g()) for s, g in _BLAS_STATE["controls"]]
            for s, _ in _BLAS_STATE["saved"]:
                s(1)
        _BLAS_STATE["users"] += 1
    try:
        yield
    finally:
        with _BLAS_LOCK:
            _BLAS_STATE["users"] -= 1
            if _BLAS_STATE["users"] == 0:
                for s, n in _BLAS_STATE["saved"]:
                    s(n)
