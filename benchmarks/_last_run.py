"""benchmarks/last_run.md's sections: each benchmark script replaces its own, keeps the rest."""

from __future__ import annotations

from pathlib import Path

LAST_RUN = Path(__file__).parent / "last_run.md"


def write_section(heading: str, section: str, path: Path = LAST_RUN) -> None:
    """Put ``section`` (which starts with ``heading``) in the place of that heading's.

    A file without that section gets it at its end; every other section stays as it is.
    """
    text = path.read_text() if path.exists() else ""
    head, _, rest = text.partition(heading)
    tail = rest[rest.index("\n## "):] if "\n## " in rest else ""  # later sections stay
    head = head.rstrip("\n")
    path.write_text((head + "\n\n" if head else "") + section + tail)
