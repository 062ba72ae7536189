"""Writing results safely: locked, atomic replacement of result folders and files.

It imports nothing of smartbeam's but its errors, so every module may use it. What it
may touch: only the output folder it is given and, inside that folder's parent,
its own hidden staging folders (``.smartbeam-tmp-*``). It removes only what it can
prove it wrote, never by name alone:

- a result folder is replaced only if every entry in it is accounted for: a file
  listed, with its SHA-256, in the folder's manifest (:data:`MANIFEST`, written with
  the folder), a subfolder that is itself accounted for (a sweep's journal), or one
  of smartbeam's staging folders; a folder holding anything else (a user's file, a
  user's folder named like a result, an edited result) is refused, never touched;
- a staging folder left by a killed process is removed only if nobody holds its lock
  (its writer died) and it holds smartbeam's staging mark (:data:`STAGE_MARK`) or is
  itself an accounted-for result folder (the old folder of an exchange) or empty.
  An entry a user named with the staging prefix is never removed.

How a result folder is replaced (:func:`write_folder_atomically`):

1. Under an exclusive ``flock`` on the parent folder, a staging folder
   ``.smartbeam-tmp-<name>.<random>`` is made beside the target, marked as
   smartbeam's, and locked by its writer for as long as it lives.
2. The files and their manifest are written into it (each flushed to disk), without
   the parent lock, so concurrent writers of different folders do not wait for each
   other's I/O.
3. Under the parent lock again: stale staging folders (whose lock nobody holds:
   their process died) are removed, the existing folder is checked to hold only
   what its manifest accounts for, the mark is removed, and the staging folder and
   the target are exchanged in one ``renameat2(RENAME_EXCHANGE)`` (Linux;
   ``renamex_np(RENAME_SWAP)`` on macOS). The old folder, now at the staging path,
   is removed.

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
import hashlib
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

#: Prefix of every staging folder smartbeam makes; hidden. The name alone proves
#: nothing (a user may name anything so): see :data:`STAGE_MARK`.
STAGING_PREFIX = ".smartbeam-tmp-"
#: The file every staging folder holds while it is being written, with :data:`_MARK_TEXT`.
STAGE_MARK = ".smartbeam-staging"
_MARK_TEXT = "smartbeam staging folder: removed when its writer finishes or is found dead\n"
#: What smartbeam wrote into a result folder: JSON, file name -> list of SHA-256 digests.
MANIFEST = ".smartbeam-manifest.json"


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
    """Remove one of smartbeam's own folders (or files), its staging mark last.

    So that a process killed half-way leaves a folder that still holds the mark, which
    the next write recognises as smartbeam's and removes (:func:`_clean_stale`).
    """
    if not (path.is_dir() and not path.is_symlink()):
        with contextlib.suppress(FileNotFoundError):
            path.unlink()
        return
    with contextlib.suppress(OSError):
        for entry in os.scandir(path):
            if entry.name == STAGE_MARK:
                continue
            if entry.is_dir(follow_symlinks=False):
                shutil.rmtree(entry.path, ignore_errors=True)
            else:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(entry.path)
    shutil.rmtree(path, ignore_errors=True)


def _is_staging(path: Path) -> bool:
    """``path`` is a folder that smartbeam is staging (it holds the staging mark)."""
    mark = path / STAGE_MARK
    try:
        return (path.is_dir() and not path.is_symlink() and mark.is_file()
                and not mark.is_symlink() and mark.stat().st_size <= 4096
                and mark.read_text(encoding="utf-8") == _MARK_TEXT)
    except (OSError, UnicodeDecodeError):
        return False


def _clean_stale(folder: Path) -> list[str]:
    """Remove staging folders in ``folder`` whose writer died and that are provably ours.

    A live writer holds an ``flock`` on its staging folder; the kernel drops it when
    the process ends, however it ends (SIGKILL included). An unlocked entry with the
    staging prefix is removed only if it is an empty folder, holds the staging mark,
    or is a result folder every entry of which its manifest accounts for (the old
    folder of an exchange); anything else of that name is a user's, and stays. Call
    with ``folder`` locked. Returns the removed names.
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
        if entry.is_symlink() or not entry.is_dir():
            continue  # smartbeam stages only folders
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
            if _is_staging(path) or _unaccounted(path) == []:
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


