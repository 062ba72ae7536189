"""The example scenarios shipped in the package, copied out by ``smartbeam init``.

The wheel carries the checkout's top-level ``scenarios/`` as the data of
``smartbeam_cli.examples`` (pyproject.toml). This module may read those files and create
one new folder; it never replaces or changes an existing file or folder.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from importlib import resources
from pathlib import Path

from smartbeam_cli.errors import OutputError

FOLDER = "scenarios"


def examples_root():
    """The shipped scenarios (a Traversable): the package's data, or a checkout's folder."""
    try:
        root = resources.files("smartbeam_cli.examples")
        if root.joinpath("fused_hosm.yaml").is_file():
            return root
    except ModuleNotFoundError:
        pass
    return Path(__file__).resolve().parent.parent / FOLDER  # an older editable install


def _walk(root, prefix: str = ""):
    for entry in sorted(root.iterdir(), key=lambda e: e.name):
        if entry.is_dir() and not entry.name.startswith(("_", ".")):
            yield from _walk(entry, f"{prefix}{entry.name}/")
        elif entry.is_file() and entry.name.endswith(".yaml"):
            yield f"{prefix}{entry.name}", entry


def copy_examples(folder: Path) -> tuple[Path, list[str]]:
    """Write every shipped scenario into ``folder/scenarios/``, a folder that must not exist.

    The files are written into a hidden staging folder beside it and renamed into place
    in one step, so that an interrupted copy leaves no half folder.

    Raises
    ------
    OutputError
        ``folder/scenarios`` exists, or ``folder`` cannot be written.
    """
    folder = Path(folder)
    target = folder / FOLDER
    if os.path.lexists(target):
        raise OutputError("exists already: smartbeam init never replaces a folder (remove "
                          "it, or give another FOLDER)", source=str(target))
    files = list(_walk(examples_root()))
    try:
        folder.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=".smartbeam-init-", dir=folder))
        for name, entry in files:
            path = staging / name
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(entry.read_bytes())
        if os.path.lexists(target):  # made while we copied
            raise OutputError("appeared while copying: left as it is", source=str(target))
        os.rename(staging, target)
    except OSError as exc:
        raise OutputError(f"cannot be written: {exc.strerror or exc}",
                          source=str(folder)) from None
    finally:
        if "staging" in locals() and staging.exists():
            shutil.rmtree(staging, ignore_errors=True)
    return target, [name for name, _ in files]
