"""Signal handling shared by the process pools (fitting workers, batch jobs)."""

import contextlib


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
