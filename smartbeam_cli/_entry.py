"""The ``smartbeam`` console script: one Ctrl-C is one line and exit 130, from the first instant.

The command-line module imports Typer, Rich and numpy (a few tenths of a second): an
interrupt during those imports would print a traceback. This module imports nothing
but ``sys`` and ``signal`` before it can catch one. An interrupt that lands inside an
extension module's import comes out as that module's ImportError (numba's did), so the
handler also notes that one arrived: whatever the error it caused, it is an interrupt.
It may import only :mod:`smartbeam_cli.cli`.
"""

import signal
import sys

_hit = False


def _on_sigint(signum, frame) -> None:
    global _hit
    _hit = True
    raise KeyboardInterrupt


def _interrupted() -> None:
    try:
        sys.stderr.write("interrupted (no result was left half-written)\n")
    except OSError:
        pass
    sys.exit(130)


def main() -> None:
    """Run the CLI; an interrupt before or after it has its own handling is exit 130."""
    signal.signal(signal.SIGINT, _on_sigint)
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
    finally:
        # The command has finished (its exit code is set): an interrupt while the
        # interpreter joins its threads and exits would only print a traceback.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
