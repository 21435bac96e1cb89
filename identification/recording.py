"""Pre-experiment recordings: loading, validation and segmentation into experiments.

A recording is a CSV file with one header row (units in the column names), column order free,
extra columns allowed (see ``data/README.md``)::

    time_s, ref_angle_deg, pedal_angle_deg, motor_torque_nm, front_pressure_n, back_pressure_n, vr_indicator

``NAME.csv`` (or gzip-compressed ``NAME.csv.gz``) may have a JSON sidecar ``NAME.json`` with metadata::

    {"subject": "subject01", "notes": "...",
     "start_time_utc": "2024-02-28T10:15:30.250Z",
     "calibration": {"max_pressure_difference_n": 50.0, "lever_arm_m": 0.1,
                     "encoder_counts_per_rev": 16384},
     "segments": {"biofeedback": [[t0_s, t1_s], ...], "plant": [[t0_s, t1_s], ...]},
     "extra": {"any": "of the lab's own metadata"}}

Every key is optional. ``start_time_utc`` is the absolute time of the sample at ``time_s = 0``
(ISO 8601 with the UTC designator ``Z`` or offset ``+00:00``), so a recording can be aligned with
others (EMG, EEG). A lab's own metadata goes under ``extra`` (any JSON object, kept verbatim and
carried through ``workbench convert``); any other unknown key is still an error, so that a
misspelt ``calibration`` cannot silently leave the defaults in force.

Recordings that are not files come in through :meth:`Recording.from_arrays` and
:meth:`Recording.from_dataframe`, with the same checks as a CSV file (errors name the column and
the sample instead of the line); other file formats (MATLAB ``.mat``, XDF, foreign CSV headers)
through :mod:`identification.lab_formats`.

The file itself is read by :func:`submodels.recording_file.read_table`, the format's one
reader. Every problem is reported as :class:`~submodels.errors.InputError` naming the file, the
line (the header is line 1, the first data row line 2) and the column. Nothing is dropped: a
row that cannot be used stops the load. The deployment runtime's session log uses the same
columns plus extra ones, so :func:`load_recording` reads it too (extras are kept as text in
:attr:`Recording.extra`; :meth:`Recording.numeric` converts one with the same checks).

Segmentation (:func:`find_segments`) splits a recording into the two experiments of
Procedure Step 0:

* **plant** segments: runs where the indicator stays 0 for at least ``min_plant_s`` while
  the motor torque and the pedal angle are excited (the subject relaxed, the motor driving);
* **biofeedback** segments: the indicator-following spans outside the plant segments, from
  ``pre_s`` before the first indicator change to ``post_s`` after the last one.

A sidecar ``segments`` entry overrides the automatic choice.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from submodels.errors import InputError
from submodels.io import read_json
from submodels.recording_file import (
    RECORDING_COLUMNS,
    Table,
    base_name,
    is_indicator,
    parse_floats,
    read_table,
)

#: Columns every recording must have (units in the names): the format's columns.
REQUIRED_COLUMNS: tuple[str, ...] = RECORDING_COLUMNS
#: Relative tolerance on the sample interval (times printed with limited digits).
SAMPLE_TIME_RTOL = 0.01

_SIDECAR_KEYS = {"subject", "notes", "calibration", "segments", "session", "generator", "units", "extra",
                 "start_time_utc"}
_CALIBRATION_KEYS = {"max_pressure_difference_n", "lever_arm_m", "encoder_counts_per_rev"}


@dataclass(frozen=True)
class Recording:
    """One validated recording.

    Attributes
    ----------
    path : str
        Source file (used in every error message).
    time_s : ndarray, shape (T,)
        Sample times, strictly increasing and regular [s].
    columns : dict of str to ndarray
        The required columns as float arrays (``time_s`` included).
    extra : dict of str to list of str
        Extra columns, verbatim text (convert with :meth:`numeric`).
    metadata : dict
        The sidecar content (empty without a sidecar).
    """

    path: str
    time_s: np.ndarray
    columns: Mapping[str, np.ndarray]
    extra: Mapping[str, list[str]] = field(default_factory=dict)
    metadata: Mapping[str, Any] = field(default_factory=dict)

    # -- derived signals (SI inside the code) ------------------------------------------
    @property
    def n_samples(self) -> int:
        return int(self.time_s.size)

    @property
    def dt_s(self) -> float:
        """Sample interval [s] (median of the differences; all within :data:`SAMPLE_TIME_RTOL`)."""
        return float(np.median(np.diff(self.time_s)))

    @property
    def indicator(self) -> np.ndarray:
        """Visual indicator ``v`` as integers in -2..2, ``v[i]`` shown over ``[t_i, t_{i+1})``."""
        return self.columns["vr_indicator"].astype(int)

    @property
    def pressure_difference_n(self) -> np.ndarray:
        """``dp = front - back`` [N]."""
        return self.columns["front_pressure_n"] - self.columns["back_pressure_n"]

    @property
    def angle_rad(self) -> np.ndarray:
        """Measured pedal angle [rad] (positive = plantarflexion)."""
        return np.radians(self.columns["pedal_angle_deg"])

    @property
    def ref_angle_rad(self) -> np.ndarray:
        return np.radians(self.columns["ref_angle_deg"])

    @property
    def motor_torque_nm(self) -> np.ndarray:
        """Motor torque, held over each sample interval [N m]."""
        return self.columns["motor_torque_nm"]

    @property
    def subject(self) -> str | None:
        s = self.metadata.get("subject")
        return s if isinstance(s, str) else None

    @property
    def calibration(self) -> Mapping[str, float]:
        return self.metadata.get("calibration", {}) or {}

    @property
    def start_time_utc(self) -> datetime | None:
        """Absolute (UTC) time of the sample at ``time_s = 0`` (sidecar ``start_time_utc``), or None."""
        text = self.metadata.get("start_time_utc")
        return None if text is None else parse_utc(text)

    @classmethod
    def from_arrays(cls, data: Mapping[str, Any] | None = None, /, *, name: str = "arrays",
                    metadata: Mapping[str, Any] | None = None, required: Sequence[str] = REQUIRED_COLUMNS,
                    **arrays: Any) -> "Recording":
        """A recording from arrays, one per column, checked exactly like a CSV file.

        Parameters
        ----------
        data : mapping of str to array-like, optional
            Columns by name (recording names and units, see the module docstring); keyword
            arrays are added to them.
        name : str, default "arrays"
            What the recording is called in errors and in the model file's ``recordings``.
        metadata : mapping, optional
            Sidecar content (subject, calibration, segments, ...), validated like ``NAME.json``.
        required : sequence of str
            Columns that must be given (default :data:`REQUIRED_COLUMNS`).
        **arrays : array-like
            ``time_s=..., pedal_angle_deg=..., ...``. Columns beyond ``required`` are kept as
            :attr:`extra` (as text, like a CSV file's; :meth:`numeric` converts them back).

        Raises
        ------
        InputError
            Naming the column (and the sample): missing column, not one-dimensional, lengths
            that differ, a value that is not a finite number, time not strictly increasing or
            irregular, indicator not an integer in -2..2, fewer than two samples, bad metadata.

        Examples
        --------
        >>> rec = Recording.from_arrays(time_s=t, ref_angle_deg=ref, pedal_angle_deg=ang,
        ...                             motor_torque_nm=tau, front_pressure_n=f, back_pressure_n=b,
        ...                             vr_indicator=v, metadata={"subject": "s01"})  # doctest: +SKIP
        """
        return recording_from_arrays({**dict(data or {}), **arrays}, path=name, metadata=metadata, required=required)

    @classmethod
    def from_dataframe(cls, df: Any, *, name: str = "dataframe", metadata: Mapping[str, Any] | None = None,
                       required: Sequence[str] = REQUIRED_COLUMNS) -> "Recording":
        """A recording from a data frame (pandas, polars, ...), checked like :meth:`from_arrays`.

        Duck-typed, so pandas is not needed to import this module: ``df.columns`` lists the
        column names and ``df[name]`` gives a column that ``numpy.asarray`` converts. A pandas
        frame whose index is named ``time_s`` (and has no such column) gives the time.

        Parameters
        ----------
        df : data frame
        name, metadata, required
            As for :meth:`from_arrays`.

        Raises
        ------
        InputError
            ``df`` has no ``columns``, duplicate column names, and everything :meth:`from_arrays` checks.
        """
        names = getattr(df, "columns", None)
        if names is None:
            raise InputError(f"not a data frame (no 'columns'): {type(df).__name__}", path=name)
        arrays: dict[str, Any] = {}
        for col in names:
            key = str(col).strip()
            if key in arrays:
                raise InputError("duplicate column name", path=name, column=key)
            arrays[key] = df[col]
        index = getattr(df, "index", None)
        if "time_s" not in arrays and getattr(index, "name", None) == "time_s":
            arrays["time_s"] = index
        return recording_from_arrays(arrays, path=name, metadata=metadata, required=required)

    def line_of(self, index: int) -> int:
        """File line of sample ``index`` (header = line 1)."""
        return int(index) + 2

    def numeric(self, name: str) -> np.ndarray:
        """Return a column (required or extra) as finite floats, with the loader's checks."""
        if name in self.columns:
            return self.columns[name]
        if name not in self.extra:
            raise InputError("no such column", path=self.path, column=name)
        return parse_floats(self.extra[name], column=name, path=self.path)


@dataclass(frozen=True)
class Segment:
    """A contiguous experiment inside a recording.

    Attributes
    ----------
    kind : {"biofeedback", "plant"}
    recording : Recording
    start, stop : int
        Sample range ``[start, stop)``.
    """

    kind: str
    recording: Recording
    start: int
    stop: int

    @property
    def n_samples(self) -> int:
        return self.stop - self.start

    @property
    def duration_s(self) -> float:
        return self.n_samples * self.recording.dt_s

    @property
    def lines(self) -> tuple[int, int]:
        """First and last file line of the segment."""
        return self.recording.line_of(self.start), self.recording.line_of(self.stop - 1)

    def split(self, validation_fraction: float) -> int:
        """Index (absolute) of the first validation sample: the last ``validation_fraction`` is held out."""
        n_val = int(round(self.n_samples * validation_fraction))
        return self.stop - n_val

    def describe(self) -> dict[str, Any]:
        t = self.recording.time_s
        return {"kind": self.kind, "file": self.recording.path, "lines": list(self.lines),
                "time_s": [float(t[self.start]), float(t[self.stop - 1])]}


# ---------------------------------------------------------------------------------------
# Loading
# ---------------------------------------------------------------------------------------
def sidecar_path(path: str | Path) -> Path:
    """``NAME.json`` beside ``NAME.csv`` or ``NAME.csv.gz``."""
    path = Path(path)
    return path.with_name(base_name(path) + ".json")


def parse_utc(text: Any, *, where: str | Path | None = None, column: str = "start_time_utc") -> datetime:
    """Parse an ISO 8601 UTC time (``2024-02-28T10:15:30.250Z`` or ``...+00:00``).

    Raises
    ------
    InputError
        Naming ``where`` and ``column``: not a string, not ISO 8601, no time zone, or not UTC.
    """
    example = "e.g. \"2024-02-28T10:15:30.250Z\""
    if not isinstance(text, str):
        raise InputError(f"must be an ISO 8601 UTC time as a string ({example}), got {text!r}",
                         path=where, column=column)
    try:
        when = datetime.fromisoformat(text)
    except ValueError:
        raise InputError(f"not an ISO 8601 time: {text!r} ({example})", path=where, column=column) from None
    if when.tzinfo is None or when.utcoffset() != timedelta(0):
        raise InputError(f"must be in UTC, with 'Z' or '+00:00' ({example}), got {text!r}", path=where,
                         column=column)
    return when


def _check_calibration(cal: Any, side: str | Path | None) -> None:
    if not isinstance(cal, dict):
        raise InputError("'calibration' must be an object", path=side, column="calibration")
    for key, value in cal.items():
        if key not in _CALIBRATION_KEYS:
            raise InputError(f"unknown calibration key (expected some of {sorted(_CALIBRATION_KEYS)})",
                             path=side, column=f"calibration.{key}")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
            raise InputError(f"must be a finite number > 0, got {value!r}", path=side, column=f"calibration.{key}")


def _check_segments(segs: Any, side: str | Path | None) -> None:
    if not isinstance(segs, dict) or set(segs) - {"biofeedback", "plant"}:
        raise InputError("'segments' must be an object with keys 'biofeedback' and/or 'plant'",
                         path=side, column="segments")
    for kind, spans in segs.items():
        ok = isinstance(spans, list) and all(
            isinstance(s, list) and len(s) == 2 and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                        for x in s) and s[0] < s[1] for s in spans)
        if not ok:
            raise InputError("must be a list of [start_s, end_s] pairs with start < end",
                             path=side, column=f"segments.{kind}")


