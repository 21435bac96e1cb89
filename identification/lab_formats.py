"""Lab data formats: foreign CSV headers, MATLAB ``.mat`` and XDF (Lab Streaming Layer) recordings.

Every format ends in the one :class:`~identification.recording.Recording` with the checks of a
CSV recording (:func:`identification.recording.recording_from_arrays`), so identification never
sees where a recording came from. :func:`read_recording` picks the reader by the file's suffix.

Column map (``MAP.toml``)
-------------------------
One file format says, for CSV, ``.mat`` and XDF alike, where each recording column comes from
and in which unit (TOML, read by :func:`submodels.io.read_toml`; errors name the map file and the key)::

    # time: a CSV column / .mat variable (unit s, ms or us); for XDF the clock stream
    [columns.time_s]
    source = "Time"
    unit = "ms"

    [columns.pedal_angle_deg]
    source = "Angle"          # CSV column, .mat variable (a.b: field b of struct a), XDF channel label
    unit = "rad"

    [columns.front_pressure_n]
    source = "Toe"
    unit = "lbf"

    [columns.ref_angle_deg]
    value = 0.0               # a constant: the lab recorded no reference angle

The keys of ``[columns]`` are recording columns (:data:`~identification.recording.REQUIRED_COLUMNS`).
Each entry takes:

=================  ==========================================================================
``source``         the column (CSV), the variable (``.mat``; ``a.b`` is field ``b`` of struct
                   ``a``) or the channel label (XDF); default: the recording column's own name
``index``          ``.mat``: the column (0-based) of a matrix variable; XDF: the channel number
                   (0-based) instead of a label
``stream``         XDF: the stream's name; on ``time_s``, the stream whose clock is the
                   recording's time (default: the stream of ``pedal_angle_deg``)
``unit``           the source's unit (:data:`UNITS`), converted to the recording's; default:
                   the recording's unit (XDF: the channel's declared ``unit`` when it has one)
``scale``          a further factor (``-1`` for an opposite sign convention); default 1
``value``          a constant instead of a source
``resample``       XDF: ``"linear"`` (default) or ``"hold"`` (default for ``vr_indicator``)
``sample_time_s``  on ``time_s`` only: no time source, samples ``k * sample_time_s`` from 0
=================  ==========================================================================

A column the map does not name comes from the source of its own name in its own unit (so a map
lists only what differs). ``stream`` and ``resample`` are ignored outside XDF.

MATLAB ``.mat`` (default variable map)
--------------------------------------
Without a map, a ``.mat`` file (MATLAB v4, v6 or v7, read by :func:`scipy.io.loadmat`) holds one
vector variable per recording column, named and scaled like the CSV columns: ``time_s``,
``ref_angle_deg``, ``pedal_angle_deg``, ``motor_torque_nm``, ``front_pressure_n``,
``back_pressure_n``, ``vr_indicator`` (row or column vectors, one value per sample; other
variables are ignored). ``NAME.json`` beside ``NAME.mat`` is its sidecar. MATLAB v7.3 files are
HDF5, which scipy does not read: save with ``save(..., '-v7')`` or export a CSV.

XDF (``.xdf``, ``.xdfz``)
-------------------------
Read with ``pyxdf.load_xdf`` (the ``[lsl]`` extra), which applies the file's clock offsets
(every stream on the recorder's clock) and removes the jitter of regularly sampled streams. The
map names every column's stream and channel. The streams are then put on one clock:

* the time base is the clock stream's time stamps (``columns.time_s.stream``; default the stream
  of ``pedal_angle_deg``, the robot's sensor stream) inside the span every stream covers: from the latest first
  sample of the mapped streams to the earliest last sample of the linearly resampled ones (a
  held signal keeps its last value to the end);
* a channel of the clock stream is taken sample by sample; another stream's channel is
  interpolated linearly in time (``numpy.interp``), or held (``resample = "hold"``, the default
  for ``vr_indicator``): the value of the stream's last sample at or before each clock time
  stamp (a sample counts from 0.1 % of the clock interval before its time stamp, which absorbs
  rounding of the synchronised stamps);
* ``time_s`` is the clock's time stamps less the first; the stamps themselves (the LSL clock,
  synchronised) are kept as the extra column ``lsl_time_s``, to align the recording with the
  other streams of the file.

Errors name the file and the stream and channel (or the map key).

Writing
-------
:func:`save_recording` writes a recording as the recording CSV (``.csv``, ``.csv.gz``: numbers
written so they read back exactly) or as a ``.mat`` file in the default variable map, with the
sidecar ``NAME.json`` beside it (metadata carried over: subject, calibration,
``start_time_utc``, ``extra``), each file atomically (``workbench convert``).
"""

