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

import contextlib
import csv
import gzip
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


#: Rows converted and checked together: a bad row stops the read within this many rows of it.
CHUNK_ROWS = 20_000


class _Rows:
    """The CSV rows of a text stream, one chunk at a time, with each row's first line and raw text.

    Reading stops at the first chunk the caller rejects, so a bad line near the start of a very
    long file costs one chunk, not the file.
    """

    def __init__(self, path: Path, noun: str):
        self.path, self.where, self.noun = path, str(path), noun
        self.last_raw = ""          # the raw text of the last line read
        self.line = 0               # lines read so far
        self._fh = None
        self._pushed: list[tuple[list[str], int, str]] = []

    def __enter__(self) -> "_Rows":
        try:
            self._fh = gzip.open(self.path, "rt", encoding="utf-8", newline="") if self.path.suffix == ".gz" \
                else open(self.path, encoding="utf-8", newline="")
        except FileNotFoundError:
            raise InputError(f"{self.noun} not found", path=self.path) from None
        except OSError as exc:
            raise InputError(f"cannot read {self.noun}: {exc.strerror or exc}", path=self.path) from None
        self._reader = csv.reader(self._lines())
        return self

    def __exit__(self, *exc: object) -> None:
        self._fh.close()

    def _lines(self):
        for raw in self._fh:
            self.line += 1
            self.last_raw = raw
            yield raw

    def at_end(self) -> bool:
        """Whether the stream is exhausted (peeks one row ahead, which is pushed back)."""
        if self._pushed:
            return False
        item = self.next_row()
        if item is None:
            return True
        self._pushed.insert(0, item)
        return False

    def pushback(self, items: Sequence[tuple[list[str], int, str]]) -> None:
        """Return rows taken by :meth:`chunk` to the front of the stream, in order."""
        self._pushed = list(items) + self._pushed

    def next_row(self) -> tuple[list[str], int, str] | None:
        """The next row, the line it starts on and its raw last line (None at the end)."""
        if self._pushed:
            return self._pushed.pop(0)
        start = self.line + 1
        with self._reading():
            row = next(self._reader, None)
        return None if row is None else (row, start, self.last_raw)

    @contextlib.contextmanager
    def _reading(self):
        """Turn the errors of reading on (CSV, encoding, gzip, I/O) into an :class:`InputError` at the line."""
        try:
            yield
        except csv.Error as exc:
            raise InputError(f"cannot read {self.noun} as CSV: {exc}", path=self.where, line=self.line) from None
        except UnicodeDecodeError:
            raise InputError(f"not UTF-8 text (line {self.line + 1})", path=self.where, line=self.line + 1) from None
        except (OSError, EOFError, zlib.error) as exc:
            raise InputError(f"cannot read {self.noun}: {getattr(exc, 'strerror', None) or exc}",
                             path=self.where) from None

    def chunk(self, n: int, skip_blank: bool) -> tuple[list[list[str]], list[int], str]:
        """Up to ``n`` rows (blank ones left out with ``skip_blank``), the line each starts on, and
        the raw text of the last line read (to tell a torn last line)."""
        rows: list[list[str]] = []
        starts: list[int] = []
        while self._pushed and len(rows) < n:
            row, start, _raw = self._pushed.pop(0)
            rows.append(row)
            starts.append(start)
        reader = self._reader
        with self._reading():
            while len(rows) < n:
                start = self.line + 1
                row = next(reader, None)
                if row is None:
                    break
                if skip_blank and (not row or (len(row) == 1 and not row[0].strip())):
                    continue
                rows.append(row)
                starts.append(start)
        return rows, starts, self.last_raw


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


def _row_problem(row: list[str], raw: str, header: tuple[str, ...], numeric_idx: Sequence[tuple[str, int]],
                 n_cells: tuple[int, float], append_only: bool) -> tuple[str, str | None] | None:
    """Why one row is bad and the column at fault (torn, ragged, or its first bad numeric cell), else None."""
    if append_only and not raw.endswith(("\n", "\r")):
        return "torn write: last line has no newline", None
    if not n_cells[0] <= len(row) <= n_cells[1]:
        return _ragged(len(row), len(header)), None
    for name, j in numeric_idx:
        reason = _cell_problem(row[j])
        if reason is not None:
            return reason, name
    return None


def _drop_reason(problem: tuple[str, str | None]) -> str:
    reason, column = problem
    return reason if column is None else f"column '{column}': {reason}"


def _convert(rows: list[list[str]], numeric_idx: Sequence[tuple[str, int]]) -> dict[str, np.ndarray] | None:
    """The numeric columns of a chunk as floats, or None if some cell is not a finite number."""
    out = {}
    for name, j in numeric_idx:
        try:
            col = np.array([r[j] for r in rows], dtype=float)
        except (ValueError, IndexError):
            return None
        if not np.isfinite(col).all():
            return None
        out[name] = col
    return out


