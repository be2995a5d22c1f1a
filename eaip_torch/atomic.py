"""Writing files whole or not at all: the package's one atomic writer.

Every file the package writes (models, metrics, figures, recordings, reports) goes through
`atomic_file` (or `write_atomic`, its one-call form): the bytes go to a temporary
file beside the target, are flushed and fsynced, the temporary file is renamed over the target,
and the folder is fsynced so that the rename itself survives a power cut. A failure at any
point leaves the old file (or nothing), never half a file. `atomic_dir` does the same for
a folder of files (the CSV and ROS bag writers).

A writer that is killed (``kill -9``, a power cut) leaves its temporary behind: a hidden
``.<name>.<pid>-<random>.tmp`` beside the target. The next write of the same target removes such
leftovers once they are stale: untouched for a minute and written by a process that is no
longer running on this machine, or untouched for a day whatever wrote them. A temporary that a
running writer still holds is never removed.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

# A temporary of a writer that is no longer running is stale once it has been untouched this
# long (the margin covers a writer on another machine sharing the folder, whose process this
# machine cannot see); any temporary is stale after STALE_ANY_S.
STALE_DEAD_S = 60.0
STALE_ANY_S = 24 * 3600.0


def _temp_beside(path: Path, suffix: str) -> Path:
    # Beside the target, so that the final os.replace is a rename within one file system. The
    # writer's pid in the name tells a later writer whether it is still running.
    return path.with_name(f".{path.name}.{os.getpid()}-{uuid.uuid4().hex[:12]}{suffix}")


def _running(pid: int) -> bool:
    """Whether process ``pid`` runs on this machine; True where that cannot be told."""
    if os.name != "posix":
        return True  # os.kill(pid, 0) is not a probe on Windows
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, ValueError):
        return True
    return True


def _last_touched(p: Path) -> float:
    if p.is_dir() and not p.is_symlink():
        return max([p.lstat().st_mtime, *(f.lstat().st_mtime for f in p.rglob("*"))])
    return p.lstat().st_mtime


def remove_stale_temporaries(path: str | os.PathLike) -> list[Path]:
    """Remove the stale temporaries that killed writes of ``path`` left beside it (see the
    module doc): the hidden ``.<name>.[<pid>-]<12 hex>.tmp`` files or folders. Returns those
    removed; one that cannot be removed (or changes meanwhile) is left."""
    path = Path(path)
    pattern = re.compile(rf"\.{re.escape(path.name)}\.(?:(\d+)-)?[0-9a-f]{{12}}\.tmp")
    removed = []
    try:
        siblings = list(path.parent.iterdir())
    except OSError:
        return removed
    now = time.time()
    for p in siblings:
        m = pattern.fullmatch(p.name)
        if m is None:
            continue
        try:
            age = now - _last_touched(p)
            pid = None if m.group(1) is None else int(m.group(1))
            writer_gone = pid is not None and pid != os.getpid() and not _running(pid)
            if not (age > STALE_ANY_S or (age > STALE_DEAD_S and writer_gone)):
                continue
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()
            removed.append(p)
        except OSError:
            continue
    return removed


def fsync_dir(folder: str | os.PathLike) -> None:
    """Flush a folder's entries (a rename into it) to disk; a no-op where the platform cannot
    open folders (Windows)."""
    try:
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:  # some file systems refuse fsync on a folder; the rename is still atomic
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike, overwrite: bool = True) -> Iterator[BinaryIO]:
    """Yield a binary file beside ``path`` that replaces ``path`` only once it is complete.

    The result gets the usual permissions (0666 less the umask), not a temporary file's 0600.
    ``overwrite=False`` refuses (``FileExistsError``) to replace an existing file; a ``path``
    that is a folder is refused (``IsADirectoryError``) before anything is written.
    """
    path = Path(path)
    if path.is_dir():  # the rename would fail only after the whole file was written
        raise IsADirectoryError(
            f"{path} is a folder: give the path of a file to write (e.g. {path / 'model.pt'})"
        )
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass overwrite=True to replace it")
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path)
    tmp = _temp_beside(path, ".tmp")
    try:
        with open(tmp, "xb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def write_atomic(path: str | os.PathLike, data: str | bytes, overwrite: bool = True) -> Path:
    """Write ``data`` (text as UTF-8, or bytes) to ``path`` through `atomic_file`."""
    if not isinstance(data, str | bytes | bytearray | memoryview):
        raise TypeError(f"data must be str or bytes, got {type(data).__name__}")
    with atomic_file(path, overwrite) as fh:
        fh.write(data.encode("utf-8") if isinstance(data, str) else data)
    return Path(path)


@contextlib.contextmanager
def atomic_dir(folder: str | os.PathLike, overwrite: bool) -> Iterator[Path]:
    """Yield an empty folder beside ``folder`` that is renamed to ``folder`` once complete.

    An existing ``folder`` is moved aside first and deleted only after the new one is in place,
    so a failure at any point leaves either the old folder or none, never a partial one. The
    files written into the yielded folder, the folder and its parent are fsynced before and
    after the rename.
    """
    folder = Path(folder)
    if folder.exists():
        if not folder.is_dir():
            raise FileExistsError(f"{folder} exists and is not a folder")
        if not overwrite and any(folder.iterdir()):
            raise FileExistsError(f"{folder} exists and is not empty; pass overwrite=True")
    folder.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(folder)
    tmp = _temp_beside(folder, ".tmp")
    tmp.mkdir()
    try:
        yield tmp
        for f in sorted(tmp.rglob("*")):  # however they were written, every file is on disk
            if f.is_file():
                with open(f, "rb+") as fh:
                    os.fsync(fh.fileno())
            elif f.is_dir():
                fsync_dir(f)
        fsync_dir(tmp)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    trash = None
    try:
        if folder.exists():
            trash = _temp_beside(folder, ".old")
            trash.mkdir()
            os.replace(folder, trash / folder.name)
        os.replace(tmp, folder)
        fsync_dir(folder.parent)
    except BaseException:
        if trash is not None and (trash / folder.name).exists() and not folder.exists():
            os.replace(trash / folder.name, folder)
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        if trash is not None:
            shutil.rmtree(trash, ignore_errors=True)