from __future__ import annotations

import csv
import dataclasses
import gzip
import io
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import scipy.io

from identification.recording import (
    REQUIRED_COLUMNS,
    Recording,
    load_recording,
    load_recordings,
    load_sidecar,
    recording_from_arrays,
    recording_from_table,
    sidecar_path,
)
from submodels.errors import InputError
from submodels.io import atomic_path, jsonable, read_toml, write_json_atomic
from submodels.recording_file import parse_floats, read_table

#: Units a source may be in, by the recording's unit: the factor that converts to the recording's unit.
UNITS: dict[str, dict[str, float]] = {
    "s": {"s": 1.0, "ms": 1e-3, "us": 1e-6},
    "deg": {"deg": 1.0, "rad": 180.0 / math.pi},
    "N m": {"N m": 1.0, "mN m": 1e-3, "kN m": 1e3, "lbf ft": 1.3558179483314004, "lbf in": 0.1129848290276167},
    "N": {"N": 1.0, "kN": 1e3, "lbf": 4.4482216152605, "kgf": 9.80665},
    "1": {"1": 1.0},
}
#: Other spellings of the units of :data:`UNITS` (XDF channel ``unit`` fields, lab habits).
UNIT_ALIASES: dict[str, str] = {
    "sec": "s", "second": "s", "seconds": "s", "msec": "ms", "millisecond": "ms", "milliseconds": "ms",
    "µs": "us", "microseconds": "us", "degree": "deg", "degrees": "deg", "°": "deg", "radian": "rad",
    "radians": "rad", "Nm": "N m", "N*m": "N m", "N.m": "N m", "N·m": "N m", "newton meter": "N m",
    "newton meters": "N m", "newton metre": "N m", "newton metres": "N m", "newton_meters": "N m",
    "mNm": "mN m", "kNm": "kN m", "ft lbf": "lbf ft", "ft*lbf": "lbf ft", "in lbf": "lbf in", "in*lbf": "lbf in",
    "newton": "N", "newtons": "N", "kp": "kgf", "": "1", "-": "1", "none": "1", "a.u.": "1",
    "indicator units": "1",
}
_ENTRY_KEYS = {"source", "index", "stream", "unit", "scale", "value", "resample", "sample_time_s"}
_XDF_SUFFIXES = (".xdf", ".xdfz")


def recording_unit(column: str) -> str:
    """The unit of a recording column, from its name (``_s``, ``_deg``, ``_nm``, ``_n``; the indicator ``1``)."""
    for suffix, unit in (("_deg", "deg"), ("_nm", "N m"), ("_n", "N"), ("_s", "s")):
        if column.endswith(suffix):
            return unit
    return "1"


def unit_factor(unit: str | None, column: str, *, where: str | None, key: str) -> float:
    """Factor from ``unit`` to the unit of recording column ``column`` (None: already in it).

    Raises
    ------
    InputError
        Naming ``where`` and ``key``: a unit that is not one of :data:`UNITS` for this column.
    """
    target = recording_unit(column)
    if unit is None:
        return 1.0
    name = UNIT_ALIASES.get(unit.strip(), unit.strip())
    factors = UNITS[target]
    if name not in factors:
        raise InputError(f"unit {unit!r} is not a unit of {column} (expected one of {sorted(factors)})",
                         path=where, column=key)
    return factors[name]


