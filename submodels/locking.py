"""One writer per directory: an exclusive OS file lock on a directory, the one mechanism every writer uses.

A writer of a run directory, a reproduce/study/sweep output or a subject workspace holds
:func:`lock_directory` on it for as long as it writes. The lock is ``fcntl.flock`` on the
file :data:`LOCK_NAME` inside the directory, so the kernel releases it when the process ends in
any way (a SIGKILLed writer never leaves a stale lock). After locking, the holder writes its
PID, command line and start time into the lock file; a second writer stops at once with
:class:`submodels.errors.BusyError` naming the directory and that holder.

* **Re-entrant within a thread**: a thread that holds a directory's lock may take it again
  (a study that calls ``reproduce`` on its own output, a pipeline inside a workspace command);
  the lock is released when the outermost holder lets go. Another thread of the same process
  is another writer (it waits with ``wait=True``, else gets :class:`BusyError`). Different directories are different
  locks, so a study that trains into sub-directories of its output holds one lock each.
* **Not inherited**: the lock file is opened close-on-exec, and the project's worker processes
  are spawned, so a worker never shares its parent's lock; a worker that takes the lock of a
  directory its parent holds gets :class:`BusyError` (the workers write their own run
  directories).
* **No stale files**: the holder deletes the lock file, while still holding it, when it lets go
  (and the directories the lock created, when nothing was written into them);
  a writer that locked a file which was deleted meanwhile (``fstat`` and ``stat`` disagree)
  tries again on the new one.
* ``wait=True`` blocks until the lock is free instead (short critical sections, such as the
  read-modify-write of a workspace manifest).

Readers take no lock: every file is written to a temporary name and renamed
(:mod:`submodels.io`), so a reader sees the old version or the new one, never half of one.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import fcntl
import json
import os
import shlex
import sys
import threading
from pathlib import Path
from typing import Any, Iterator

from submodels.errors import BusyError, InputError, WriteFailure

#: The lock file's name inside a locked directory (deleted when the lock is released).
LOCK_NAME = ".dammrl-writer.lock"

_held: dict[str, list[Any]] = {}      # lock file path -> [fd, depth, owning thread]
_guard = threading.Condition()


def _command_line() -> str:
    argv = list(sys.argv) or ["python"]
    return shlex.join([Path(argv[0]).name, *argv[1:]])


def _holder_record() -> dict[str, Any]:
    started = _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat().replace("+00:00", "Z")
    return {"pid": os.getpid(), "command": _command_line(), "started_utc": started}


def read_holder(directory: str | Path, name: str = LOCK_NAME) -> dict[str, Any]:
    """What the holder of ``directory``'s lock wrote into the lock file (empty when not known)."""
    try:
        text = (Path(directory) / name).read_text(encoding="utf-8")
        data = json.loads(text)
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def _same_file(fd: int, path: Path) -> bool:
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return False
    fst = os.fstat(fd)
    return (st.st_dev, st.st_ino) == (fst.st_dev, fst.st_ino)


def _open_lock_file(path: Path) -> int:
    try:
        try:
            return os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
        except FileNotFoundError:         # the holder we waited for removed the directory it had created
            path.parent.mkdir(parents=True, exist_ok=True)
            return os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
    except OSError as exc:
        failure = WriteFailure.from_os_error(exc, path, detail="creating the lock file")
        if failure is None:
            raise
        raise failure from None


def _acquire(path: Path, directory: Path, what: str, wait: bool) -> int:
    """The fd of ``path`` locked exclusively, the holder recorded; BusyError when held and not ``wait``."""
    for _ in range(100):           # each retry follows a release that deleted the file we opened
        fd = _open_lock_file(path)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError:
            holder = read_holder(directory, path.name)
            os.close(fd)
            if path.exists():
                raise BusyError(directory, what, holder) from None
            continue
        except BaseException:
            os.close(fd)
            raise
        if not _same_file(fd, path):        # the holder released and deleted it meanwhile
            os.close(fd)
            continue
        _record_holder(fd)
        return fd
    raise BusyError(directory, what, read_holder(directory, path.name))


def _record_holder(fd: int) -> None:
    """Write the holder record into the locked file; best effort (a full disk must not stop the lock)."""
    data = (json.dumps(_holder_record()) + "\n").encode()
    with contextlib.suppress(OSError):
        os.ftruncate(fd, 0)
        os.pwrite(fd, data, 0)


def _release(path: Path, fd: int) -> None:
    with contextlib.suppress(FileNotFoundError):
        if _same_file(fd, path):
            os.unlink(path)              # while still locked: the next writer creates a fresh file
    os.close(fd)


@contextlib.contextmanager
def lock_directory(directory: str | Path, *, what: str = "directory", wait: bool = False,
                   name: str = LOCK_NAME) -> Iterator[Path]:
    """Hold the exclusive writer's lock of ``directory`` (created if missing) for the ``with`` block.

    Parameters
    ----------
    directory : str or Path
        The directory written (a run directory, an output directory, a subject workspace).
    what : str
        What it is, for the message of a second writer (``"training run"``).
    wait : bool
        Block until the lock is free instead of raising :class:`BusyError`.
    name : str
        The lock file's name (:data:`LOCK_NAME`; another name is another, independent lock).

    Yields
    ------
    Path
        The directory.

    Raises
    ------
    BusyError
        Another process holds the lock (and ``wait`` is False).
    WriteFailure
        The directory or its lock file cannot be created (read-only, permission, disk full).
    InputError
        ``directory`` (or a parent) is a file.
    """
    directory = Path(directory)
    created = [d for d in (directory, *directory.parents) if not d.exists()]   # deepest first
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise InputError(f"is not a directory (the {what} must be one)", path=directory) from None
    except OSError as exc:
        failure = WriteFailure.from_os_error(exc, directory, detail="creating the directory")
        if failure is None:
            raise
        raise failure from None
    path = directory / name
    key = os.path.realpath(path)
    entry = _enter_held(key, directory, what, wait)
    if entry is None:
        try:
            fd = _acquire(path, directory, what, wait)
        except BaseException:
            with _guard:
                del _held[key]
                _guard.notify_all()
            raise
        with _guard:
            entry = _held[key]
            entry[0] = fd
    try:
        yield directory
    finally:
        with _guard:
            entry[1] -= 1
            last = entry[1] == 0
        if last:
            _release(path, entry[0])
            _remove_empty(created)        # a writer that wrote nothing leaves nothing behind
            with _guard:
                del _held[key]
                _guard.notify_all()


def _remove_empty(directories: list[Path]) -> None:
    """Remove the directories the lock created (deepest first) as long as they are empty."""
    for d in directories:
        try:
            d.rmdir()
        except OSError:
            return


def _enter_held(key: str, directory: Path, what: str, wait: bool) -> list[Any] | None:
    """Re-enter this thread's hold of ``key`` (its entry), or reserve ``key`` for it (None: lock the file)."""
    me = threading.get_ident()
    with _guard:
        while True:
            entry = _held.get(key)
            if entry is None:
                _held[key] = [None, 1, me]
                return None
            if entry[2] == me:
                entry[1] += 1
                return entry
            if not wait:
                raise BusyError(directory, what, {**_holder_record(), "command": f"another thread of "
                                                  f"{_command_line()}"})
            _guard.wait()


def holds(directory: str | Path, name: str = LOCK_NAME) -> bool:
    """Whether this process holds ``directory``'s lock."""
    with _guard:
        return os.path.realpath(Path(directory) / name) in _held


__all__ = ["LOCK_NAME", "lock_directory", "read_holder", "holds"]
