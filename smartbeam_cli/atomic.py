"""Writing results safely: locked, atomic replacement of result folders and files.

It imports nothing of smartbeam's but its errors, so every module may use it. What it
may touch: only the output folder it is given and, inside that folder's parent,
its own hidden staging entries (``.smartbeam-tmp-*``). It never removes anything it
did not stage itself, except stale staging entries that a killed smartbeam process left
(recognised by their name and by nobody holding their lock).

How a result folder is replaced (:func:`write_folder_atomically`):

1. Under an exclusive ``flock`` on the parent folder, a staging folder
   ``.smartbeam-tmp-<name>.<random>`` is made beside the target and locked by its
   writer for as long as it lives.
2. The files are written into it (each flushed to disk), without the parent lock,
   so concurrent writers of different folders do not wait for each other's I/O.
3. Under the parent lock again: stale staging entries (whose lock nobody holds:
   their process died) are removed, the existing folder is checked to hold only
   files smartbeam writes there, and the staging folder and the target are
   exchanged in one ``renameat2(RENAME_EXCHANGE)`` (Linux; ``renamex_np(RENAME_SWAP)``
   on macOS). The old folder, now at the staging path, is removed.

A reader that looks the folder up by its path sees the old folder or the new one,
complete, and never neither. Writers of one folder are serialised by the lock, so the
last to finish wins whole. Where no exchange is available (another OS, or a file system
that refuses it), the old folder is renamed away and the new one renamed in, still
under the lock: a reader may then find the folder missing for that instant.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import fnmatch
import json
import os
import shutil
import sys
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path

from smartbeam_cli.errors import OutputError

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows: no advisory locks on folders
    fcntl = None

#: Prefix of every staging entry (folder or file) smartbeam makes; hidden, and named so
#: that no result of a user's can be mistaken for one.
STAGING_PREFIX = ".smartbeam-tmp-"


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


#: Mode of written files: what a plain open() would give (mkstemp's is 0600).
FILE_MODE = 0o666 & ~_umask()
#: Mode of written folders: what a plain mkdir() would give (mkdtemp's is 0700).
FOLDER_MODE = 0o777 & ~_umask()


def _write(path, content: str | bytes) -> None:
    """Write text (UTF-8, no newline translation) or bytes, flush to disk, set FILE_MODE."""
    if isinstance(content, bytes):
        fh = open(path, "wb")
    else:
        fh = open(path, "w", encoding="utf-8", newline="")
    with fh:
        fh.write(content)
        fh.flush()
        os.fsync(fh.fileno())
    os.chmod(path, FILE_MODE)


def _output_error(exc: OSError, where: Path) -> OutputError:
    return OutputError(f"cannot write results: {exc.strerror or exc}", source=str(where))


# --------------------------------------------------------------------------- locks


@contextlib.contextmanager
def _locked(folder: Path) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``folder`` itself (no lock file is left behind)."""
    if fcntl is None:  # pragma: no cover
        yield
        return
    fd = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # closing releases the lock


def _hold(path: Path) -> int | None:
    """Open ``path`` and lock it for this process's lifetime of the fd; the fd."""
    if fcntl is None:  # pragma: no cover
        return None
    fd = os.open(path, os.O_RDONLY)
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    return fd


def _release(fd: int | None) -> None:
    if fd is not None:
        os.close(fd)


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()


def _clean_stale(folder: Path) -> list[str]:
    """Remove staging entries in ``folder`` whose writer died; return their names.

    A live writer holds an ``flock`` on its staging entry; the kernel drops it when the
    process ends, however it ends (SIGKILL included). Call with ``folder`` locked.
    """
    removed = []
    if fcntl is None:  # pragma: no cover - without locks, liveness cannot be told
        return removed
    try:
        entries = [e for e in os.scandir(folder) if e.name.startswith(STAGING_PREFIX)]
    except OSError:
        return removed
    for entry in entries:
        path = Path(entry.path)
        try:
            fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
        except OSError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            continue  # a live writer's
        try:
            _remove(path)
            removed.append(entry.name)
        finally:
            os.close(fd)
    return removed


# --------------------------------------------------------------------------- exchange