def _digest(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _read_manifest(path: Path) -> dict[str, list[str]] | None:
    """The manifest at ``path``: None if it is absent or not one smartbeam wrote."""
    try:
        if path.is_symlink() or not path.is_file() or path.stat().st_size > 64 * 2**20:
            return None
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    if not (isinstance(doc, dict) and all(isinstance(v, list) and all(isinstance(d, str)
                                                                        for d in v)
                                          for v in doc.values())):
        return None
    return doc


#: How deep accounted-for subfolders may nest (a sweep's journal is one level).
_MAX_DEPTH = 4


def _unaccounted(folder: Path, depth: int = 0) -> list[str]:
    """The entries of ``folder`` smartbeam cannot prove it wrote there (empty: all are).

    An entry is accounted for if it is the manifest, a regular file whose current
    SHA-256 the manifest lists under its name, a subfolder that is itself accounted
    for, or a staging folder of smartbeam's. Raises OSError if ``folder`` cannot be read.
    """
    names = sorted(os.listdir(folder))
    doc = _read_manifest(folder / MANIFEST)
    known = doc or {}
    foreign = []
    for name in names:
        path = folder / name
        if name == MANIFEST and doc is not None:
            continue
        if path.is_symlink():
            foreign.append(name)
        elif path.is_dir():
            if name.startswith(STAGING_PREFIX) and _is_staging(path):
                continue
            if depth >= _MAX_DEPTH or _unaccounted(path, depth + 1):
                foreign.append(name)
        elif not (path.is_file() and name in known and _file_digest(path) in known[name]):
            foreign.append(name)
    return foreign


def check_replaceable(target: Path) -> None:
    """Refuse unless ``target`` is absent, or a folder all of whose entries smartbeam wrote.

    What smartbeam wrote is what the folder's manifest lists, with the content it had
    (see the module docstring); a file a user added, edited or named like a result,
    a user's folder, or a folder written by a smartbeam older than the manifests is
    refused, and nothing is touched.

    Raises
    ------
    OutputError
        ``target`` is a file, a symbolic link, or a folder holding anything smartbeam
        cannot prove it wrote: it is never replaced.
    """
    target = Path(target)
    try:
        parent = _resolved(target).parent
        if fcntl is None or not parent.is_dir():
            _check_replaceable(target)
            return
        # Under the parent's lock: a writer exchanging the folder meanwhile would show
        # this check a manifest of one folder and the files of the other.
        with _locked(parent):
            _check_replaceable(target)
    except OSError as exc:
        raise _output_error(exc, target) from None


def _check_replaceable(target: Path) -> None:
    """:func:`check_replaceable`, for a caller that holds the parent's lock."""
    try:
        if target.is_symlink():
            raise OutputError("is a symbolic link; refusing to replace it", source=str(target))
        if not target.exists():
            return
        if not target.is_dir():
            raise OutputError("exists and is not a folder; refusing to replace it",
                              source=str(target))
        foreign = _unaccounted(target)
    except OSError as exc:
        raise _output_error(exc, target) from None
    if foreign:
        shown = ", ".join(repr(n) for n in foreign[:3]) + (", ..." if len(foreign) > 3 else "")
        noun = "entry" if len(foreign) == 1 else "entries"
        why = ("but no manifest of what smartbeam wrote there: they may be a user's (or an "
               "older smartbeam's results)" if _read_manifest(target / MANIFEST) is None else
               "that smartbeam did not write there or that changed since: they may be a user's")
        raise OutputError(f"holds {len(foreign)} {noun} ({shown}) {why}; refusing to replace "
                          "it (move them, or choose another --out)", source=str(target))


def _missing_ancestors(folder: Path) -> list[Path]:
    """``folder`` and its ancestors that do not exist yet, innermost first."""
    missing = []
    for p in (folder, *folder.parents):
        if p.exists() or p.is_symlink():
            break
        missing.append(p)
    return missing


def _remove_made(made: list[Path]) -> None:
    """Remove the folders this write made (innermost first), where they are still empty."""
    for p in made:
        try:
            os.rmdir(p)
        except OSError:
            return


def _new_stage(folder: Path, name: str) -> Path:
    """A new marked staging folder for ``name`` in ``folder`` (call with ``folder`` locked)."""
    stage = Path(tempfile.mkdtemp(prefix=f"{STAGING_PREFIX}{name[:40]}.", dir=folder))
    try:
        _write(stage / STAGE_MARK, _MARK_TEXT)
    except BaseException:
        _remove(stage)
        raise
    return stage


def _manifest_json(doc: dict[str, list[str]]) -> str:
    """A manifest's text: file name -> its accepted SHA-256s."""
    return json.dumps(doc, indent=1, sort_keys=True) + "\n"


def _manifest_text(files: dict[str, bytes]) -> str:
    return _manifest_json({n: [_digest(c)] for n, c in files.items()})


def _as_bytes(files: dict[str, str | bytes]) -> dict[str, bytes]:
    return {n: c.encode("utf-8") if isinstance(c, str) else c for n, c in files.items()}


def write_folder_atomically(target: Path, files: dict[str, str | bytes]) -> None:
    """Write ``files`` (name -> text or bytes) as the folder ``target``, replacing it as a whole.

    See the module docstring for how. Safe against concurrent writers (serialised) and
    readers (never a missing or half-written folder), and against a crash or SIGKILL at
    any point (the old folder or the new one is in place; staging left by a killed
    writer is removed by the next write in the same parent folder). The folder gets a
    manifest (:data:`MANIFEST`) of what was written, which is what lets a later write
    replace it.

    Parameters
    ----------
    target : Path
        Folder to write.
    files : dict
        File name -> content (``str``, written as UTF-8, or ``bytes``). A name may
        hold one ``/``: the file then goes into that subfolder, which gets a manifest
        of its own (a sweep's journal).

    Raises
    ------
    OutputError
        ``target`` cannot be written, or is not smartbeam's to replace
        (:func:`check_replaceable`).
    """
    shown = Path(target)  # errors name the path as the user gave it
    target = _resolved(target)
    check_replaceable(shown)
    parent = target.parent
    check_ancestors(shown.parent)
    data = _as_bytes(files)
    groups: dict[str, dict[str, bytes]] = {}
    for name, content in data.items():
        sub, _, base = name.rpartition("/")
        groups.setdefault(sub, {})[base] = content
    stage, held, made = None, None, _missing_ancestors(parent)
    try:
        parent.mkdir(parents=True, exist_ok=True)
        with _locked(parent):
            stage = _new_stage(parent, target.name)
            held = _hold(stage)
        os.chmod(stage, FOLDER_MODE)
        for sub, group in sorted(groups.items()):
            where = stage / sub if sub else stage
            if sub:
                where.mkdir(mode=FOLDER_MODE)
            for name, content in group.items():
                _write(where / name, content)
            _write(where / MANIFEST, _manifest_text(group))
        with _locked(parent):
            _clean_stale(parent)
            _check_replaceable(shown)  # again: another may have written
            # Unmarked, the stage is still provably ours: its manifest accounts for it.
            os.unlink(stage / STAGE_MARK)
            if target.exists():
                if not _exchange(stage, target):  # pragma: no cover - no RENAME_EXCHANGE
                    old = _new_stage(parent, target.name)
                    os.rename(target, old / target.name)
                    os.rename(stage, target)
                    stage = old
                # ``stage`` now holds the old folder: mark it as smartbeam's staging again
                # (a kill while it is removed leaves it recognisable), then remove it.
                _write(stage / STAGE_MARK, _MARK_TEXT)
                _remove(stage)
            else:
                os.rename(stage, target)
            stage = None
            _fsync_dir(parent)
            made = []
    except OSError as exc:
        raise _output_error(exc, shown) from None
    finally:
        _release(held)
        if stage is not None:
            _remove(stage)
        _remove_made(made)


def check_ancestors(folder: Path) -> None:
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
    """A new marked staging folder for file ``name`` in ``folder``, and the fd of its lock.

    Made under the folder's lock, so that no cleaner sees it before it is held. The
    file is written as ``<stage>/<name>`` and renamed out of it into place.
    """
    with _locked(folder):
        stage = _new_stage(folder, name)
        return stage, _hold(stage)


def write_files_atomically(folder: Path, files: dict[str, str | bytes]) -> None:
    """Write each file of ``files`` into ``folder`` by locked staging + rename (per file).

    Each file is replaced whole; writers of one folder are serialised while they
    rename, and a staging folder left by a killed writer is removed by the next write.
    For a cache, whose files are recomputed when they are missing: nothing checks
    whose a replaced file was (see :func:`write_owned_files`).
    """
    folder = Path(folder)
    check_ancestors(folder)
    made = _missing_ancestors(folder)
    for name, content in files.items():
        stage, held = None, None
        try:
            folder.mkdir(parents=True, exist_ok=True)
            stage, held = _stage_file(folder, name)
            _write(stage / name, content)
            with _locked(folder):
                _clean_stale(folder)
                os.replace(stage / name, folder / name)
                made = []
        except OSError as exc:
            raise _output_error(exc, folder / name) from None
        finally:
            _release(held)
            if stage is not None:
                _remove(stage)
            _remove_made(made)


# --------------------------------------------------------------------------- owned files


def _manifest(folder: Path, name: str) -> dict[str, list[str]]:
    path = folder / name
    if not (path.exists() or path.is_symlink()):
        return {}
    doc = _read_manifest(path)
    if doc is None:
        raise OutputError("is not a manifest smartbeam wrote; refusing to trust it (remove it "
                          "yourself or choose another --out)", source=str(path))
    return doc


def check_owned(folder: Path, names: Iterable[str], manifest: str = MANIFEST) -> None:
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
            digest = _file_digest(path)
        except OSError as exc:
            raise _output_error(exc, path) from None
        if digest not in known.get(name, []):
            raise OutputError("was not written by smartbeam here, or was changed since; "
                              "refusing to replace it (move it, or choose another --out)",
                              source=str(path))


def write_owned_files(folder: Path, files: dict[str, str | bytes],
                      manifest: str = MANIFEST, remove: Iterable[str] = ()) -> None:
    """Replace a set of files in ``folder`` that smartbeam owns (see :func:`check_owned`).

    Every file is staged first; then, under the folder's lock, the manifest is widened
    to accept the old and the new content, the files are renamed into place, and the
    manifest is narrowed to the new content. A crash at any point leaves each file
    whole (old or new) and every one of them still recognised as smartbeam's.

    ``remove`` names files of an earlier write that this one does not replace (a study
    with no best writes no tuned.yaml): those present are removed and unlisted in the
    same step, so the last write's are not left beside this one's. Like the files
    written, each must be smartbeam's, or nothing is done.
    """
    folder = Path(folder)
    check_ancestors(folder)
    gone = [n for n in remove if n not in files and (
        (folder / n).exists() or (folder / n).is_symlink())]
    check_owned(folder, [*files, *gone], manifest)
    data = _as_bytes(files)
    stage, held, made = None, None, _missing_ancestors(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        stage, held = _stage_file(folder, "files")
        for name, content in data.items():
            _write(stage / name, content)
        with _locked(folder):
            _clean_stale(folder)
            check_owned(folder, [*files, *gone], manifest)  # again, under the lock
            known = _manifest(folder, manifest)
            wide = {n: sorted(set(known.get(n, [])) | ({_digest(data[n])} if n in data
                                                       else set())) for n in {*known, *data}}
            _replace_text(stage, folder, manifest, _manifest_json(wide))
            for name in data:
                os.replace(stage / name, folder / name)
            for name in gone:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(folder / name)
            narrow = {n: d for n, d in {**known, **{n: [_digest(c)] for n, c in data.items()}}
                      .items() if n not in gone}
            _replace_text(stage, folder, manifest, _manifest_json(narrow))
            _fsync_dir(folder)
            made = []
    except OSError as exc:
        raise _output_error(exc, folder) from None
    finally:
        _release(held)
        if stage is not None:
            _remove(stage)
        _remove_made(made)


def _replace_text(stage: Path, folder: Path, name: str, text: str) -> None:
    """Write one small file through ``stage`` into ``folder`` (the caller holds the lock)."""
    _write(stage / name, text)
    os.replace(stage / name, folder / name)

