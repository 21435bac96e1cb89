"""The recording file format: one CSV reader for recordings, session logs and replays.

A recording (``NAME.csv``, or gzip-compressed ``NAME.csv.gz``; see ``data/README.md``) is
UTF-8 CSV text with one header row of column names (units in the names, column order free,
extra columns allowed) and one row per sample. Blank lines carry no data and are skipped;
every other row has exactly one cell per column. :data:`RECORDING_COLUMNS` are the columns of
the format; a deployment session log (``workbench.robot.session_log``) adds its own after them.

:func:`read_table` is the one reader of that text, used by
``identification.recording.load_recording`` (a :class:`~identification.recording.Recording`),
``workbench.robot.session_log.read_session_log`` (a ``SessionLog``) and
``workbench.hmi.sources.read_session_trace`` (the HMI's replay trace). It checks the header
(empty, blank or duplicate names, missing columns) and the rows (ragged rows, cells of the
numeric columns that are empty, not a number, NaN or inf), and raises
:class:`~submodels.errors.InputError` naming the file, the line (the header is line 1) and
the column. What the columns mean (time regular or increasing, indicator values) is checked
by each consumer on the :class:`Table` it gets (:meth:`Table.error` names the line of a row).

A session log is written append-only, every line ending with its newline, so the reader can
tell a crash mid-write from damage: with ``append_only=True`` a last line without a newline
is torn, and bad rows that end the file are a *torn tail*, refused unless ``recover=True``
(then dropped and listed in :attr:`Table.dropped`); a bad row followed by good ones is
always an error. Such a log never holds a blank line, so there a blank line is a bad row.
"""

from __future__ import annotations

import csv
import gzip
import io
import math
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from submodels.errors import InputError

#: Columns of the recording format (units in the names), in the order writers use.
RECORDING_COLUMNS: tuple[str, ...] = (
    "time_s", "ref_angle_deg", "pedal_angle_deg", "motor_torque_nm",
    "front_pressure_n", "back_pressure_n", "vr_indicator",
)
#: Allowed ``vr_indicator`` values (the HMI's five symbols).
INDICATOR_VALUES: tuple[int, ...] = (-2, -1, 0, 1, 2)


def base_name(path: str | Path) -> str:
    """File name without ``.csv.gz`` or ``.csv`` (another name loses its last suffix).

    The files that belong to a recording or session (``NAME.json``, ``NAME.events.jsonl``)
    are named after it.
    """
    name = Path(path).name
    for suffix in (".csv.gz", ".csv"):
        if name.endswith(suffix):
            return name[: -len(suffix)]
    return Path(name).stem


def is_indicator(values: np.ndarray) -> np.ndarray:
    """Boolean mask of the values that are an allowed indicator (:data:`INDICATOR_VALUES`)."""
    return np.isin(np.asarray(values, dtype=float), INDICATOR_VALUES)


@dataclass(frozen=True)
class DroppedLine:
    """A line of a torn tail that :func:`read_table` dropped (``recover=True``)."""

    line: int
    reason: str
    text: str


@dataclass(frozen=True)
class Table:
    """The rows of a recording-format file, as :func:`read_table` read them.

    Attributes
    ----------
    path : str
        The file (named in every error).
    header : tuple of str
        Column names, stripped, unique.
    rows : list of list of str
        The data rows' cells, verbatim (blank lines and a dropped tail left out).
    lines : ndarray of int, shape (n_rows,)
        File line of each row (the header is line 1).
    values : dict of str to ndarray
        The numeric columns as finite floats, shape (n_rows,).
    dropped : tuple of DroppedLine
        The torn tail dropped with ``recover=True``.
    """

    path: str
    header: tuple[str, ...]
    rows: list[list[str]]
    lines: np.ndarray
    values: dict[str, np.ndarray]
    dropped: tuple[DroppedLine, ...] = field(default=())

    @property
    def n_rows(self) -> int:
        return len(self.rows)

    def text(self, name: str) -> list[str]:
        """The cells of column ``name``, verbatim."""
        j = self.header.index(name)
        return [row[j] for row in self.rows]

    def error(self, row: int, reason: str, column: str | None = None) -> InputError:
        """An :class:`InputError` naming this file, the line of data row ``row`` and ``column``."""
        return InputError(reason, path=self.path, line=int(self.lines[row]), column=column)


def _not_a_number(cell: str) -> str:
    return f"not a number: {cell!r}" if cell.strip() else "empty cell, a number is required"


def _non_finite(cell: str) -> str:
    return f"non-finite value {cell.strip()!r} (NaN and inf are not allowed)"


