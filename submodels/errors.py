"""Error types shared by every package of the workbench.

Every error caused by user input names where the problem is (file, line, column or
field) so that a researcher can fix the recording or configuration without reading code.
"""

from __future__ import annotations

from pathlib import Path


class InputError(ValueError):
    """Bad user input: a file, column, line or configuration field that cannot be used.

    Parameters
    ----------
    message : str
        What is wrong, in words a user understands.
    path : str or Path, optional
        The file the problem is in.
    line : int, optional
        1-based line number in ``path`` (the header is line 1).
    column : str, optional
        Column or field name.
    """

    def __init__(self, message: str, *, path: str | Path | None = None,
                 line: int | None = None, column: str | None = None):
        self.path = None if path is None else str(path)
        self.line = line
        self.column = column
        self.reason = message
        where = []
        if self.path is not None:
            where.append(self.path)
        if line is not None:
            where.append(f"line {line}")
        if column is not None:
            where.append(f"column '{column}'")
        prefix = ", ".join(where)
        super().__init__(f"{prefix}: {message}" if prefix else message)


class ConfigError(InputError):
    """An invalid configuration value (dataclass field, settings file entry)."""


class BusyError(RuntimeError):
    """A directory is held by another writer (its exclusive lock, :mod:`submodels.locking`).

    Parameters
    ----------
    directory : str or Path
        The directory a second writer tried to write.
    what : str
        What the directory is (``"training run"``, ``"subject workspace"``).
    holder : dict, optional
        What the holder wrote into the lock file: ``pid``, ``command``, ``started_utc``
        (empty when it had not written it yet).
    """

    def __init__(self, directory: str | Path, what: str = "directory", holder: dict | None = None):
        self.directory = str(directory)
        self.what = what
        self.holder = dict(holder or {})
        h = self.holder
        who = (f"process {h.get('pid', '?')} ({h.get('command') or 'command unknown'}), "
               f"since {h.get('started_utc') or 'an unknown time'}" if h else "another process (not yet recorded)")
        super().__init__(f"{self.directory}: this {what} is being written by {who}; wait for it to end, "
                         "or choose another directory")

    def __reduce__(self):
        return (type(self), (self.directory, self.what, self.holder))


#: ``errno`` names that mean "the file system refused the write", not a bug: disk full, quota,
#: the file size limit (``RLIMIT_FSIZE``), read-only, permission, an I/O error (a failed fsync).
WRITE_ERRNOS: frozenset[str] = frozenset({"ENOSPC", "EDQUOT", "EFBIG", "EROFS", "EACCES", "EPERM", "EIO"})


def _kib(n: int) -> str:
    return f"{n / 1024:.0f} KiB" if n < 10 * 1024 ** 2 else f"{n / 1024 ** 2:.0f} MiB"


class WriteFailure(OSError):
    """A file could not be written: disk full, quota, file size limit, read-only, permission, failed fsync.

    Nothing half-written is left under the file's name (the writers write a temporary file and
    rename it); free the space (or fix the permission) and run the command again.

    Parameters
    ----------
    path : str or Path
        The file that could not be written.
    errno_code : int
        The ``errno`` of the failure (``errno.ENOSPC``, ...).
    needed_bytes : int, optional
        How many bytes the write needed, when known.
    free_bytes : int, optional
        Free space on the file's file system when the write failed (``shutil.disk_usage``).
    detail : str, optional
        What was being done (``"fsync"``).
    """

    def __init__(self, path: str | Path, errno_code: int, needed_bytes: int | None = None,
                 free_bytes: int | None = None, detail: str | None = None):
        import errno as _errno
        import os as _os

        self.path = str(path)
        self.needed_bytes = needed_bytes
        self.free_bytes = free_bytes
        self.detail = detail
        name = _errno.errorcode.get(errno_code, str(errno_code))
        text = {"EFBIG": "file too large (the file size limit, RLIMIT_FSIZE)"}.get(name, _os.strerror(errno_code))
        parts = [f"cannot write {self.path}" + (f" ({detail})" if detail else "") + f": {text} ({name})"]
        if needed_bytes is not None:
            parts.append(f"needed {_kib(needed_bytes)}")
        if free_bytes is not None:
            parts.append(f"{_kib(free_bytes)} free")
        parts.append("nothing half-written was left; free space (or fix the permission) and run it again")
        super().__init__(errno_code, "; ".join(parts), self.path)

    def __str__(self) -> str:
        return self.strerror

    def __reduce__(self):
        return (type(self), (self.path, self.errno, self.needed_bytes, self.free_bytes, self.detail))

    @classmethod
    def from_os_error(cls, exc: BaseException, path: str | Path, *, needed_bytes: int | None = None,
                      detail: str | None = None) -> "WriteFailure | None":
        """The :class:`WriteFailure` of ``exc`` when it is a refused write (:data:`WRITE_ERRNOS`), else None."""
        import errno as _errno

        if isinstance(exc, WriteFailure):
            return exc
        code = getattr(exc, "errno", None)
        if not isinstance(exc, OSError) or code is None or _errno.errorcode.get(code) not in WRITE_ERRNOS:
            return None
        return cls(path, code, needed_bytes, free_space(path), detail)


def free_space(path: str | Path) -> int | None:
    """Free bytes on the file system of ``path`` (its nearest existing parent), None if unknown."""
    import shutil

    p = Path(path)
    for q in (p, *p.parents):
        try:
            return shutil.disk_usage(q).free
        except OSError:
            continue
    return None