def check_metadata(data: Any, where: str | Path | None) -> dict[str, Any]:
    """Validate sidecar content (see the module docstring) and return it as a dict.

    Parameters
    ----------
    data : any
        The parsed ``NAME.json`` (or the ``metadata`` of :meth:`Recording.from_arrays`).
    where : str or Path, optional
        Named in the errors (the sidecar file).

    Raises
    ------
    InputError
        Naming ``where`` and the key: not an object, an unknown key (a lab's own keys belong
        under ``extra``), a bad subject, calibration, segments, ``start_time_utc`` or ``extra``.
    """
    if not isinstance(data, Mapping):
        raise InputError("sidecar must be a JSON object", path=where)
    data = dict(data)
    unknown = set(data) - _SIDECAR_KEYS
    if unknown:
        raise InputError(f"unknown sidecar key(s) {sorted(unknown)} (expected some of {sorted(_SIDECAR_KEYS)}; "
                         "put a lab's own metadata under \"extra\")", path=where, column=sorted(unknown)[0])
    if "subject" in data and (not isinstance(data["subject"], str) or not data["subject"]):
        raise InputError("'subject' must be a non-empty string", path=where, column="subject")
    _check_calibration(data.get("calibration", {}), where)
    if data.get("segments") is not None:
        _check_segments(data["segments"], where)
    if "start_time_utc" in data:
        parse_utc(data["start_time_utc"], where=where)
    if "extra" in data and not isinstance(data["extra"], Mapping):
        raise InputError(f"'extra' must be an object (the lab's own keys and values), got "
                         f"{type(data['extra']).__name__}", path=where, column="extra")
    return data


