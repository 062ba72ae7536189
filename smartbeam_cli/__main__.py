"""``python -m smartbeam_cli``: the same as the ``smartbeam`` command (its entry point)."""

from smartbeam_cli._entry import main

main()
