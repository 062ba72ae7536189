"""Starting worker processes that never act on Ctrl-C, without losing this process's.

Used by :mod:`smartbeam_cli.sweep` and :mod:`smartbeam_cli.tuning` around the start of
their worker processes; touches only this thread's signal mask. Imports nothing of
smartbeam.
"""

from __future__ import annotations

import contextlib
import signal
import threading


@contextlib.contextmanager
def sigint_blocked():
    """Hold Ctrl-C back while worker processes are started in this thread.

    SIGINT is blocked in this thread, and a process started inside inherits the block:
    Ctrl-C, sent to the whole process group, never reaches a worker before its
    initialiser ignores SIGINT (the parent alone says what was kept and stops the
    workers). A Ctrl-C that arrives inside (through another thread of this process) is
    held and raised here once every start is complete: one raised in the middle of a
    start left a half-started worker, which printed a traceback. Ignoring SIGINT for the
    starts, as before, lost it: the command ran on to the end. Elsewhere than the main
    thread (or without ``pthread_sigmask``), nothing is done.
    """
    if (threading.current_thread() is not threading.main_thread()
            or not hasattr(signal, "pthread_sigmask")):
        yield
        return
    held = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: held.append(signum))
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)  # a pending one is held now
        # None: a handler not installed from Python, which Python cannot put back.
        signal.signal(signal.SIGINT, signal.SIG_DFL if previous is None else previous)
    if held:
        signal.raise_signal(signal.SIGINT)  # to the handler that was in place
