"""The ``smartbeam`` console script: one Ctrl-C is one line and exit 130, from the first instant.

The command-line module imports Typer, Rich and numpy (a few tenths of a second): an
interrupt during those imports would print a traceback. This module imports only the
standard library's ``sys``, ``signal``, ``os`` and ``contextlib`` before it can catch
one. An interrupt that lands inside an extension module's import comes out as that
module's ImportError (numba's did), so the handler also notes that one arrived: whatever
the error it caused, it is an interrupt.
When the command has finished, the process ends at once (``os._exit``), its output
flushed: the interpreter's own teardown (numba's compiled code, SQLAlchemy, thread pools)
took 0.5-1 s after the last result was written, in every command, and past an interrupt.
Nothing is left to it: every file is written and closed (atomically) before a command
returns, and SQLite has committed each write. It may import only
:mod:`smartbeam_cli.cli`.
"""

import contextlib
import os
import signal
import sys

_hit = False


def _on_sigint(signum, frame) -> None:
    global _hit
    _hit = True
    raise KeyboardInterrupt


def _unraisable(args) -> None:
    """Deliver again an interrupt that a callback from C swallowed.

    Raised inside such a callback (llvmlite's, while numba loads compiled code), it was
    printed as "Exception ignored ..." and the command went on. Delivered again a moment
    later, from a thread (at once, it was raised inside this hook), it lands outside.
    Anything else is reported as Python does.
    """
    if isinstance(args.exc_value, KeyboardInterrupt):
        import threading

        threading.Timer(0.02, os.kill, (os.getpid(), signal.SIGINT)).start()
        return
    sys.__unraisablehook__(args)


def _interrupted() -> None:
    try:
        sys.stderr.write("interrupted (no result was left half-written)\n")
    except OSError:
        pass
    sys.exit(130)


def _end(code) -> None:
    """End the process now with ``code`` (SystemExit's: None, a number or a message)."""
    if code is None:
        code = 0
    elif not isinstance(code, int):
        with contextlib.suppress(OSError):  # a closed pipe, a full disk
            sys.stderr.write(f"{code}\n")
        code = 1
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(OSError):  # a closed pipe, a full disk
            stream.flush()
    os._exit(code)


def main() -> None:
    """Run the CLI; an interrupt before or after it has its own handling is exit 130."""
    signal.signal(signal.SIGINT, _on_sigint)
    sys.unraisablehook = _unraisable
    code = 0
    try:
        try:
            from smartbeam_cli.cli import main as cli_main

            cli_main()
        except KeyboardInterrupt:
            _interrupted()
        except SystemExit:
            raise  # the command's own exit code (a 130 has said its line)
        except BaseException:
            if _hit:  # an error an interrupt caused
                _interrupted()
            raise
    except SystemExit as exc:
        code = exc.code
    finally:
        # The command has finished (its exit code is set): an interrupt now would only
        # print a traceback.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    _end(code)