def _is_number(cell: str) -> bool:
    try:
        float(cell)
    except ValueError:
        return False
    return True


def _cell_problem(cell: str) -> str | None:
    if not _is_number(cell):
        return _not_a_number(cell)
    return None if math.isfinite(float(cell)) else _non_finite(cell)


def parse_floats(cells: Sequence[str], *, column: str, path: str, lines: Sequence[int] | None = None) -> np.ndarray:
    """Convert text cells to finite floats; the first bad cell raises naming its line.

    Parameters
    ----------
    cells : sequence of str
    column, path : str
        Named in the error.
    lines : sequence of int, optional
        File line of each cell (default: consecutive lines from 2, the first data line).

    Raises
    ------
    InputError
        At the first cell that is not a number (or empty), else at the first NaN or inf.
    """
    try:
        values = np.array(cells, dtype=float)
    except ValueError:
        values = None
    if values is None:
        i = next(k for k, cell in enumerate(cells) if not _is_number(cell))
        reason = _not_a_number(cells[i])
    else:
        bad = np.flatnonzero(~np.isfinite(values))
        if not bad.size:
            return values
        i = int(bad[0])
        reason = _non_finite(cells[i])
    line = int(lines[i]) if lines is not None else 2 + i
    raise InputError(reason, path=path, line=line, column=column)


def _read_text(path: Path, noun: str) -> str:
    try:
        raw = path.read_bytes()
        if path.suffix == ".gz":
            raw = gzip.decompress(raw)
    except FileNotFoundError:
        raise InputError(f"{noun} not found", path=path) from None
    except (OSError, EOFError, zlib.error) as exc:
        raise InputError(f"cannot read {noun}: {getattr(exc, 'strerror', None) or exc}", path=path) from None
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(f"not UTF-8 text (byte {exc.start})", path=path) from None


def _split_rows(text: str, where: str, noun: str) -> tuple[list[str], list[list[str]], list[int]]:
    """The text's lines, its CSV rows and the line each row starts on."""
    raw = io.StringIO(text, newline="").readlines()
    reader = csv.reader(raw)
    rows: list[list[str]] = []
    starts: list[int] = []
    next_line = 1
    try:
        for row in reader:
            rows.append(row)
            starts.append(next_line)
            next_line = reader.line_num + 1
    except csv.Error as exc:
        raise InputError(f"cannot read {noun} as CSV: {exc}", path=where, line=reader.line_num) from None
    return raw, rows, starts


def _is_blank(row: list[str]) -> bool:
    return not row or (len(row) == 1 and not row[0].strip())


def _header(rows: list[list[str]], where: str, required: Iterable[str]) -> tuple[str, ...]:
    header = tuple(h.strip() for h in rows[0])
    seen: set[str] = set()
    for j, name in enumerate(header):
        if not name:
            raise InputError(f"empty column name in the header (column {j + 1})", path=where, line=1)
        if name in seen:
            raise InputError("duplicate column name in the header", path=where, line=1, column=name)
        seen.add(name)
    for name in required:
        if name not in seen:
            raise InputError(f"missing column (the header has {list(header)})", path=where, line=1, column=name)
    return header


def _ragged(n_cells: int, n_columns: int) -> str:
    return f"row has {n_cells} cells, the header has {n_columns}"


def _refuse_ragged(path: str, rows: list[list[str]], lines: list[int], n_columns: int,
                   n_cells: tuple[int, float]) -> None:
    """Raise at the first row whose number of cells is outside ``n_cells`` (lowest, highest)."""
    for row, line in zip(rows, lines):
        if not n_cells[0] <= len(row) <= n_cells[1]:
            raise InputError(_ragged(len(row), n_columns), path=path, line=line)


def _row_problems(rows: list[list[str]], header: tuple[str, ...], numeric: Sequence[str],
                  torn_last: bool) -> tuple[dict[int, str], dict[str, np.ndarray]]:
    """Why each bad row is bad (torn, ragged, or its first bad numeric cell); the numeric columns
    as floats when no row is."""
    problems = {len(rows) - 1: "torn write: last line has no newline"} if torn_last else {}
    for k, row in enumerate(rows):
        if k not in problems and len(row) != len(header):
            problems[k] = _ragged(len(row), len(header))
    whole = [k for k in range(len(rows)) if k not in problems]
    values: dict[str, np.ndarray] = {}
    for name in numeric:
        j = header.index(name)
        cells = [rows[k][j] for k in whole]
        try:
            values[name] = np.array(cells, dtype=float)
            suspects = np.flatnonzero(~np.isfinite(values[name]))
        except ValueError:
            suspects = range(len(cells))
        for i in suspects:
            reason = _cell_problem(cells[i])
            if reason is not None and whole[i] not in problems:
                problems[whole[i]] = f"column '{name}': {reason}"
    return problems, ({} if problems else values)


