"""A small on-disk cache of scipy.signal results (ZOH discretisation, pole placement).

Importing ``scipy.signal`` costs about 0.7 s, most of a ``smartbeam run``. Its
results depend only on their inputs (and on the scipy version), so they are
stored, bit for bit, in ``$SMARTBEAM_CACHE_DIR`` (default
``$XDG_CACHE_HOME/smartbeam`` or ``~/.cache/smartbeam``) and a later run with the
same inputs skips the import. ``SMARTBEAM_NO_CACHE=1`` turns the cache off. Each
entry holds its key and a SHA-256 of its arrays: a missing, truncated, corrupt,
renamed or edited entry is recomputed and rewritten; entries are written atomically,
so concurrent runs never see a half-written one.

Why not ``joblib.Memory``, which does much the same: importing joblib costs about as
much as it would save here (measured: +0.08-0.1 s over ``import numpy``), and a
``smartbeam run`` must start fast.
"""

from __future__ import annotations

import functools
import hashlib
import io
import json
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np


def cache_dir() -> Path | None:
    """The cache folder, or None when caching is off."""
    env = os.environ
    return _cache_dir(env.get("SMARTBEAM_NO_CACHE"), env.get("SMARTBEAM_CACHE_DIR"),
                      env.get("XDG_CACHE_HOME"), env.get("HOME"))


@functools.lru_cache(maxsize=8)
def _cache_dir(off, explicit, xdg, home) -> Path | None:
    # Keyed by the variables it reads: Path.home() and the joins cost ~25 us, and the
    # compiled loop's choice (batch.kernel_for) asks for every recorded run.
    if off:
        return None
    if explicit:
        return Path(explicit)
    base = xdg or Path.home() / ".cache"
    return Path(base) / "smartbeam"


@functools.cache
def _scipy_version() -> str:
    # scipy's top-level package is cheap to import (~5 ms; scipy.signal is the expensive
    # part); importlib.metadata.version scans site-packages, which costs more.
    import scipy

    return scipy.__version__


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


#: Entries already read or computed in this process (a sweep builds thousands of
#: points on one plant). Arrays are made read-only: they are shared.
_MEMORY: dict[str, dict[str, np.ndarray]] = {}
_MEMORY_SIZE = 256


def _remember(key: str, result: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    frozen = {}
    for name, value in result.items():
        value = np.array(value)  # a private copy, so the caller's array stays writable
        value.flags.writeable = False
        frozen[name] = value
    if len(_MEMORY) >= _MEMORY_SIZE:
        _MEMORY.pop(next(iter(_MEMORY)))
    _MEMORY[key] = frozen
    return frozen


#: Name of the array in each entry holding its key and a digest of its arrays, so that a
#: truncated, corrupt, renamed or edited entry is recomputed instead of used.
_CHECK = "__smartbeam_check__"


def _digest(key: str, arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256(key.encode())
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _read_entry(path: Path, key: str) -> dict[str, np.ndarray] | None:
    """The entry's arrays if the file is whole and is this key's; else None (recompute)."""
    try:
        # Our own file object: np.load leaves its own open when the zip is truncated.
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except FileNotFoundError:
        return None
    except Exception:  # noqa: BLE001 - numpy and zipfile raise many types on a bad file
        return None
    check = arrays.pop(_CHECK, None)
    if check is None or check.tobytes().decode("ascii", "replace") != _digest(key, arrays):
        return None
    return arrays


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
    key = f"{kind}-{_key(kind, inputs)}"
    if key in _MEMORY:
        return _MEMORY[key]
    path = folder / f"{key}.npz"
    stored = _read_entry(path, key)
    if stored is not None:
        return _remember(key, stored)
    result = _remember(key, compute())
    from smartbeam_cli.atomic import write_files_atomically
    from smartbeam_cli.errors import OutputError

    buf = io.BytesIO()
    np.savez(buf, **result, **{_CHECK: np.frombuffer(_digest(key, result).encode(), np.uint8)})
    try:
        write_files_atomically(folder, {path.name: buf.getvalue()})
    except OutputError:
        pass  # an unwritable cache only costs time
    return result


def marked(kind: str, inputs: dict) -> bool:
    """Whether :func:`mark` was called with the same ``inputs`` (False with the cache off)."""
    folder = cache_dir()
    if folder is None:
        return False
    key = f"{kind}-{_key(kind, inputs)}"
    try:
        return (folder / f"{key}.mark").read_text(encoding="ascii") == key
    except (OSError, UnicodeDecodeError):
        return False


def mark(kind: str, inputs: dict) -> None:
    """Remember that ``inputs`` were seen (a small file; an unwritable cache is ignored)."""
    folder = cache_dir()
    if folder is None or marked(kind, inputs):
        return
    from smartbeam_cli.atomic import write_files_atomically
    from smartbeam_cli.errors import OutputError

    key = f"{kind}-{_key(kind, inputs)}"
    try:
        write_files_atomically(folder, {f"{key}.mark": key})
    except OutputError:
        pass
