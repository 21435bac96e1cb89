"""Pre-experiment recordings: loading, validation and segmentation into experiments.

A recording is a CSV file with one header row (units in the column names), column order free,
extra columns allowed (see ``data/README.md``)::

    time_s, ref_angle_deg, pedal_angle_deg, motor_torque_nm, front_pressure_n, back_pressure_n, vr_indicator

``NAME.csv`` (or gzip-compressed ``NAME.csv.gz``) may have a JSON sidecar ``NAME.json`` with metadata::

    {"subject": "subject01", "notes": "...",
     "calibration": {"max_pressure_difference_n": 50.0, "lever_arm_m": 0.1,
                     "encoder_counts_per_rev": 16384},
     "segments": {"biofeedback": [[t0_s, t1_s], ...], "plant": [[t0_s, t1_s], ...]}}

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
from pathlib import Path
from typing import Any, Mapping, Sequence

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

_SIDECAR_KEYS = {"subject", "notes", "calibration", "segments", "session", "generator", "units"}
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


def _load_sidecar(path: Path) -> dict[str, Any]:
    side = sidecar_path(path)
    if not side.exists():
        return {}
    data = read_json(side)
    if not isinstance(data, dict):
        raise InputError("sidecar must be a JSON object", path=side)
    unknown = set(data) - _SIDECAR_KEYS
    if unknown:
        raise InputError(f"unknown sidecar key(s) {sorted(unknown)} (expected some of {sorted(_SIDECAR_KEYS)})",
                         path=side, column=sorted(unknown)[0])
    if "subject" in data and (not isinstance(data["subject"], str) or not data["subject"]):
        raise InputError("'subject' must be a non-empty string", path=side, column="subject")
    cal = data.get("calibration", {})
    if not isinstance(cal, dict):
        raise InputError("'calibration' must be an object", path=side, column="calibration")
    for key, value in cal.items():
        if key not in _CALIBRATION_KEYS:
            raise InputError(f"unknown calibration key (expected some of {sorted(_CALIBRATION_KEYS)})",
                             path=side, column=f"calibration.{key}")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
            raise InputError(f"must be a finite number > 0, got {value!r}", path=side, column=f"calibration.{key}")
    segs = data.get("segments")
    if segs is not None:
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
    return data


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
    required = tuple(dict.fromkeys(("time_s",) + tuple(required)))
    table = read_table(path, required=required, numeric=required)  # streamed: stops at the first bad row
    if table.n_rows < 2:
        raise InputError(f"needs at least two data rows, found {table.n_rows}", path=table.path,
                         line=int(table.lines[0]) if table.n_rows else 2)
    columns = dict(table.values)
    _check_samples(table, columns)
    extra = {name: table.text(name) for name in table.header if name not in columns}
    metadata = _load_sidecar(path) if sidecar else {}
    return Recording(path=table.path, time_s=columns["time_s"], columns=columns, extra=extra, metadata=metadata)


def _check_samples(table: Table, columns: Mapping[str, np.ndarray]) -> None:
    """Sample times strictly increasing and regular; indicator values in -2..2."""
    t = columns["time_s"]
    dt = np.diff(t)
    nonpos = np.flatnonzero(dt <= 0)
    if nonpos.size:
        i = int(nonpos[0]) + 1
        raise table.error(i, f"time not strictly increasing ({float(t[i - 1])!r} then {float(t[i])!r})", "time_s")
    dt0 = float(np.median(dt))
    irregular = np.flatnonzero(np.abs(dt - dt0) > SAMPLE_TIME_RTOL * dt0 + 1e-12)
    if irregular.size:
        i = int(irregular[0]) + 1
        hint = " (missing samples?)" if dt[i - 1] > dt0 else ""
        raise table.error(i, f"irregular sample time: step {dt[i - 1]:.6g} s, the recording's sample time is "
                             f"{dt0:.6g} s{hint}", "time_s")
    if "vr_indicator" in columns:
        bad = np.flatnonzero(~is_indicator(columns["vr_indicator"]))
        if bad.size:
            i = int(bad[0])
            raise table.error(i, f"indicator must be an integer in -2..2, got {table.text('vr_indicator')[i]!r}",
                              "vr_indicator")


def load_recordings(paths: Sequence[str | Path], **kwargs: Any) -> list[Recording]:
    """Load several recordings (one subject, several sessions); see :func:`load_recording`."""
    if not paths:
        raise InputError("no recording given")
    recs = [load_recording(p, **kwargs) for p in paths]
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
