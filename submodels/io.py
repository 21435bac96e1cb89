"""Crash-safe file output: every artefact is written to a temporary file and renamed.

A reader never sees a half-written JSON, CSV or plot, and a failure leaves the previous
version (or nothing) in place. A write the file system refuses (disk full, quota, the file size
limit, read-only, permission, a failed ``fsync``) is raised as one error,
:class:`~submodels.errors.WriteFailure`, naming the file, the bytes needed when known and the
free space (:func:`refused_write`); the temporary file is removed first.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import tempfile
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Iterator

from submodels.errors import InputError, WriteFailure


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def refused_write(path: str | Path, *, needed_bytes: int | None = None, detail: str | None = None) -> Iterator[None]:
    """Raise a refused write in the block (:data:`submodels.errors.WRITE_ERRNOS`) as :class:`WriteFailure` of ``path``.

    For writers that are not atomic (append-only logs); other errors pass unchanged.
    """
    try:
        yield
    except OSError as exc:
        failure = WriteFailure.from_os_error(exc, path, needed_bytes=needed_bytes, detail=detail)
        if failure is None or failure is exc:
            raise
        raise failure from exc


def fsync(fd: int, path: str | Path) -> None:
    """``os.fsync(fd)``; any failure is a :class:`WriteFailure` of ``path`` (the data may not be on disk)."""
    try:
        os.fsync(fd)
    except OSError as exc:
        if isinstance(exc, WriteFailure) or exc.errno is None:
            raise
        raise WriteFailure(path, exc.errno, None, None, "fsync failed") from exc


@contextlib.contextmanager
def atomic_path(path: str | Path, *, needed_bytes: int | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` only on success.

    Parameters
    ----------
    path : str or Path
        Final destination. Its parent directory is created if needed.
    needed_bytes : int, optional
        The size to be written, for the message of a refused write.

    Yields
    ------
    Path
        A temporary file name in the same directory (same file system, so the rename is atomic).

    Raises
    ------
    WriteFailure
        The file system refused the write (the temporary file is removed, ``path`` unchanged).
    """
    path = Path(path)
    with refused_write(path, needed_bytes=needed_bytes):
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        os.close(fd)
        tmp_path = Path(tmp)
        try:
            os.chmod(tmp_path, 0o666 & ~_umask())  # mkstemp creates 0600; give the file ordinary permissions
            yield tmp_path
            os.replace(tmp_path, path)
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                tmp_path.unlink()
            raise


@contextlib.contextmanager
def atomic_open(path: str | Path, mode: str = "w", **kwargs: Any):
    """Open a temporary file for writing; it replaces ``path`` when the block ends without error."""
    with atomic_path(path) as tmp:
        with open(tmp, mode, **kwargs) as fh:
            yield fh
            fh.flush()
            fsync(fh.fileno(), path)


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically and return the path."""
    with atomic_open(path, "w", encoding="utf-8") as fh:
        fh.write(text)
    return Path(path)


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (fsync-ed) and return the path; a refusal names the size needed."""
    with atomic_path(path, needed_bytes=len(data)) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            fsync(fh.fileno(), path)
    return Path(path)


def is_finite_number(value: Any) -> bool:
    """True for an int or float (not a bool) that is finite: the check of every number read from a file."""
    return not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)


def jsonable(value: Any, *, non_finite: str = "null") -> Any:
    """``value`` as plain JSON types, recursively: the project's one JSON encoding (NaN policy included).

    Every file the project writes is valid JSON (``allow_nan=False`` everywhere), so a value is
    converted as follows:

    * non-finite floats (NaN, inf, -inf; Python or numpy): ``None`` (JSON ``null``: the number is
      not known), or with ``non_finite="name"`` the strings ``"nan"``, ``"inf"``, ``"-inf"``, for
      logs where the non-finite value is itself the news (the robot's event log);
    * numpy (or torch) scalars: the Python ``float``/``int``/``bool``; their arrays: nested lists
      (anything with a ``tolist()`` method);
    * mappings: ``dict`` with ``str`` keys; lists and tuples: lists; ``Path``: ``str``;
    * ``None``, ``bool``, ``int``, ``str`` and finite floats unchanged; anything else: ``str(value)``.

    Parameters
    ----------
    value : any
    non_finite : {"null", "name"}
        How non-finite floats are written.

    Returns
    -------
    any
        Something ``json.dumps(..., allow_nan=False)`` accepts.
    """
    if non_finite not in ("null", "name"):
        raise ValueError(f"non_finite must be 'null' or 'name', got {non_finite!r}")
    tolist = getattr(value, "tolist", None)
    if callable(tolist):  # numpy / torch scalars and arrays
        value = tolist()
    if isinstance(value, float):
        if math.isfinite(value):
            return value
        return repr(value) if non_finite == "name" else None
    if value is None or isinstance(value, (bool, int, str)):
        return value
    if isinstance(value, Mapping):
        return {str(k): jsonable(v, non_finite=non_finite) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v, non_finite=non_finite) for v in value]
    return str(value)