def _libc_exchange():
    try:
        libc = ctypes.CDLL(None, use_errno=True)
    except OSError:  # pragma: no cover
        return None
    if sys.platform.startswith("linux") and hasattr(libc, "renameat2"):
        fn = libc.renameat2
        fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p,
                       ctypes.c_uint]
        return lambda a, b: fn(-100, a, -100, b, 2)  # AT_FDCWD, RENAME_EXCHANGE
    if sys.platform == "darwin" and hasattr(libc, "renamex_np"):  # pragma: no cover
        fn = libc.renamex_np
        fn.argtypes = [ctypes.c_char_p, ctypes.c_char_p, ctypes.c_uint]
        return lambda a, b: fn(a, b, 2)  # RENAME_SWAP
    return None  # pragma: no cover


_EXCHANGE = _libc_exchange()


def _exchange(a: Path, b: Path) -> bool:
    """Swap two existing paths in one atomic step; False where the system cannot."""
    if _EXCHANGE is None:  # pragma: no cover
        return False
    if _EXCHANGE(os.fsencode(a), os.fsencode(b)) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False  # e.g. a file system without RENAME_EXCHANGE
    raise OSError(err, os.strerror(err), str(b))


def _fsync_dir(folder: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


# --------------------------------------------------------------------------- folders


def _resolved(target: Path) -> Path:
    """``target`` with its parent's symbolic links resolved and ``.``/``..`` folded."""
    target = Path(os.path.abspath(target))
    if not target.name:
        raise OutputError("is the file-system root; refusing to replace it", source=str(target))
    return target.parent.resolve() / target.name


def check_replaceable(target: Path, replaces: Iterable[str], anchors=()) -> None:
    """See :func:`_check_replaceable`; an unusable path (too long, say) is an OutputError."""
    try:
        _check_replaceable(target, replaces, anchors)
    except OSError as exc:
        raise _output_error(exc, Path(target)) from None


def _is_anchor(path: Path, keys: tuple[str, ...]) -> bool:
    """``path`` is a small JSON object holding ``keys``: a document smartbeam wrote."""
    try:
        if not path.is_file() or path.stat().st_size > 64 * 2**20:
            return False
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return False
    return isinstance(doc, dict) and all(k in doc for k in keys)


def _check_replaceable(target: Path, replaces: Iterable[str], anchors=()) -> None:
    """Refuse unless ``target`` is absent or a folder holding only names in ``replaces``.

    Parameters
    ----------
    target : Path
        The folder a command would replace as a whole.
    replaces : iterable of str
        ``fnmatch`` patterns of the entries smartbeam writes into such a folder.
    anchors : sequence of (str, tuple of str)
        Documents that identify such a folder: a relative path and the keys of the JSON
        object smartbeam writes there (a run's ``metrics.json`` with its provenance). A
        folder that holds anything must hold one of them, so that a user's own
        ``metrics.json`` in a folder of that name is never taken for smartbeam's.

    Raises
    ------
    OutputError
        ``target`` is a file, a symbolic link, or a folder holding anything else
        (a user's own folder passed as ``--out``, say): it is never replaced.
    """
    target = Path(target)
    if target.is_symlink():
        raise OutputError("is a symbolic link; refusing to replace it", source=str(target))
    if not target.exists():
        return
    if not target.is_dir():
        raise OutputError("exists and is not a folder; refusing to replace it", source=str(target))
    patterns = tuple(replaces)
    try:
        names = sorted(os.listdir(target))
    except OSError as exc:
        raise _output_error(exc, target) from None
    foreign = [n for n in names if not any(fnmatch.fnmatchcase(n, p) for p in patterns)]
    if foreign:
        shown = ", ".join(repr(n) for n in foreign[:3]) + (", ..." if len(foreign) > 3 else "")
        noun = "entry" if len(foreign) == 1 else "entries"
        raise OutputError(f"holds {len(foreign)} {noun} smartbeam does not write there "
                          f"({shown}); refusing to replace it (choose another --out)",
                          source=str(target))
    if anchors and any(not n.startswith(STAGING_PREFIX) for n in names) and not any(
            _is_anchor(target / rel, keys) for rel, keys in anchors):
        wanted = " or ".join(rel for rel, _ in anchors)
        raise OutputError(f"holds files named like smartbeam's but no {wanted} written by "
                          "smartbeam: they may be a user's; refusing to replace it (choose "
                          "another --out)", source=str(target))


def write_folder_atomically(target: Path, files: dict[str, str | bytes],
                            replaces: Iterable[str] | None = None, anchors=()) -> None:
    """Write ``files`` (name -> text or bytes) as the folder ``target``, replacing it as a whole.

    See the module docstring for how. Safe against concurrent writers (serialised) and
    readers (never a missing or half-written folder), and against a crash or SIGKILL at
    any point (the old folder or the new one is in place; staging left by a killed
    writer is removed by the next write in the same parent folder).

    Parameters
    ----------
    target : Path
        Folder to write.
    files : dict
        File name -> content (``str``, written as UTF-8, or ``bytes``).
    replaces : iterable of str, optional
        ``fnmatch`` patterns of what an existing ``target`` may hold to be replaced
        (default: the names in ``files``). Anything else there is a user's, and the
        folder is then refused, never removed.

    Raises
    ------
    OutputError
        ``target`` cannot be written, or is not smartbeam's to replace.
    """
    shown = Path(target)  # errors name the path as the user gave it
    target = _resolved(target)
    patterns = tuple(files) if replaces is None else tuple(replaces)
    check_replaceable(shown, patterns, anchors)
    parent = target.parent
    _check_ancestors(shown.parent)
    stage, held = None, None
    try:
        parent.mkdir(parents=True, exist_ok=True)
        with _locked(parent):
            stage = Path(tempfile.mkdtemp(prefix=f"{STAGING_PREFIX}{target.name[:40]}.",
                                          dir=parent))
            held = _hold(stage)
        os.chmod(stage, FOLDER_MODE)
        for name, content in files.items():
            _write(stage / name, content)
        with _locked(parent):
            _clean_stale(parent)
            check_replaceable(shown, patterns, anchors)  # again: another may have written
            if target.exists():
                if not _exchange(stage, target):  # pragma: no cover - no RENAME_EXCHANGE
                    old = Path(tempfile.mkdtemp(prefix=f"{STAGING_PREFIX}{target.name[:40]}.",
                                                dir=parent))
                    os.rename(target, old / target.name)
                    os.rename(stage, target)
                    stage = old
                # ``stage`` now holds the old folder: remove it before anyone else can look.
                _remove(stage)
            else:
                os.rename(stage, target)
            stage = None
            _fsync_dir(parent)
    except OSError as exc:
        raise _output_error(exc, shown) from None
    finally:
        _release(held)
        if stage is not None:
            _remove(stage)


def _check_ancestors(folder: Path) -> None:
    """Refuse a folder path one of whose existing ancestors is a file."""
    try:
        for p in (folder, *folder.parents):
            if p.exists() or p.is_symlink():
                if not p.is_dir():
                    raise OutputError("exists and is not a folder", source=str(p))
                return
    except OSError as exc:
        raise _output_error(exc, folder) from None


def _stage_file(folder: Path, name: str) -> tuple[Path, int | None]:
    """A new staging file for ``name`` in ``folder``, and the fd holding its lock.

    Made under the folder's lock, so that no cleaner sees it before it is held.
    """
    with _locked(folder):
        fd, tmp = tempfile.mkstemp(prefix=f"{STAGING_PREFIX}{name[:40]}.", dir=folder)
        os.close(fd)
        return Path(tmp), _hold(Path(tmp))


def write_files_atomically(folder: Path, files: dict[str, str | bytes]) -> None:
    """Write each file of ``files`` into ``folder`` by locked temp file + rename (per file).

    Each file is replaced whole; writers of one folder are serialised while they
    rename, and a temp file left by a killed writer is removed by the next write.
    """
    folder = Path(folder)
    _check_ancestors(folder)
    for name, content in files.items():
        tmp, held = None, None
        try:
            folder.mkdir(parents=True, exist_ok=True)
            tmp, held = _stage_file(folder, name)
            _write(tmp, content)
            with _locked(folder):
                _clean_stale(folder)
                os.replace(tmp, folder / name)
                tmp = None
        except OSError as exc:
            raise _output_error(exc, folder / name) from None
        finally:
            _release(held)
            if tmp is not None:
                with contextlib.suppress(OSError):
                    tmp.unlink()


# --------------------------------------------------------------------------- owned files


def _digest(data: bytes) -> str:
    import hashlib

    return hashlib.sha256(data).hexdigest()


def _manifest(folder: Path, name: str) -> dict[str, list[str]]:
    try:
        doc = json.loads((folder / name).read_text(encoding="utf-8"))
    except FileNotFoundError:
        return {}
    except (OSError, UnicodeDecodeError, ValueError):
        raise OutputError("is not a manifest smartbeam wrote; refusing to trust it (remove it "
                          "yourself or choose another --out)", source=str(folder / name)) from None
    if not (isinstance(doc, dict) and all(isinstance(v, list) for v in doc.values())):
        raise OutputError("is not a manifest smartbeam wrote", source=str(folder / name))
    return doc


def check_owned(folder: Path, names: Iterable[str], manifest: str) -> None:
    """Refuse unless every existing file of ``names`` in ``folder`` is one smartbeam wrote.

    smartbeam records what it wrote there in the JSON ``manifest`` (name -> SHA-256s);
    a file of the same name that is not listed, or was changed since, is a user's.

    Raises
    ------
    OutputError
        Naming the first such file.
    """
    folder = Path(folder)
    try:
        if not folder.exists():
            return
    except OSError as exc:
        raise _output_error(exc, folder) from None
    known = _manifest(folder, manifest)
    for name in names:
        path = folder / name
        if not (path.exists() or path.is_symlink()):
            continue
        if path.is_symlink() or not path.is_file():
            raise OutputError("exists and is not a file smartbeam wrote; refusing to replace "
                              "it", source=str(path))
        try:
            digest = _digest(path.read_bytes())
        except OSError as exc:
            raise _output_error(exc, path) from None
        if digest not in known.get(name, []):
            raise OutputError("was not written by smartbeam here, or was changed since; "
                              "refusing to replace it (move it, or choose another --out)",
                              source=str(path))


def write_owned_files(folder: Path, files: dict[str, str | bytes], manifest: str) -> None:
    """Replace a set of files in ``folder`` that smartbeam owns (see :func:`check_owned`).

    Every file is staged first; then, under the folder's lock, the manifest is widened
    to accept the old and the new content, the files are renamed into place, and the
    manifest is narrowed to the new content. A crash at any point leaves each file
    whole (old or new) and every one of them still recognised as smartbeam's.
    """
    folder = Path(folder)
    _check_ancestors(folder)
    check_owned(folder, files, manifest)
    data = {n: c.encode("utf-8") if isinstance(c, str) else c for n, c in files.items()}
    staged: dict[str, Path] = {}
    held: list[int | None] = []
    try:
        folder.mkdir(parents=True, exist_ok=True)
        for name in data:
            staged[name], fd = _stage_file(folder, name)
            held.append(fd)
        for name, content in data.items():
            _write(staged[name], content)
        with _locked(folder):
            _clean_stale(folder)
            check_owned(folder, files, manifest)  # again, under the lock
            known = _manifest(folder, manifest)
            wide = {n: sorted(set(known.get(n, [])) | ({_digest(data[n])} if n in data
                                                       else set())) for n in {*known, *data}}
            _replace_text(folder, manifest, json.dumps(wide, indent=1, sort_keys=True) + "\n")
            for name in data:
                os.replace(staged.pop(name), folder / name)
            narrow = {**known, **{n: [_digest(c)] for n, c in data.items()}}
            _replace_text(folder, manifest, json.dumps(narrow, indent=1, sort_keys=True) + "\n")
            _fsync_dir(folder)
    except OSError as exc:
        raise _output_error(exc, folder) from None
    finally:
        for fd in held:
            _release(fd)
        for tmp in staged.values():
            with contextlib.suppress(OSError):
                tmp.unlink()


def _replace_text(folder: Path, name: str, text: str) -> None:
    """Write one small file by temp file + rename (the caller holds the folder's lock)."""
    fd, tmp = tempfile.mkstemp(prefix=f"{STAGING_PREFIX}{name[:40]}.", dir=folder)
    os.close(fd)
    try:
        _write(tmp, text)
        os.replace(tmp, folder / name)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