@dataclass
class _Body:
    """The data rows read so far and their numeric columns, chunk by chunk."""

    rows: list[list[str]] = field(default_factory=list)
    lines: list[int] = field(default_factory=list)
    parts: dict[str, list[np.ndarray]] = field(default_factory=dict)

    def add(self, rows: list[list[str]], lines: list[int], values: dict[str, np.ndarray]) -> None:
        self.rows.extend(rows)
        self.lines.extend(lines)
        for name, col in values.items():
            self.parts.setdefault(name, []).append(col)

    def values(self, numeric: Sequence[str]) -> dict[str, np.ndarray]:
        return {name: np.concatenate(self.parts[name]) if self.parts.get(name) else np.zeros(0)
                for name in numeric}


def _tail(where: str, stream: _Rows, first: DroppedLine, header: tuple[str, ...],
          numeric_idx: Sequence[tuple[str, int]], recover: bool) -> tuple[DroppedLine, ...]:
    """An append-only log's bad row ``first`` and every row after it: all bad and at the end
    (a torn tail, dropped with ``recover``), else the file is refused at ``first``."""
    bad = [first]
    while (item := stream.next_row()) is not None:
        row, line, raw = item
        problem = _row_problem(row, raw, header, numeric_idx, (len(header),) * 2, True)
        if problem is None:  # a good row after a bad one: the damage is not a torn tail
            raise InputError(f"damaged line ({first.reason}) followed by valid data: not a torn tail, "
                             f"refusing to guess", path=where, line=first.line)
        bad.append(DroppedLine(line, _drop_reason(problem), raw.removesuffix("\n")[:80]))
    if not recover:
        raise InputError(f"torn tail ({first.reason}; {len(bad)} line(s)); read with recover=True "
                         f"to drop it", path=where, line=first.line)
    return tuple(bad)


def _read_header(stream: _Rows, where: str, noun: str, required: Iterable[str], append_only: bool
                 ) -> tuple[str, ...]:
    item = stream.next_row()
    if item is None or not any(cell.strip() for cell in item[0]):
        raise InputError(f"empty {noun} (a header row is required)", path=where, line=1)
    if append_only and not item[2].endswith(("\n", "\r")) and stream.next_row() is None:
        raise InputError("the header line is torn (no newline after it)", path=where, line=1)
    return _header([item[0]], where, required)


def read_table(path: str | Path, *, required: Iterable[str] = (), numeric: Sequence[str] | None = None,
               noun: str = "file", ragged: bool = False, append_only: bool = False,
               recover: bool = False) -> Table:
    """Read a recording-format CSV (``.csv`` or ``.csv.gz``) and check it (see the module docstring).

    The file is streamed :data:`CHUNK_ROWS` rows at a time and the read stops at the first bad
    row, so an error near the start of a very long file is reported at once.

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
    numeric = None if numeric is None else tuple(dict.fromkeys(numeric))
    with _Rows(Path(path), noun) as stream:
        header = _read_header(stream, where, noun, tuple(dict.fromkeys((*required, *(numeric or ())))),
                              append_only)
        numeric = header if numeric is None else numeric
        numeric_idx = [(name, header.index(name)) for name in numeric]
        n_needed = max((j + 1 for _, j in numeric_idx), default=0)
        n_cells = (n_needed, math.inf) if ragged and not append_only else (len(header),) * 2
        body, dropped = _Body(), ()
        while True:
            rows, starts, last_raw = stream.chunk(CHUNK_ROWS, skip_blank=not append_only)
            if not rows:
                break
            torn_last = append_only and not last_raw.endswith(("\n", "\r")) and stream.at_end()
            lengths = set(map(len, rows))
            fits = not torn_last and n_cells[0] <= min(lengths) and max(lengths) <= n_cells[1]
            values = _convert(rows, numeric_idx) if fits else None
            if values is not None:
                body.add(rows, starts, values)
                continue
            # some row of the chunk is bad: keep the rows before the first, stop there
            raws = [""] * (len(rows) - 1) + [last_raw if torn_last else "\n"]
            k, problem = next((k, pr) for k, row in enumerate(rows)
                              if (pr := _row_problem(row, raws[k] or "\n", header, numeric_idx, n_cells,
                                                     append_only)))
            body.add(rows[:k], starts[:k], _convert(rows[:k], numeric_idx) or {})
            if not append_only:
                raise InputError(problem[0], path=where, line=starts[k], column=problem[1])
            stream.pushback([(r, ln, "\n") for r, ln in zip(rows[k + 1:], starts[k + 1:])])
            text = ",".join(rows[k]) if k < len(rows) - 1 else last_raw.removesuffix("\n")
            dropped = _tail(where, stream, DroppedLine(starts[k], _drop_reason(problem), text[:80]), header,
                            numeric_idx, recover)
            break
    return Table(where, header, body.rows, np.asarray(body.lines, dtype=int), body.values(numeric), dropped)


__all__ = ["RECORDING_COLUMNS", "INDICATOR_VALUES", "base_name", "is_indicator", "DroppedLine", "Table",
           "parse_floats", "read_table"]