def _torn_tail(path: str, raw: list[str], n_rows: int, lines: list[int], problems: dict[int, str],
               recover: bool) -> tuple[DroppedLine, ...]:
    """The bad rows that end the file, to drop (``recover``); damage anywhere else is refused."""
    if not problems:
        return ()
    first = min(problems)
    bad = tuple(DroppedLine(lines[k], problems[k], raw[lines[k] - 1].removesuffix("\n")[:80]) for k in sorted(problems))
    if len(problems) != n_rows - first:  # a good row after a bad one: the damage is not a torn tail
        raise InputError(f"damaged line ({bad[0].reason}) followed by valid data: not a torn tail, "
                         f"refusing to guess", path=path, line=bad[0].line)
    if not recover:
        raise InputError(f"torn tail ({bad[0].reason}; {len(bad)} line(s)); read with recover=True "
                         f"to drop it", path=path, line=bad[0].line)
    return bad


def read_table(path: str | Path, *, required: Iterable[str] = (), numeric: Sequence[str] | None = None,
               noun: str = "file", ragged: bool = False, append_only: bool = False,
               recover: bool = False) -> Table:
    """Read a recording-format CSV (``.csv`` or ``.csv.gz``) and check it (see the module docstring).

    Parameters
    ----------
    path : str or Path
    required : iterable of str
        Columns the header must have.
    numeric : sequence of str, optional
        Columns whose cells must all be finite numbers, converted into :attr:`Table.values`
        in this order (default: every column of the header).
    noun : str, default "file"
        What the file is called in the messages (``"session log"``).
    ragged : bool, default False
        Accept rows with more or fewer cells than the header as long as they reach every
        ``numeric`` column (a viewer showing some columns of a damaged file); only the numeric
        columns can then be read.
    append_only : bool, default False
        The file is a log written line by line: a last line without a newline is torn, and
        bad rows at the end are a torn tail rather than an error at the first of them.
    recover : bool, default False
        With ``append_only``, drop a torn tail (listed in :attr:`Table.dropped`) instead of
        refusing the file.

    Raises
    ------
    InputError
        Naming file, line and column: a missing or unreadable file, an empty or torn header,
        an empty, duplicate or missing column name, a ragged row, a bad numeric cell; with
        ``append_only``, a torn tail (unless ``recover``) or a bad row before good ones.
    """
    where = str(path)
    text = _read_text(Path(path), noun)
    raw, rows, starts = _split_rows(text, where, noun)
    if not rows or not any(cell.strip() for cell in rows[0]):
        raise InputError(f"empty {noun} (a header row is required)", path=where, line=1)
    if append_only and len(raw) == 1 and not raw[0].endswith(("\n", "\r")):
        raise InputError("the header line is torn (no newline after it)", path=where, line=1)
    numeric = None if numeric is None else tuple(dict.fromkeys(numeric))
    header = _header(rows, where, tuple(dict.fromkeys((*required, *(numeric or ())))))
    numeric = header if numeric is None else numeric
    kept = [k for k in range(1, len(rows)) if append_only or not _is_blank(rows[k])]
    body, lines = [rows[k] for k in kept], [starts[k] for k in kept]
    dropped: tuple[DroppedLine, ...] = ()
    values: dict[str, np.ndarray] = {}
    if append_only:
        problems, values = _row_problems(body, header, numeric, not text.endswith(("\n", "\r")) and bool(kept))
        dropped = _torn_tail(where, raw, len(body), lines, problems, recover)
        del body[len(body) - len(dropped):], lines[len(lines) - len(dropped):]
    else:
        n_needed = max((header.index(name) + 1 for name in numeric), default=0)
        _refuse_ragged(where, body, lines, len(header), (n_needed, math.inf) if ragged else (len(header),) * 2)
    table = Table(where, header, body, np.asarray(lines, dtype=int), values, dropped)
    if not values:  # converted here unless the append-only check above did it (no bad row)
        values.update({name: parse_floats(table.text(name), column=name, path=where, lines=lines)
                       for name in numeric})
    return table


__all__ = ["RECORDING_COLUMNS", "INDICATOR_VALUES", "base_name", "is_indicator", "DroppedLine", "Table",
           "parse_floats", "read_table"]