def load_sidecar(path: str | Path) -> dict[str, Any]:
    """The validated sidecar ``NAME.json`` of the recording ``path`` (``{}`` when there is none)."""
    side = sidecar_path(path)
    if not side.exists():
        return {}
    return check_metadata(read_json(side), side)


def load_recording(path: str | Path, *, required: Sequence[str] = REQUIRED_COLUMNS,
                   sidecar: bool = True) -> Recording:
    """Load and validate one recording (CSV, optionally ``.csv.gz``) and its sidecar.

    Parameters
    ----------
    path : str or Path
        The CSV file.
    required : sequence of str
        Columns that must be present and numeric (default :data:`REQUIRED_COLUMNS`). A caller
        that only needs some (e.g. re-identifying the biofeedback model from a session log)
        may pass fewer; ``time_s`` is always required.
    sidecar : bool
        Read ``NAME.json`` beside the file when it exists.

    Returns
    -------
    Recording

    Raises
    ------
    InputError
        Naming file, line and column: missing or duplicate column, ragged row, non-numeric,
        empty, NaN or inf value (:func:`submodels.recording_file.read_table`), time not
        strictly increasing or irregular, indicator not an integer in -2..2, fewer than two
        samples.
    """
    path = Path(path)
    required = _with_time(required)
    table = read_table(path, required=required, numeric=required)  # streamed: stops at the first bad row
    return recording_from_table(table, metadata=load_sidecar(path) if sidecar else {})