# ---------------------------------------------------------------------------------------
# The column map
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ColumnSource:
    """Where one recording column comes from (one entry of a column map; see the module docstring).

    Attributes
    ----------
    column : str
        The recording column (``time_s`` included).
    source : str or None
        Column, variable or channel label (None: ``column`` itself, or by ``index``).
    index : int or None
    stream : str or None
    unit : str or None
    scale : float
    value : float or None
    resample : {"linear", "hold"}
    sample_time_s : float or None
    """

    column: str
    source: str | None = None
    index: int | None = None
    stream: str | None = None
    unit: str | None = None
    scale: float = 1.0
    value: float | None = None
    resample: str = "linear"
    sample_time_s: float | None = None

    @property
    def name(self) -> str:
        """The source's name: ``source``, else the recording column's own name."""
        return self.source if self.source is not None else self.column

    def label(self) -> str:
        """How errors name the source: its name, and the recording column when that differs."""
        return self.name if self.name == self.column else f"{self.name} (as {self.column})"


@dataclass(frozen=True)
class ColumnMap:
    """A column map: one :class:`ColumnSource` per recording column.

    Attributes
    ----------
    path : str or None
        The map file (named in errors; None for the default map).
    sources : dict of str to ColumnSource
        Every required column, ``time_s`` first.
    """

    path: str | None
    sources: Mapping[str, ColumnSource]

    def key(self, column: str, field: str | None = None) -> str:
        """The map key of ``column`` (and ``field``) as errors name it: ``columns.pedal_angle_deg.unit``."""
        return f"columns.{column}" + (f".{field}" if field else "")

    def factor(self, src: ColumnSource, unit: str | None = None) -> float:
        """Unit factor times ``scale`` for ``src`` (``unit``: the source's declared unit when the map gives none)."""
        given = src.unit if src.unit is not None else unit
        return unit_factor(given, src.column, where=self.path, key=self.key(src.column, "unit")) * src.scale


#: The identity map: every column from the source of its own name, in its own unit.
DEFAULT_MAP = ColumnMap(None, {c: ColumnSource(c, resample="hold" if c == "vr_indicator" else "linear")
                               for c in REQUIRED_COLUMNS})


