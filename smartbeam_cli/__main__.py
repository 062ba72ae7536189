"""``python -m smartbeam_cli``: the same as the ``smartbeam`` command."""

from smartbeam_cli.cli import main

main()