def _with_time(required: Sequence[str]) -> tuple[str, ...]:
    return tuple(dict.fromkeys(("time_s",) + tuple(required)))


def recording_from_table(table: Table, *, metadata: Mapping[str, Any],
                         labels: Mapping[str, str] | None = None) -> Recording:
    """A :class:`Recording` of a table read by :func:`~submodels.recording_file.read_table`.

    Its numeric columns (``table.values``, named as recording columns) are the required ones,
    the other columns are kept as text. ``labels`` names a column in errors when the file
    calls it otherwise (a foreign header renamed by a column map).
    """
    labels = labels or {}
    if table.n_rows < 2:
        raise InputError(f"needs at least two data rows, found {table.n_rows}", path=table.path,
                         line=int(table.lines[0]) if table.n_rows else 2)
    columns = dict(table.values)
    check_samples(columns, lambda i, reason, name: table.error(i, reason, labels.get(name, name)),
                  lambda name, i: table.text(name)[i])
    extra = {name: table.text(name) for name in table.header if name not in columns}
    return Recording(path=table.path, time_s=columns["time_s"], columns=columns, extra=extra, metadata=metadata)


def check_samples(columns: Mapping[str, np.ndarray], error: Callable[[int, str, str], InputError],
                  shown: Callable[[str, int], str]) -> None:
    """Sample times strictly increasing and regular; indicator values in -2..2.

    Parameters
    ----------
    columns : mapping of str to ndarray
        Finite float columns, ``time_s`` among them.
    error : callable
        ``error(i, reason, column)``: the :class:`InputError` for sample ``i`` (naming its line,
        or the sample for arrays).
    shown : callable
        ``shown(column, i)``: sample ``i`` of a column as the source wrote it.
    """
    t = columns["time_s"]
    dt = np.diff(t)
    nonpos = np.flatnonzero(dt <= 0)
    if nonpos.size:
        i = int(nonpos[0]) + 1
        raise error(i, f"time not strictly increasing ({float(t[i - 1])!r} then {float(t[i])!r})", "time_s")
    dt0 = float(np.median(dt))
    irregular = np.flatnonzero(np.abs(dt - dt0) > SAMPLE_TIME_RTOL * dt0 + 1e-12)
    if irregular.size:
        i = int(irregular[0]) + 1
        hint = " (missing samples?)" if dt[i - 1] > dt0 else ""
        raise error(i, f"irregular sample time: step {dt[i - 1]:.6g} s, the recording's sample time is "
                       f"{dt0:.6g} s{hint}", "time_s")
    if "vr_indicator" in columns:
        bad = np.flatnonzero(~is_indicator(columns["vr_indicator"]))
        if bad.size:
            i = int(bad[0])
            raise error(i, f"indicator must be an integer in -2..2, got {shown('vr_indicator', i)!r}", "vr_indicator")


