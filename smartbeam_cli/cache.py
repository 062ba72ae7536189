"""A small on-disk cache of scipy.signal results (ZOH discretisation, pole placement).

Importing ``scipy.signal`` costs about 0.7 s, most of a ``smartbeam run``. Its
results depend only on their inputs (and on the scipy version), so they are
stored, bit for bit, in ``$SMARTBEAM_CACHE_DIR`` (default
``$XDG_CACHE_HOME/smartbeam`` or ``~/.cache/smartbeam``) and a later run with the
same inputs skips the import. ``SMARTBEAM_NO_CACHE=1`` turns the cache off. A
missing, unreadable or corrupt entry is simply recomputed; entries are written
atomically, so concurrent runs never see a half-written one.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import tempfile
from collections.abc import Callable
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import numpy as np


def cache_dir() -> Path | None:
    """The cache folder, or None when caching is off."""
    if os.environ.get("SMARTBEAM_NO_CACHE"):
        return None
    if os.environ.get("SMARTBEAM_CACHE_DIR"):
        return Path(os.environ["SMARTBEAM_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "smartbeam"


def _scipy_version() -> str:
    try:
        return version("scipy")  # without importing scipy
    except PackageNotFoundError:  # pragma: no cover - scipy is a dependency
        return "unknown"


def _key(kind: str, inputs: dict) -> str:
    def plain(v):
        if isinstance(v, np.ndarray):
            return {"dtype": str(v.dtype), "shape": v.shape,
                    "data": v.tobytes().hex()}
        if isinstance(v, complex):
            return [v.real, v.imag]
        return v

    spec = {"kind": kind, "scipy": _scipy_version(), "numpy": np.__version__,
            "inputs": {k: plain(v) for k, v in sorted(inputs.items())}}
    return hashlib.sha256(json.dumps(spec, sort_keys=True, default=plain).encode()).hexdigest()


def cached(kind: str, inputs: dict, compute: Callable[[], dict[str, np.ndarray]]
           ) -> dict[str, np.ndarray]:
    """``compute()`` (a dict of arrays), from the cache when the same ``inputs`` were seen.

    Parameters
    ----------
    kind : str
        What is computed (part of the key), e.g. ``"cont2discrete"``.
    inputs : dict
        Everything the result depends on: arrays (by exact bytes), numbers, strings.
    compute : callable
        Computes the result; exceptions propagate and nothing is stored.
    """
    folder = cache_dir()
    if folder is None:
        return compute()
    path = folder / f"{kind}-{_key(kind, inputs)}.npz"
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except (OSError, ValueError, EOFError, KeyError):
        pass
    result = compute()
    try:
        folder.mkdir(parents=True, exist_ok=True)
        buf = io.BytesIO()
        np.savez(buf, **result)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=folder)
        with os.fdopen(fd, "wb") as fh:
            fh.write(buf.getvalue())
        os.replace(tmp, path)
    except OSError:
        pass  # an unwritable cache only costs time
    return result
