"""The ``smartbeam`` console script: one Ctrl-C is one line and exit 130, from the first instant.

The command-line module imports Typer, Rich and numpy (a few tenths of a second): an
interrupt during those imports would print a traceback. This module imports nothing
but ``sys`` before it can catch one. It may import only :mod:`smartbeam_cli.cli`.
"""

import sys


def _interrupted() -> None:
    try:
        sys.stderr.write("interrupted (no result was left half-written)\n")
    except OSError:
        pass
    sys.exit(130)


def main() -> None:
    """Run the CLI; an interrupt before or after it has its own handling is exit 130."""
    try:
        from smartbeam_cli.cli import main as cli_main
    except KeyboardInterrupt:
        _interrupted()
    try:
        cli_main()
    except KeyboardInterrupt:
        _interrupted()
    finally:
        # The command has finished (its exit code is set): an interrupt while the
        # interpreter joins its threads and exits would only print a traceback.
        import signal

        signal.signal(signal.SIGINT, signal.SIG_IGN)