def _float_column(values: Any, *, path: str, column: str) -> np.ndarray:
    """One column of finite floats, one value per sample; errors name ``column`` and the sample."""
    try:
        arr = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        cells = np.asarray(values, dtype=object).ravel()
        i = next((k for k, x in enumerate(cells) if not _is_float(x)), 0)
        raise InputError(f"sample {i}: not a number: {cells[i]!r}", path=path, column=column) from None
    if arr.ndim != 1:
        raise InputError(f"must be one-dimensional (one value per sample), got shape {arr.shape}", path=path,
                         column=column)
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        i = int(bad[0])
        raise InputError(f"sample {i}: non-finite value {float(arr[i])!r} (NaN and inf are not allowed)",
                         path=path, column=column)
    return arr


def _is_float(x: Any) -> bool:
    try:
        float(x)
    except (TypeError, ValueError):
        return False
    return True


def _text_column(values: Any, *, path: str, column: str) -> list[str]:
    """An extra column as text cells, as a CSV file would hold it (numbers written to round-trip)."""
    arr = np.asarray(values)
    if arr.ndim != 1:
        raise InputError(f"must be one-dimensional (one value per sample), got shape {arr.shape}", path=path,
                         column=column)
    if arr.dtype.kind == "b":
        arr = arr.astype(int)
    return [repr(x) if isinstance(x, float) else str(x) for x in arr.tolist()]