def write_json_atomic(path: str | Path, obj: Any, *, indent: int = 2) -> Path:
    """Serialise ``obj`` as JSON (NaN and inf refused) to ``path`` atomically."""
    text = json.dumps(obj, indent=indent, allow_nan=False, sort_keys=False) + "\n"
    return write_text_atomic(path, text)


def read_json(path: str | Path) -> Any:
    """Read a JSON file, raising :class:`~submodels.errors.InputError` naming the file and line on failure."""

    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError("file not found", path=path) from None
    except OSError as exc:
        raise InputError(f"cannot read file: {exc.strerror}", path=path) from None
    try:
        return json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as exc:
        raise InputError(f"invalid JSON: {exc.msg} (column {exc.colno})", path=path, line=exc.lineno) from None
    except ValueError as exc:
        raise InputError(str(exc), path=path) from None


def read_toml(path: str | Path, *, noun: str = "file") -> dict[str, Any]:
    """Read a TOML file, raising :class:`~submodels.errors.InputError` naming the file (and the line) on failure.

    Parameters
    ----------
    path : str or Path
    noun : str, default "file"
        What the file is called in the messages (``"column map"``).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"{noun} not found", path=path) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read {noun}: {getattr(exc, 'strerror', None) or exc}", path=path) from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:  # Python 3.11 has the line only in the message
        at = re.search(r"\(at line (\d+), column \d+\)", str(exc))
        raise InputError(f"not a TOML file: {exc}", path=path, line=int(at.group(1)) if at else None) from None


#: Suffixes :func:`read_mapping` reads, and the reader of each.
MAPPING_SUFFIXES = (".toml", ".json")


def read_mapping(path: str | Path, *, noun: str = "file") -> dict[str, Any]:
    """Read a configuration file holding one table: TOML or JSON, by its suffix (``.toml``, ``.json``).

    The one reader of files a lab may write in either format (the patient's limits, the robot's
    limits): the same keys and values in both, so ``schema = "dammrl.safety/1"`` in TOML is
    ``{"schema": "dammrl.safety/1"}`` in JSON. NaN is refused in JSON and left to the caller's
    range checks in TOML (where ``nan`` is a float).

    Raises
    ------
    InputError
        The suffix is neither, the file cannot be read or parsed (naming the line), or it does
        not hold a table / an object.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in MAPPING_SUFFIXES:
        raise InputError(f"a {noun} must be TOML (.toml) or JSON (.json), got the suffix {path.suffix!r}", path=path)
    data = read_toml(path, noun=noun) if suffix == ".toml" else read_json(path)
    if not isinstance(data, dict):
        raise InputError(f"a {noun} must hold one JSON object, got {type(data).__name__}", path=path)
    return data


def require_schema(data: Any, schema: str, kind: str, where: str | Path | None) -> None:
    """Check that ``data`` is a JSON object whose ``schema`` field is ``schema``.

    Raises
    ------
    InputError
        ``not <kind>: 'schema' must be '<schema>'``, naming the file ``where`` and the field.
    """


    if not isinstance(data, Mapping) or data.get("schema") != schema:
        raise InputError(f"not {kind}: 'schema' must be {schema!r}", path=where, column="schema")


def _reject_constant(name: str) -> Any:
    raise ValueError(f"non-finite number {name} is not allowed")