def _number(value: Any, where: str | None, key: str, *, positive: bool = False, nonzero: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
            or (positive and value <= 0) or (nonzero and value == 0):
        need = "> 0" if positive else "non-zero" if nonzero else "finite"
        raise InputError(f"must be a {need} number, got {value!r}", path=where, column=key)
    return float(value)


def _entry(column: str, raw: Any, where: str | None) -> ColumnSource:
    """One ``[columns.NAME]`` entry, checked."""
    key = f"columns.{column}"
    if not isinstance(raw, Mapping):
        raise InputError("must be a table (source, unit, ...)", path=where, column=key)
    unknown = sorted(set(raw) - _ENTRY_KEYS)
    if unknown:
        raise InputError(f"unknown key (expected some of {sorted(_ENTRY_KEYS)})", path=where,
                         column=f"{key}.{unknown[0]}")
    for name in ("source", "stream", "unit", "resample"):
        if name in raw and (not isinstance(raw[name], str) or (name != "unit" and not raw[name].strip())):
            raise InputError(f"must be a non-empty string, got {raw[name]!r}", path=where, column=f"{key}.{name}")
    index = raw.get("index")
    if index is not None and (isinstance(index, bool) or not isinstance(index, int) or index < 0):
        raise InputError(f"must be an integer >= 0 (0-based), got {index!r}", path=where, column=f"{key}.index")
    if "sample_time_s" in raw and column != "time_s":
        raise InputError("only the time_s entry takes sample_time_s", path=where, column=f"{key}.sample_time_s")
    constant = [k for k in ("value", "sample_time_s") if k in raw]
    if constant and set(raw) & {"source", "index", "stream"}:
        raise InputError(f"'{constant[0]}' replaces the source: give it without source, index or stream",
                         path=where, column=f"{key}.{constant[0]}")
    resample = raw.get("resample", "hold" if column == "vr_indicator" else "linear")
    if resample not in ("linear", "hold"):
        raise InputError(f"must be 'linear' or 'hold', got {resample!r}", path=where, column=f"{key}.resample")
    if "unit" in raw:
        unit_factor(raw["unit"], column, where=where, key=f"{key}.unit")
    return ColumnSource(
        column, source=raw.get("source"), index=index, stream=raw.get("stream"), unit=raw.get("unit"),
        scale=_number(raw.get("scale", 1.0), where, f"{key}.scale", nonzero=True),
        value=None if "value" not in raw else _number(raw["value"], where, f"{key}.value"),
        resample=resample, sample_time_s=None if "sample_time_s" not in raw else
        _number(raw["sample_time_s"], where, f"{key}.sample_time_s", positive=True))


def column_map_from_dict(data: Mapping[str, Any], *, where: str | None = None) -> ColumnMap:
    """A :class:`ColumnMap` from the parsed TOML (``{"columns": {...}}``); errors name ``where`` and the key."""
    unknown = sorted(set(data) - {"columns"})
    if unknown:
        raise InputError("unknown key (a column map has one table, [columns])", path=where, column=unknown[0])
    columns = data.get("columns", {})
    if not isinstance(columns, Mapping):
        raise InputError("must be a table of recording columns", path=where, column="columns")
    for name in columns:
        if name not in REQUIRED_COLUMNS:
            raise InputError(f"not a recording column (expected some of {list(REQUIRED_COLUMNS)})", path=where,
                             column=f"columns.{name}")
    sources = {c: _entry(c, columns[c], where) if c in columns else DEFAULT_MAP.sources[c] for c in REQUIRED_COLUMNS}
    return ColumnMap(where, sources)


def load_column_map(path: str | Path) -> ColumnMap:
    """Read a column map file (TOML, see the module docstring).

    Raises
    ------
    InputError
        Naming the file (and the line, or the key): missing, not TOML, an unknown column or
        key, a bad unit, index, scale, value or resample method.
    """
    return column_map_from_dict(read_toml(path, noun="column map"), where=str(path))


def as_column_map(column_map: ColumnMap | str | Path | None) -> ColumnMap | None:
    """A :class:`ColumnMap`, the map file at a path read, or None."""
    if column_map is None or isinstance(column_map, ColumnMap):
        return column_map
    return load_column_map(column_map)


# ---------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------
def _constant(src: ColumnSource, n: int) -> np.ndarray | None:
    """The column of a ``value`` or ``sample_time_s`` entry (n samples), else None."""
    if src.value is not None:
        return np.full(n, src.value)
    if src.sample_time_s is not None:
        return np.arange(n) * src.sample_time_s
    return None


def read_mapped_csv(path: str | Path, column_map: ColumnMap) -> Recording:
    """A CSV recording with a foreign header, through a column map (lines named in errors as usual).

    Columns the map does not take are kept as extra columns under their own names.

    Raises
    ------
    InputError
        Everything :func:`~identification.recording.load_recording` checks (naming the file's
        column), an ``index`` entry (a CSV column is named), a file column that would collide
        with a mapped recording column.
    """
    cmap, where = column_map, str(path)
    srcs = [s for s in cmap.sources.values() if _constant(s, 0) is None]
    for s in srcs:
        if s.index is not None:
            raise InputError("a CSV column is named by 'source', not by 'index'", path=cmap.path,
                             column=cmap.key(s.column, "index"))
    names = tuple(dict.fromkeys(s.name for s in srcs))
    table = read_table(path, required=names, numeric=names)
    values = {s.column: table.values[s.name] * cmap.factor(s) for s in srcs}
    rename = {}
    for s in srcs:
        rename.setdefault(s.name, s.column)
    header = tuple(rename.get(h, h) for h in table.header)
    for h, new in zip(table.header, header):
        if new == h and h in cmap.sources and h not in rename:
            taken = cmap.sources[h]
            raise InputError(f"the file has a column '{h}' and the map takes {h} from "
                             f"{'a constant' if _constant(taken, 0) is not None else repr(taken.name)}; "
                             f"rename or drop one", path=cmap.path, column=cmap.key(h))
    values.update({s.column: col for s in cmap.sources.values()
                   if (col := _constant(s, table.n_rows)) is not None})
    mapped = dataclasses.replace(table, header=header, values=values)
    return recording_from_table(mapped, metadata=load_sidecar(path),
                                labels={s.column: s.label() for s in srcs})


def _mat_variable(data: Mapping[str, Any], src: ColumnSource, where: str, cmap: ColumnMap) -> np.ndarray:
    """The vector of one column from the loaded ``.mat`` variables (struct fields by ``a.b``)."""
    value: Any = data
    parts = src.name.split(".")
    for k, part in enumerate(parts):
        if not isinstance(value, Mapping) or part not in value:
            inside = ".".join(parts[:k]) or "the file"
            have = sorted(n for n in value if not n.startswith("__")) if isinstance(value, Mapping) else []
            raise InputError(f"no variable '{src.name}' ({inside} has {have})", path=where, column=src.label())
        value = value[part]
    arr = np.asarray(value)
    if src.index is not None:
        if arr.ndim != 2 or src.index >= arr.shape[1]:
            raise InputError(f"index {src.index} needs a matrix with more than {src.index} columns, got shape "
                             f"{arr.shape}", path=where, column=src.label())
        arr = arr[:, src.index]
    elif arr.ndim != 1:
        raise InputError(f"must be a vector (one value per sample), got shape {arr.shape}; a matrix needs "
                         f"'index' in a column map", path=where, column=src.label())
    try:
        return np.asarray(arr, dtype=float) * cmap.factor(src)
    except (TypeError, ValueError):
        raise InputError(f"not numeric (MATLAB class of {arr.dtype})", path=where, column=src.label()) from None


def load_mat(path: str | Path) -> dict[str, Any]:
    """The variables of a MATLAB file (:func:`scipy.io.loadmat`, structs as dicts, vectors squeezed).

    Raises
    ------
    InputError
        Naming the file: missing, not a MAT file, or MATLAB v7.3 (HDF5; save with ``-v7``).
    """
    where = str(path)
    try:
        return scipy.io.loadmat(where, simplify_cells=True)
    except FileNotFoundError:
        raise InputError("recording not found", path=where) from None
    except NotImplementedError:
        raise InputError("a MATLAB v7.3 (HDF5) file, which scipy.io cannot read: save it with "
                         "save(FILE, ..., '-v7') in MATLAB, or export a CSV", path=where) from None
    except (ValueError, TypeError, OSError, scipy.io.matlab.MatReadError) as exc:
        raise InputError(f"not a readable MATLAB file: {exc}", path=where) from None


def read_mat(path: str | Path, column_map: ColumnMap | None = None) -> Recording:
    """A ``.mat`` recording (default variable map: the module docstring) and its sidecar ``NAME.json``."""
    cmap, where = column_map or DEFAULT_MAP, str(path)
    data = load_mat(path)
    arrays = {s.column: _mat_variable(data, s, where, cmap) for s in cmap.sources.values() if _constant(s, 0) is None}
    n = len(next(iter(arrays.values()))) if arrays else 0
    arrays.update({s.column: col for s in cmap.sources.values() if (col := _constant(s, n)) is not None})
    return recording_from_arrays(arrays, path=where, metadata=load_sidecar(path),
                                 labels={s.column: s.label() for s in cmap.sources.values()})


def read_recording(path: str | Path, column_map: ColumnMap | str | Path | None = None) -> Recording:
    """Read a recording of any supported format, chosen by the suffix.

    Parameters
    ----------
    path : str or Path
        ``.csv`` / ``.csv.gz`` (the recording format; with a map, a foreign header), ``.mat``
        (MATLAB), ``.xdf`` / ``.xdfz`` (Lab Streaming Layer; needs a map).
    column_map : ColumnMap or path, optional
        The column map (a ``MAP.toml`` path is read).

    Raises
    ------
    InputError
        An unknown suffix, an XDF file without a map, and every error of the format's reader.
    """
    cmap = as_column_map(column_map)
    name = Path(path).name.lower()
    if name.endswith((".csv", ".csv.gz")):
        return load_recording(path) if cmap is None else read_mapped_csv(path, cmap)
    if name.endswith(".mat"):
        return read_mat(path, cmap)
    if name.endswith(_XDF_SUFFIXES):
        if cmap is None:
            raise InputError("an XDF recording needs a column map (--map MAP.toml): which stream and channel "
                             "is which recording column", path=path)
        return read_xdf(path, cmap)
    raise InputError("unknown recording format (expected .csv, .csv.gz, .mat, .xdf or .xdfz)", path=path)


def read_recordings(paths: Sequence[str | Path | Recording],
                    column_map: ColumnMap | str | Path | None = None) -> list[Recording]:
    """Several recordings (:func:`read_recording`; a :class:`Recording` is taken as it is), one rate checked."""
    cmap = as_column_map(column_map)
    return load_recordings([p if isinstance(p, Recording) else read_recording(p, cmap) for p in paths])


# ---------------------------------------------------------------------------------------
# XDF
# ---------------------------------------------------------------------------------------
def _import_pyxdf():
    try:
        import pyxdf
    except ModuleNotFoundError as exc:
        raise ModuleNotFoundError("reading XDF needs pyxdf, which the core install leaves out: "
                                  "pip install 'dammrl-workbench[lsl]'", name="pyxdf") from exc
    return pyxdf


def load_xdf_streams(path: str | Path) -> list[dict[str, Any]]:
    """The streams of an XDF file, clock offsets applied and jitter removed (``pyxdf.load_xdf`` defaults).

    Raises
    ------
    InputError
        Naming the file: missing, or not a readable XDF file.
    ModuleNotFoundError
        pyxdf is not installed (the ``[lsl]`` extra).
    """
    pyxdf = _import_pyxdf()
    where = str(path)
    if not Path(path).is_file():
        raise InputError("recording not found", path=where)
    try:
        streams, _header = pyxdf.load_xdf(where)
    except Exception as exc:  # noqa: BLE001 - pyxdf raises bare Exception/IOError/struct.error for damage
        raise InputError(f"not a readable XDF file: {exc}", path=where) from None
    return streams


def _info(stream: Mapping[str, Any], key: str, default: Any = None) -> Any:
    """A stream header field (pyxdf keeps each as a one-element list)."""
    value = stream["info"].get(key)
    return value[0] if isinstance(value, list) and value else default


def _stream_name(stream: Mapping[str, Any]) -> str:
    return str(_info(stream, "name", "?"))


def _channel_fields(stream: Mapping[str, Any]) -> list[dict[str, str | None]]:
    """``label`` and ``unit`` of each channel declared in the stream's ``desc`` (XDF meta-data conventions)."""
    desc = _info(stream, "desc")
    chans = desc.get("channels") if isinstance(desc, Mapping) else None
    items = chans[0].get("channel", []) if chans and isinstance(chans[0], Mapping) else []

    def text(ch: Any, key: str) -> str | None:
        v = ch.get(key) if isinstance(ch, Mapping) else None
        return v[0] if isinstance(v, list) and v and isinstance(v[0], str) else None
    return [{"label": text(ch, "label"), "unit": text(ch, "unit")} for ch in items]


def _find_stream(streams: Sequence[Mapping[str, Any]], name: str, where: str, key: str) -> Mapping[str, Any]:
    found = [s for s in streams if _stream_name(s) == name]
    if not found:
        raise InputError(f"no stream named {name!r} (the file has {sorted(map(_stream_name, streams))}; "
                         f"the map's {key})", path=where, column=key)
    if len(found) > 1:
        raise InputError(f"{len(found)} streams are named {name!r}; the map cannot tell them apart", path=where,
                         column=key)
    stream = found[0]
    if _info(stream, "channel_format") == "string":
        raise InputError(f"stream {name!r} holds text (markers), not numbers", path=where, column=key)
    if len(stream["time_stamps"]) == 0:
        raise InputError(f"stream {name!r} has no samples", path=where, column=key)
    return stream


def _find_channel(stream: Mapping[str, Any], src: ColumnSource, where: str, key: str) -> tuple[int, str, str | None]:
    """Channel number, label and declared unit of ``src`` in ``stream``."""
    name = _stream_name(stream)
    fields = _channel_fields(stream)
    n = int(np.asarray(stream["time_series"]).shape[1])
    labels = [f.get("label") for f in fields]
    if src.index is not None:
        if src.index >= n:
            raise InputError(f"stream {name!r} has {n} channel(s): no channel {src.index} (0-based)", path=where,
                             column=key)
        i = src.index
    else:
        hits = [k for k, lab in enumerate(labels) if lab == src.name]
        if len(hits) != 1:
            why = "no channel" if not hits else f"{len(hits)} channels"
            raise InputError(f"stream {name!r} has {why} labelled {src.name!r} (its channels: {labels}); name "
                             f"the channel by 'source' (its label) or 'index'", path=where, column=key)
        i = hits[0]
    label = labels[i] if i < len(labels) and labels[i] else f"#{i}"
    return i, label, fields[i].get("unit") if i < len(fields) else None


def _clock_stream(streams: Sequence[Mapping[str, Any]], picks: Mapping[str, tuple], cmap: ColumnMap,
                  where: str) -> Mapping[str, Any]:
    """The stream whose time stamps are the recording's time (see the module docstring)."""
    key = cmap.key("time_s", "stream")
    given = cmap.sources["time_s"].stream
    if given is not None:
        clock = _find_stream(streams, given, where, key)
    elif "pedal_angle_deg" in picks:
        clock = picks["pedal_angle_deg"][0]
    else:
        clock = max((p[0] for p in picks.values()), key=lambda s: float(_info(s, "nominal_srate", 0)))
    if float(_info(clock, "nominal_srate", 0)) <= 0:
        raise InputError(f"stream {_stream_name(clock)!r} has no nominal rate (irregular samples); the clock must be "
                         f"a regularly sampled stream: name one as {key}", path=where, column=key)
    return clock


def _resampled(stream: Mapping[str, Any], values: np.ndarray, target: np.ndarray, method: str, eps: float,
               where: str, label: str) -> np.ndarray:
    """``values`` of ``stream`` at the clock's ``target`` stamps, interpolated linearly or held."""
    stamps = np.asarray(stream["time_stamps"], dtype=float)
    step = np.diff(stamps)
    bad = np.flatnonzero(step <= 0 if method == "linear" else step < 0)
    if bad.size:
        raise InputError(f"time stamps not increasing at sample {int(bad[0]) + 1} ({stamps[bad[0]]!r} then "
                         f"{stamps[bad[0] + 1]!r})", path=where, column=label)
    if method == "linear":
        return np.interp(target, stamps, values)
    j = np.searchsorted(stamps, target + eps, side="right") - 1
    return values[np.maximum(j, 0)]


def _channel_factor(cmap: ColumnMap, column: str, declared: str | None, where: str, label: str) -> float:
    """The map's unit factor, or (no unit in the map) that of the channel's declared unit, times ``scale``."""
    src = cmap.sources[column]
    if src.unit is not None or declared is None:
        return cmap.factor(src)
    try:
        return unit_factor(declared, column, where=where, key=label) * src.scale
    except InputError as exc:
        raise InputError(f"{exc.reason}: the channel's declared unit; give {cmap.key(column, 'unit')} in the map",
                         path=where, column=label) from None


def read_xdf(path: str | Path, column_map: ColumnMap) -> Recording:
    """An XDF recording through a column map, on one clock (the module docstring), with its sidecar.

    Raises
    ------
    InputError
        Naming the stream and channel (or the map key): a column without a stream, a stream or
        channel the file lacks, a text stream, an irregular clock, time stamps that go back,
        and everything :meth:`Recording.from_arrays` checks.
    """
    cmap, where = column_map, str(path)
    streams = load_xdf_streams(path)
    picks: dict[str, tuple[Mapping[str, Any], int, str, str | None]] = {}
    for src in cmap.sources.values():
        if src.column == "time_s" or _constant(src, 0) is not None:
            continue
        if src.stream is None:
            raise InputError("an XDF column needs the stream it comes from", path=cmap.path,
                             column=cmap.key(src.column, "stream"))
        stream = _find_stream(streams, src.stream, where, cmap.key(src.column, "stream"))
        picks[src.column] = (stream, *_find_channel(stream, src, where, cmap.key(src.column)))
    if not picks:
        raise InputError("no column comes from a stream", path=cmap.path, column="columns")
    used = list({id(p[0]): p[0] for p in picks.values()}.values())
    clock = _clock_stream(streams, picks, cmap, where)
    stamps = np.asarray(clock["time_stamps"], dtype=float)
    eps = 1e-3 / float(_info(clock, "nominal_srate"))
    lo = max(float(s["time_stamps"][0]) for s in [*used, clock])
    hi = min([float(stamps[-1])] + [float(p[0]["time_stamps"][-1]) for c, p in picks.items()
                                    if cmap.sources[c].resample == "linear"])
    inside = np.flatnonzero((stamps >= lo - eps) & (stamps <= hi + eps))
    target = stamps[inside]
    arrays: dict[str, Any] = {"time_s": target - target[0] if target.size else target}
    labels = {"time_s": f"stream {_stream_name(clock)}, time stamps"}
    for column, (stream, i, label, unit) in picks.items():
        labels[column] = f"stream {_stream_name(stream)}, channel {label}"
        values = np.asarray(stream["time_series"], dtype=float)[:, i] * _channel_factor(cmap, column, unit, where,
                                                                                        labels[column])
        arrays[column] = values[inside] if stream is clock else _resampled(
            stream, values, target, cmap.sources[column].resample, eps, where, labels[column])
    arrays.update({s.column: col for s in cmap.sources.values() if (col := _constant(s, target.size)) is not None
                   and s.column != "time_s"})
    arrays["lsl_time_s"] = target
    return recording_from_arrays(arrays, path=where, metadata=load_sidecar(path), labels=labels)


# ---------------------------------------------------------------------------------------
# Writing
# ---------------------------------------------------------------------------------------
def _cells(rec: Recording, name: str) -> list[str]:
    if name == "vr_indicator":
        return [str(int(x)) for x in rec.columns[name].tolist()]
    return [repr(x) for x in rec.columns[name].tolist()]


def recording_csv_bytes(rec: Recording) -> bytes:
    """The recording as recording-format CSV text (UTF-8): required columns first, then the extras.

    Numbers are written as the shortest text that reads back to the same float.
    """
    names = [c for c in REQUIRED_COLUMNS if c in rec.columns] + [c for c in rec.columns if c not in REQUIRED_COLUMNS]
    cols = [_cells(rec, n) for n in names] + [list(rec.extra[n]) for n in rec.extra]
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(names + list(rec.extra))
    writer.writerows(zip(*cols))
    return buf.getvalue().encode("utf-8")


def _mat_variables(rec: Recording) -> dict[str, Any]:
    out: dict[str, Any] = {name: np.asarray(col, dtype=float) for name, col in rec.columns.items()}
    for name, cells in rec.extra.items():
        try:
            out[name] = parse_floats(cells, column=name, path=rec.path)
        except InputError:
            out[name] = np.array(cells, dtype=object)  # a cell array of text
    return out


def save_recording(rec: Recording, path: str | Path) -> Path:
    """Write ``rec`` as ``.csv`` / ``.csv.gz`` (the recording format) or ``.mat`` (the default variable
    map) with its sidecar ``NAME.json`` (its metadata), each file atomically; returns ``path``.

    Raises
    ------
    InputError
        Another suffix.
    """
    path = Path(path)
    name = path.name.lower()
    if not name.endswith((".csv", ".csv.gz", ".mat")):
        raise InputError("unknown output format (expected .csv, .csv.gz or .mat)", path=path)
    with atomic_path(path) as tmp:
        if name.endswith(".mat"):
            scipy.io.savemat(tmp, _mat_variables(rec), appendmat=False, format="5", do_compression=True,
                             oned_as="column")
        elif name.endswith(".gz"):
            with open(tmp, "wb") as raw, gzip.GzipFile(fileobj=raw, mode="wb", mtime=0, filename="") as gz:
                gz.write(recording_csv_bytes(rec))
        else:
            tmp.write_bytes(recording_csv_bytes(rec))
        write_json_atomic(sidecar_path(path), jsonable(dict(rec.metadata)))
    return path


__all__ = ["UNITS", "UNIT_ALIASES", "recording_unit", "unit_factor", "ColumnSource", "ColumnMap", "DEFAULT_MAP",
           "column_map_from_dict", "load_column_map", "as_column_map", "read_mapped_csv", "load_mat", "read_mat",
           "load_xdf_streams", "read_xdf", "read_recording", "read_recordings", "recording_csv_bytes",
           "save_recording"]