def recording_from_arrays(arrays: Mapping[str, Any], *, path: str | Path, metadata: Mapping[str, Any] | None = None,
                          required: Sequence[str] = REQUIRED_COLUMNS,
                          labels: Mapping[str, str] | None = None) -> Recording:
    """The checks of :meth:`Recording.from_arrays` (``labels``: how errors name a column, e.g. a stream's channel)."""
    path, labels = str(path), labels or {}
    required = _with_time(required)
    for name in required:
        if name not in arrays:
            raise InputError(f"missing column (given {sorted(arrays)})", path=path, column=labels.get(name, name))
    columns = {name: _float_column(arrays[name], path=path, column=labels.get(name, name)) for name in required}
    extra = {name: _text_column(v, path=path, column=labels.get(name, name))
             for name, v in arrays.items() if name not in columns}
    n = columns["time_s"].size
    for name, col in [*columns.items(), *extra.items()]:
        if len(col) != n:
            raise InputError(f"has {len(col)} samples, time_s has {n}", path=path, column=labels.get(name, name))
    if n < 2:
        raise InputError(f"needs at least two samples, found {n}", path=path, column=labels.get("time_s", "time_s"))
    check_samples(columns, lambda i, reason, name: InputError(f"sample {i}: {reason}", path=path,
                                                              column=labels.get(name, name)),
                  lambda name, i: f"{columns[name][i]:g}")
    meta = check_metadata(metadata or {}, path)
    return Recording(path=path, time_s=columns["time_s"], columns=columns, extra=extra, metadata=meta)


def load_recordings(paths: Sequence[str | Path | Recording], **kwargs: Any) -> list[Recording]:
    """Load several recordings (one subject, several sessions); see :func:`load_recording`.

    An item that is a :class:`Recording` already (e.g. :meth:`Recording.from_arrays`) is taken as it is.
    """
    if not paths:
        raise InputError("no recording given")
    recs = [p if isinstance(p, Recording) else load_recording(p, **kwargs) for p in paths]
    dts = [r.dt_s for r in recs]
    for r, dt in zip(recs, dts):
        if abs(dt - dts[0]) > SAMPLE_TIME_RTOL * dts[0]:
            raise InputError(f"sample time {dt:.6g} s differs from {dts[0]:.6g} s of {recs[0].path}; "
                             "recordings fitted jointly must share one rate", path=r.path, column="time_s")
    return recs


# ---------------------------------------------------------------------------------------
# Segmentation
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SegmentationOptions:
    """Thresholds of the automatic segmentation.

    Attributes
    ----------
    min_plant_s : float
        Shortest indicator-0 run counted as a plant experiment [s].
    min_torque_std_nm : float
        Motor-torque standard deviation that counts as excitation [N m].
    min_angle_std_deg : float
        Pedal-angle standard deviation that counts as motion [deg].
    pre_s, post_s : float
        Margins kept before the first and after the last indicator change of a biofeedback segment [s].
    min_biofeedback_s : float
        Shortest biofeedback segment that can be fitted [s].
    min_indicator_changes : int
        Fewest indicator changes a biofeedback segment must contain.
    """

    min_plant_s: float = 5.0
    min_torque_std_nm: float = 0.1
    min_angle_std_deg: float = 0.5
    pre_s: float = 1.0
    post_s: float = 2.0
    min_biofeedback_s: float = 10.0
    min_indicator_changes: int = 6


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Maximal ``[start, stop)`` runs where ``mask`` is true."""
    m = np.concatenate([[False], mask.astype(bool), [False]])
    edges = np.flatnonzero(np.diff(m.astype(int)))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2])]


def _span_to_indices(rec: Recording, span: Sequence[float], kind: str) -> tuple[int, int]:
    t = rec.time_s
    start = int(np.searchsorted(t, span[0] - 1e-9, side="left"))
    stop = int(np.searchsorted(t, span[1] + 1e-9, side="right"))
    if stop - start < 2:
        raise InputError(f"sidecar {kind} segment {list(span)} s holds fewer than two samples",
                         path=str(sidecar_path(rec.path)), column=f"segments.{kind}")
    return start, stop


def find_segments(rec: Recording, options: SegmentationOptions = SegmentationOptions()) -> list[Segment]:
    """Split a recording into plant and biofeedback segments (see the module docstring).

    Returns
    -------
    list of Segment
        In time order. Segments shorter than the fit needs are returned too;
        :func:`check_segment` rejects them with a message naming the lines.
    """
    override = rec.metadata.get("segments")
    if override is not None:
        segs = [Segment(kind, rec, *_span_to_indices(rec, span, kind))
                for kind, spans in override.items() for span in spans]
        return sorted(segs, key=lambda s: s.start)
    dt = rec.dt_s
    v = rec.indicator
    n = rec.n_samples
    segments: list[Segment] = []
    # Plant experiments: long indicator-0 runs with torque and angle excitation.
    for a, b in _runs(v == 0):
        if (b - a) * dt < options.min_plant_s:
            continue
        tau = rec.motor_torque_nm[a:b]
        ang = rec.columns["pedal_angle_deg"][a:b]
        # Excitation may start after the run begins (rest, then excitation): trim to the excited part.
        moving = np.abs(tau - np.median(tau)) > options.min_torque_std_nm
        if not moving.any():
            continue
        a2 = a + int(np.flatnonzero(moving)[0])
        b2 = a + int(np.flatnonzero(moving)[-1]) + 1
        if (b2 - a2) * dt < options.min_plant_s:
            continue
        if np.std(rec.motor_torque_nm[a2:b2]) < options.min_torque_std_nm or \
                np.std(ang[a2 - a:b2 - a]) < options.min_angle_std_deg:
            continue
        segments.append(Segment("plant", rec, a2, b2))
    # Biofeedback experiments: indicator activity between the plant segments.
    bounds = [0] + [x for s in segments for x in (s.start, s.stop)] + [n]
    v_prev = np.concatenate([[0], v[:-1]])
    changes = np.flatnonzero(v != v_prev)
    pre = int(round(options.pre_s / dt))
    post = int(round(options.post_s / dt))
    for lo, hi in zip(bounds[::2], bounds[1::2]):
        c = changes[(changes >= lo) & (changes < hi)]
        if c.size == 0:
            continue
        start = max(lo, int(c[0]) - pre)
        stop = min(hi, int(c[-1]) + post)
        segments.append(Segment("biofeedback", rec, start, stop))
    return sorted(segments, key=lambda s: s.start)


def check_segment(seg: Segment, options: SegmentationOptions = SegmentationOptions(),
                  validation_fraction: float = 0.3) -> None:
    """Raise :class:`InputError` naming the lines when a segment is too short to fit and validate."""
    first, last = seg.lines
    if seg.kind == "biofeedback":
        split = seg.split(validation_fraction)
        v = seg.recording.indicator
        n_est = int(np.count_nonzero(np.diff(v[seg.start:split])))
        n_val = int(np.count_nonzero(np.diff(v[split - 1:seg.stop])))
        if seg.duration_s < options.min_biofeedback_s or n_est < options.min_indicator_changes or n_val < 1:
            raise InputError(
                f"biofeedback segment (lines {first}-{last}, {seg.duration_s:.1f} s) too short to fit: "
                f"needs >= {options.min_biofeedback_s:g} s with >= {options.min_indicator_changes} indicator "
                f"changes in the estimation part and >= 1 in the held-out last {validation_fraction:.0%}; "
                f"found {n_est} and {n_val}", path=seg.recording.path, line=first, column="vr_indicator")
    elif seg.kind == "plant":
        if seg.duration_s < options.min_plant_s:
            raise InputError(f"plant segment (lines {first}-{last}, {seg.duration_s:.1f} s) too short to fit: "
                             f"needs >= {options.min_plant_s:g} s of torque excitation", path=seg.recording.path,
                             line=first, column="motor_torque_nm")
    else:  # pragma: no cover - constructed internally
        raise ValueError(seg.kind)
