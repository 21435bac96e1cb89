"""Lab data in and out: arrays and data frames, column maps, MATLAB .mat, XDF, the sidecar, model export."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.io
import scipy.signal

from identification.bank import build_bank
from identification.subject_fit import identify
from identification.lab_formats import (
    UNITS,
    column_map_from_dict,
    load_column_map,
    read_recording,
    recording_csv_bytes,
    save_recording,
)
from identification.model_export import export_model
from identification.recording import REQUIRED_COLUMNS, Recording, load_recording, sidecar_path
from submodels.biofeedback import FOPDT, SOPDT
from submodels.errors import InputError
from submodels.plant import PedalParams
from submodels.subject import SubjectModel
from workbench.cli import main
from xdf_writer import XdfStream, write_xdf
from workbench import exit_codes

DATA = Path(__file__).resolve().parents[1] / "data"
LBF_N = 4.4482216152605  # 1 lbf in N (exact by definition: 0.45359237 kg x 9.80665 m/s^2)


@pytest.fixture(scope="module")
def rec01() -> Recording:
    return load_recording(DATA / "subject01.csv.gz")


@pytest.fixture(scope="module")
def fit01(rec01):
    return identify([rec01.path])


def _params(result) -> dict[str, float]:
    out = {f"bio.{k}": v for k, v in result.biofeedback.params.items()}
    out.update({f"plant.{k}": v for k, v in result.plant.params.items()})
    return out


def _std(result) -> dict[str, float]:
    out = {f"bio.{k}": v for k, v in result.biofeedback.std.items()}
    out.update({f"plant.{k}": v for k, v in result.plant.std.items()})
    return out


def assert_same_model(a, b, rtol):
    assert a.biofeedback.structure == b.biofeedback.structure
    pa, pb = _params(a), _params(b)
    assert set(pa) == set(pb)
    for k in pa:
        assert pb[k] == pytest.approx(pa[k], rel=rtol, abs=1e-12), k


# ---------------------------------------------------------------------------------------
# Arrays and data frames
# ---------------------------------------------------------------------------------------
def test_from_arrays_is_the_csv_recording(rec01):
    rec = Recording.from_arrays(dict(rec01.columns), name="arrays01", metadata=rec01.metadata,
                                note=["a"] * rec01.n_samples)
    for c in REQUIRED_COLUMNS:
        np.testing.assert_array_equal(rec.columns[c], rec01.columns[c])
    assert rec.dt_s == rec01.dt_s and rec.subject == "subject01" and rec.path == "arrays01"
    assert rec.extra["note"][0] == "a"
    res = identify([rec])
    assert_same_model(identify([rec01.path]), res, 0.0)  # the same numbers in: the same fit, bit for bit


@pytest.mark.parametrize("change, message", [
    (lambda c: c.pop("motor_torque_nm"), r"arrays, column 'motor_torque_nm': missing column"),
    (lambda c: c.__setitem__("pedal_angle_deg", np.r_[c["pedal_angle_deg"][:5], np.nan, c["pedal_angle_deg"][6:]]),
     r"arrays, column 'pedal_angle_deg': sample 5: non-finite value nan"),
    (lambda c: c.__setitem__("ref_angle_deg", ["0"] * 3 + ["x"] + ["0"] * (len(c["time_s"]) - 4)),
     r"column 'ref_angle_deg': sample 3: not a number: 'x'"),
    (lambda c: c.__setitem__("back_pressure_n", c["back_pressure_n"][:-1]),
     r"column 'back_pressure_n': has 6749 samples, time_s has 6750"),
    (lambda c: c.__setitem__("front_pressure_n", np.stack([c["front_pressure_n"]] * 2, axis=1)),
     r"column 'front_pressure_n': must be one-dimensional .* shape \(6750, 2\)"),
    (lambda c: c.__setitem__("time_s", np.r_[c["time_s"][:100], c["time_s"][101:], 99.0]),
     r"column 'time_s': sample 100: irregular sample time: step 0\.02 s, .* \(missing samples\?\)"),
    (lambda c: c.__setitem__("vr_indicator", np.r_[c["vr_indicator"][:7], 3, c["vr_indicator"][8:]]),
     r"column 'vr_indicator': sample 7: indicator must be an integer in -2\.\.2, got '3'"),
])
def test_from_arrays_checks_like_the_csv_reader(rec01, change, message):
    cols = {k: np.array(v) for k, v in rec01.columns.items()}
    change(cols)
    with pytest.raises(InputError, match=message):
        Recording.from_arrays(cols)


def test_from_arrays_checks_metadata(rec01):
    with pytest.raises(InputError, match=r"arrays, column 'colour': unknown sidecar key.*under \"extra\""):
        Recording.from_arrays(dict(rec01.columns), metadata={"colour": "red"})
    with pytest.raises(InputError, match=r"column 'calibration.lever_arm_m': must be a finite number > 0"):
        Recording.from_arrays(dict(rec01.columns), metadata={"calibration": {"lever_arm_m": 0}})


class ColumnFrame:
    """The data-frame protocol :meth:`Recording.from_dataframe` relies on (what pandas and polars share):
    ``columns`` and ``frame[name]``, a column numpy converts."""

    def __init__(self, columns: dict[str, np.ndarray]):
        self._c = columns
        self.columns = list(columns)

    def __getitem__(self, name):
        return self._c[name]


def test_from_dataframe_duck_typed(rec01):
    frame = ColumnFrame({**dict(rec01.columns), "trial": np.arange(rec01.n_samples) // 1000})
    rec = Recording.from_dataframe(frame, metadata={"subject": "s"})
    np.testing.assert_array_equal(rec.angle_rad, rec01.angle_rad)
    np.testing.assert_array_equal(rec.numeric("trial")[998:1002], [0, 0, 1, 1])
    with pytest.raises(InputError, match=r"dataframe, column 'vr_indicator': missing column"):
        Recording.from_dataframe(ColumnFrame({k: v for k, v in rec01.columns.items() if k != "vr_indicator"}))
    with pytest.raises(InputError, match="not a data frame"):
        Recording.from_dataframe(dict(rec01.columns))


def test_from_dataframe_pandas(rec01):
    pd = pytest.importorskip("pandas")
    df = pd.DataFrame({k: v for k, v in rec01.columns.items() if k != "time_s"},
                      index=pd.Index(rec01.time_s, name="time_s"))
    rec = Recording.from_dataframe(df)
    np.testing.assert_array_equal(rec.time_s, rec01.time_s)
    df.iloc[4, df.columns.get_loc("motor_torque_nm")] = np.nan
    with pytest.raises(InputError, match=r"column 'motor_torque_nm': sample 4: non-finite"):
        Recording.from_dataframe(df)


# ---------------------------------------------------------------------------------------
# The sidecar: "extra" and start_time_utc
# ---------------------------------------------------------------------------------------
def _write_csv(tmp_path: Path, rec: Recording, name="rec.csv", meta=None) -> Path:
    p = tmp_path / name
    p.write_bytes(recording_csv_bytes(rec))
    if meta is not None:
        sidecar_path(p).write_text(json.dumps(meta))
    return p


def test_sidecar_extra_and_start_time(tmp_path, rec01):
    meta = {"subject": "s01", "start_time_utc": "2024-02-28T10:15:30.250Z",
            "extra": {"lab": "Kyoto", "emg": {"channels": 8, "file": "s01_emg.xdf"}}}
    rec = load_recording(_write_csv(tmp_path, rec01, meta=meta))
    assert rec.metadata["extra"]["emg"]["channels"] == 8
    assert rec.start_time_utc.isoformat() == "2024-02-28T10:15:30.250000+00:00"
    assert load_recording(_write_csv(tmp_path, rec01, meta={**meta, "start_time_utc": "2024-02-28T10:15:30+00:00"})
                          ).start_time_utc.timestamp() == 1709115330.0
    assert load_recording(DATA / "subject01.csv.gz").start_time_utc is None


@pytest.mark.parametrize("meta, message", [
    ({"lab": "Kyoto"}, r"rec\.json, column 'lab': unknown sidecar key.*put a lab's own metadata under \"extra\""),
    ({"extra": ["a"]}, r"rec\.json, column 'extra': 'extra' must be an object"),
    ({"start_time_utc": "2024-02-28T10:15:30"}, r"column 'start_time_utc': must be in UTC"),
    ({"start_time_utc": "2024-02-28T11:15:30+01:00"}, r"column 'start_time_utc': must be in UTC"),
    ({"start_time_utc": "yesterday"}, r"column 'start_time_utc': not an ISO 8601 time: 'yesterday'"),
    ({"start_time_utc": 1709115330}, r"column 'start_time_utc': must be an ISO 8601 UTC time as a string"),
])
def test_sidecar_errors_name_the_key(tmp_path, rec01, meta, message):
    with pytest.raises(InputError, match=message):
        load_recording(_write_csv(tmp_path, rec01, meta=meta))


# ---------------------------------------------------------------------------------------
# Column maps and foreign CSV headers
# ---------------------------------------------------------------------------------------
FOREIGN_MAP = """
# a lab's own CSV: time in ms, angles in rad, pressures in lbf and kN
[columns.time_s]
source = "t"
unit = "ms"

[columns]
ref_angle_deg = { value = 0.0 }
pedal_angle_deg = { source = "Angle", unit = "rad", scale = -1 }
motor_torque_nm = { source = "Torque", unit = "Nm" }
front_pressure_n = { source = "Toe", unit = "lbf" }
back_pressure_n = { source = "Heel", unit = "kN" }
vr_indicator = { source = "Cue" }
"""


def _foreign_csv(tmp_path: Path, rec: Recording, cue_row: int | None = None) -> Path:
    c = {k: v.tolist() for k, v in rec.columns.items()}
    cue = [str(int(v)) for v in c["vr_indicator"]]
    if cue_row is not None:
        cue[cue_row] = "7"
    lines = ["Heel,t,Cue,Angle,Torque,Toe,EMG1"]
    for i in range(rec.n_samples):
        lines.append(f"{c['back_pressure_n'][i] / 1000!r},{c['time_s'][i] * 1000!r},{cue[i]},"
                     f"{-math.radians(c['pedal_angle_deg'][i])!r},{c['motor_torque_nm'][i]!r},"
                     f"{c['front_pressure_n'][i] / LBF_N!r},{i % 7}")
    p = tmp_path / "lab.csv"
    p.write_text("\n".join(lines) + "\n")
    return p


def test_unit_factors_are_the_definitions():
    assert UNITS["deg"]["rad"] == 180 / math.pi and UNITS["s"]["ms"] == 1e-3 and UNITS["N"]["kN"] == 1e3
    assert UNITS["N"]["lbf"] == 0.45359237 * 9.80665 and UNITS["N"]["kgf"] == 9.80665
    assert UNITS["N m"]["lbf ft"] == pytest.approx(0.45359237 * 9.80665 * 0.3048, rel=1e-15)
    assert UNITS["N m"]["lbf in"] == pytest.approx(0.45359237 * 9.80665 * 0.0254, rel=1e-15)


def test_foreign_csv_through_a_map(tmp_path, rec01, fit01):
    (tmp_path / "lab.toml").write_text(FOREIGN_MAP)
    rec = read_recording(_foreign_csv(tmp_path, rec01), tmp_path / "lab.toml")
    for c in REQUIRED_COLUMNS:
        want = np.zeros(rec01.n_samples) if c == "ref_angle_deg" else rec01.columns[c]
        np.testing.assert_allclose(rec.columns[c], want, rtol=1e-13, atol=1e-13, err_msg=c)
    assert rec.extra["EMG1"][:8] == ["0", "1", "2", "3", "4", "5", "6", "0"]
    res = identify([rec], subject="subject01")
    assert_same_model(fit01, res, 1e-9)


#: The README's entry for a lab whose encoder (and motor) read dorsiflexion-positive.
DORSIFLEXION_POSITIVE_MAP = """
[columns.pedal_angle_deg]
scale = -1
[columns.ref_angle_deg]
scale = -1
[columns.motor_torque_nm]
scale = -1
"""


def test_dorsiflexion_positive_lab_through_the_map(tmp_path, rec01):
    """The workbench's angles are plantarflexion-positive; a lab's opposite convention is a map entry, scale = -1."""
    cols = {c: np.array(rec01.columns[c]) for c in REQUIRED_COLUMNS}
    for c in ("pedal_angle_deg", "ref_angle_deg", "motor_torque_nm"):
        cols[c] = -cols[c]
    flipped = save_recording(Recording.from_arrays(cols, name="flipped"), tmp_path / "flipped.csv")
    (tmp_path / "dorsi.toml").write_text(DORSIFLEXION_POSITIVE_MAP)
    rec = read_recording(flipped, tmp_path / "dorsi.toml")
    for c in REQUIRED_COLUMNS:
        np.testing.assert_array_equal(rec.columns[c], rec01.columns[c], err_msg=c)


def test_foreign_csv_errors_name_the_file_column_and_line(tmp_path, rec01):
    (tmp_path / "lab.toml").write_text(FOREIGN_MAP)
    with pytest.raises(InputError, match=r"lab\.csv, line 12, column 'Cue \(as vr_indicator\)': indicator must be "
                                         r"an integer in -2\.\.2, got '7'"):
        read_recording(_foreign_csv(tmp_path, rec01, cue_row=10), tmp_path / "lab.toml")
    (tmp_path / "lab.toml").write_text(FOREIGN_MAP.replace('source = "Toe"', 'source = "Toes"'))
    with pytest.raises(InputError, match=r"lab\.csv, line 1, column 'Toes': missing column"):
        read_recording(_foreign_csv(tmp_path, rec01), tmp_path / "lab.toml")


@pytest.mark.parametrize("text, message", [
    ("[columns.pedal_angle_deg]\nsource = 'A'\nunit = 'rpm'\n",
     r"map\.toml, column 'columns\.pedal_angle_deg\.unit': unit 'rpm' is not a unit of pedal_angle_deg"),
    ("[columns.pedal_angle]\nsource = 'A'\n", r"column 'columns\.pedal_angle': not a recording column"),
    ("[columns.pedal_angle_deg]\nsorce = 'A'\n", r"column 'columns\.pedal_angle_deg\.sorce': unknown key"),
    ("[columns.motor_torque_nm]\nscale = 0\n", r"column 'columns\.motor_torque_nm\.scale': must be a non-zero"),
    ("[columns.vr_indicator]\nresample = 'cubic'\n", r"column 'columns\.vr_indicator\.resample': must be 'linear'"),
    ("[columns.ref_angle_deg]\nvalue = 0\nsource = 'R'\n", r"columns\.ref_angle_deg\.value': 'value' replaces"),
    ("[columns.pedal_angle_deg]\nindex = -1\n", r"columns\.pedal_angle_deg\.index': must be an integer >= 0"),
    ("[column]\n", r"map\.toml, column 'column': unknown key"),
    ("[columns\nx = 1\n", r"map\.toml, line 1: not a TOML file"),
])
def test_map_errors_name_the_map_file_and_key(tmp_path, text, message):
    (tmp_path / "map.toml").write_text(text)
    with pytest.raises(InputError, match=message):
        load_column_map(tmp_path / "map.toml")


# ---------------------------------------------------------------------------------------
# MATLAB .mat in, and convert
# ---------------------------------------------------------------------------------------
def _mat_twin(tmp_path: Path, rec: Recording, name="s01.mat") -> Path:
    """The bundled recording as a MATLAB file with the documented default variable names (column vectors)."""
    p = tmp_path / name
    scipy.io.savemat(p, {c: rec.columns[c] for c in REQUIRED_COLUMNS}, oned_as="column")
    sidecar_path(p).write_text(json.dumps(dict(rec.metadata)))
    return p


def test_mat_recording_identifies_like_its_csv_twin(tmp_path, rec01, fit01):
    mat = _mat_twin(tmp_path, rec01)
    res = identify([mat])
    assert res.subject == "subject01"
    assert_same_model(fit01, res, 1e-9)
    out = tmp_path / "m.json"
    assert main(["identify", str(mat), "--out", str(out), "--no-plot"]) == 0
    assert SubjectModel.load(out).biofeedback.gain_n == pytest.approx(fit01.biofeedback.params["gain_n"], rel=1e-9)


def test_mat_with_a_map_struct_and_matrix(tmp_path, rec01):
    c = rec01.columns
    data = np.column_stack([c["pedal_angle_deg"], c["motor_torque_nm"]])
    scipy.io.savemat(tmp_path / "lab.mat", {"rec": {"t": c["time_s"], "data": data, "fp": c["front_pressure_n"],
                                                    "bp": c["back_pressure_n"], "cue": c["vr_indicator"]}})
    cmap_columns = {
        "time_s": {"source": "rec.t"}, "ref_angle_deg": {"value": 0.0},
        "pedal_angle_deg": {"source": "rec.data", "index": 0}, "motor_torque_nm": {"source": "rec.data", "index": 1},
        "front_pressure_n": {"source": "rec.fp"}, "back_pressure_n": {"source": "rec.bp"},
        "vr_indicator": {"source": "rec.cue"}}
    cmap = column_map_from_dict({"columns": cmap_columns}, where="map")
    rec = read_recording(tmp_path / "lab.mat", cmap)
    np.testing.assert_array_equal(rec.columns["motor_torque_nm"], c["motor_torque_nm"])
    bad = column_map_from_dict({"columns": {**cmap_columns, "pedal_angle_deg": {"source": "rec.data"}}}, where="map")
    with pytest.raises(InputError, match=r"lab\.mat, column 'rec\.data \(as pedal_angle_deg\)': must be a vector"):
        read_recording(tmp_path / "lab.mat", bad)
    with pytest.raises(InputError, match=r"lab\.mat, column 'time_s': no variable 'time_s' \(the file has \['rec'\]\)"):
        read_recording(tmp_path / "lab.mat")


def test_mat_v73_and_damaged_files_are_named(tmp_path):
    # The 128-byte MAT header scipy reads to tell the version: text, subsystem offset, version 0x0200
    # (v7.3, an HDF5 file), endian indicator 'IM'.
    head = b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Mon Jan  1 00:00:00 2024 HDF5 schema 1.00 ."
    (tmp_path / "v73.mat").write_bytes(head.ljust(116) + bytes(8) + b"\x00\x02IM" + bytes(512))
    with pytest.raises(InputError, match=r"v73\.mat: a MATLAB v7\.3 \(HDF5\) file.*'-v7'"):
        read_recording(tmp_path / "v73.mat")
    (tmp_path / "text.mat").write_text("not a MAT file at all, just some text " * 10)
    with pytest.raises(InputError, match=r"text\.mat: not a readable MATLAB file"):
        read_recording(tmp_path / "text.mat")
    with pytest.raises(InputError, match=r"gone\.mat: recording not found"):
        read_recording(tmp_path / "gone.mat")


def test_convert_mat_to_csv_and_back_carries_the_sidecar(tmp_path, rec01):
    mat = _mat_twin(tmp_path, rec01)
    meta = {**rec01.metadata, "start_time_utc": "2024-02-28T10:15:30.250Z", "extra": {"lab": "Kyoto"}}
    sidecar_path(mat).write_text(json.dumps(meta))
    csv_path = tmp_path / "out" / "s01.csv.gz"
    assert main(["convert", str(mat), "--out", str(csv_path)]) == 0
    back = load_recording(csv_path)
    for c in REQUIRED_COLUMNS:
        np.testing.assert_array_equal(back.columns[c], rec01.columns[c])  # written to read back exactly
    assert back.metadata == meta and back.start_time_utc.microsecond == 250000
    again = save_recording(back, tmp_path / "again.mat")
    np.testing.assert_array_equal(read_recording(again).columns["front_pressure_n"], rec01.columns["front_pressure_n"])
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["s01.csv.gz", "s01.json"]
    assert main(["convert", str(mat), "--out", str(mat)]) == exit_codes.BAD_INPUT


# ---------------------------------------------------------------------------------------
# XDF
# ---------------------------------------------------------------------------------------
def test_xdf_writer_reads_back_in_pyxdf(tmp_path):
    pyxdf = pytest.importorskip("pyxdf")
    rng = np.random.default_rng(5)
    a = XdfStream("num", "EEG", 250.0, "float32", ["c1", "c2", "c3"], ["uV"] * 3, 10.0 + np.arange(600) / 250,
                  rng.normal(size=(600, 3)).astype(np.float32), clock_offsets=[(10.0, -0.25), (12.0, -0.25)])
    b = XdfStream("ev", "Markers", 0.0, "string", ["m"], [""], np.array([10.5, 11.0]), [["start"], ["end é"]])
    streams, header = pyxdf.load_xdf(str(write_xdf(tmp_path / "t.xdf", [a, b], chunk_samples=64)),
                                     synchronize_clocks=False, dejitter_timestamps=False)
    assert header["info"]["version"] == ["1.0"]
    s = {st["info"]["name"][0]: st for st in streams}
    np.testing.assert_array_equal(s["num"]["time_series"], a.values)
    np.testing.assert_array_equal(s["num"]["time_stamps"], a.time_stamps)
    assert s["num"]["clock_values"] == [-0.25, -0.25]
    assert s["num"]["info"]["desc"][0]["channels"][0]["channel"][2]["label"] == ["c3"]
    assert s["ev"]["time_series"] == [["start"], ["end é"]]
    assert int(s["num"]["footer"]["info"]["sample_count"][0]) == 600


def _pedal_stream(t, angle_deg, indicator, extra=()):
    return XdfStream("pedal", "Mocap", 10.0, "double64", ["angle", "cue", *[e[0] for e in extra]],
                     ["rad", "", *["N m"] * len(extra)], t,
                     np.column_stack([np.radians(angle_deg), indicator, *[e[1] for e in extra]]))


def test_xdf_resampling_by_hand(tmp_path):
    """Clock 10 Hz on [0, 0.9] s; pressures at 4 Hz from 0.05 s; the indicator as irregular events."""
    t = np.arange(10) / 10.0
    pedal = _pedal_stream(t, angle_deg=10 * t, indicator=np.zeros(10), extra=[("torque", 2 * t)])
    tp = 0.05 + np.arange(4) / 4.0                            # 0.05, 0.30, 0.55, 0.80
    force = XdfStream("force", "Force", 4.0, "double64", ["front", "back"], ["N", "kN"], tp,
                      np.column_stack([100 * tp, np.full(4, 0.002)]))
    events = XdfStream("cue", "Markers", 0.0, "int32", ["v"], [""], np.array([0.0, 0.3, 0.6]),
                       np.array([[0], [2], [-1]]))
    path = write_xdf(tmp_path / "hand.xdf", [pedal, force, events])
    cmap = column_map_from_dict({"columns": {
        "ref_angle_deg": {"value": 0.0}, "pedal_angle_deg": {"stream": "pedal", "source": "angle"},
        "motor_torque_nm": {"stream": "pedal", "source": "torque"},
        "front_pressure_n": {"stream": "force", "source": "front"}, "back_pressure_n": {"stream": "force", "index": 1},
        "vr_indicator": {"stream": "cue", "source": "v"}}}, where="map")
    rec = read_recording(path, cmap)
    # span: from the latest first sample (0.05 s: the next clock stamp is 0.1 s) to the earliest last
    # sample of the linearly resampled streams (0.8 s); the held indicator does not end it
    np.testing.assert_allclose(rec.numeric("lsl_time_s"), [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8], atol=1e-12)
    np.testing.assert_allclose(rec.time_s, np.arange(8) / 10.0, atol=1e-12)
    np.testing.assert_allclose(rec.columns["pedal_angle_deg"], [1, 2, 3, 4, 5, 6, 7, 8], atol=1e-12)  # rad -> deg
    np.testing.assert_allclose(rec.columns["front_pressure_n"], [10, 20, 30, 40, 50, 60, 70, 80], atol=1e-9)
    np.testing.assert_allclose(rec.columns["back_pressure_n"], np.full(8, 2.0), atol=1e-12)        # kN -> N
    np.testing.assert_array_equal(rec.columns["vr_indicator"], [0, 0, 2, 2, 2, -1, -1, -1])         # held
    assert rec.columns["ref_angle_deg"].tolist() == [0.0] * 8


def test_xdf_of_a_workbench_deploy_session(tmp_path):
    """The stream layout of ``workbench deploy --lsl`` (channel labels and units of workbench.robot.lsl):
    the pedal channels are labelled with the recording's column names, so the map names only streams."""
    from workbench.robot.lsl import DECISION_CHANNELS, DECISIONS_STREAM, PEDAL_CHANNELS, PEDAL_STREAM

    t = 50.0 + np.arange(40) / 100.0
    pedal_values = np.column_stack([np.arange(40) * (k + 1.0) for k in range(len(PEDAL_CHANNELS))])
    pedal = XdfStream(PEDAL_STREAM, "Mocap", 100.0, "double64", [c.label for c in PEDAL_CHANNELS],
                      [c.unit for c in PEDAL_CHANNELS], t, pedal_values)
    td = t[::10]
    decisions = XdfStream(DECISIONS_STREAM, "Control", 10.0, "double64", [c.label for c in DECISION_CHANNELS],
                          [c.unit for c in DECISION_CHANNELS], td,
                          np.column_stack([[1, -1, 2, 0]] + [np.zeros(4)] * (len(DECISION_CHANNELS) - 1)))
    path = write_xdf(tmp_path / "session.xdf", [pedal, decisions])
    columns = {c: {"stream": PEDAL_STREAM} for c in REQUIRED_COLUMNS if c not in ("time_s", "vr_indicator")}
    columns["vr_indicator"] = {"stream": DECISIONS_STREAM, "source": "indicator"}
    rec = read_recording(path, column_map_from_dict({"columns": columns}))
    labels = [c.label for c in PEDAL_CHANNELS]
    for c in ("ref_angle_deg", "pedal_angle_deg", "motor_torque_nm", "front_pressure_n", "back_pressure_n"):
        np.testing.assert_array_equal(rec.columns[c], pedal_values[:, labels.index(c)], err_msg=c)
    np.testing.assert_array_equal(rec.columns["vr_indicator"], np.repeat([1, -1, 2, 0], 10))  # held to the end
    np.testing.assert_allclose(rec.numeric("lsl_time_s"), t, atol=1e-9)


def test_xdf_errors_name_the_stream_and_channel(tmp_path):
    t = np.arange(10) / 10.0
    path = write_xdf(tmp_path / "e.xdf", [_pedal_stream(t, 10 * t, np.zeros(10))])
    base = {"ref_angle_deg": {"stream": "pedal", "source": "angle"}, "pedal_angle_deg": {"stream": "pedal", "index": 0},
            "motor_torque_nm": {"value": 0.0}, "front_pressure_n": {"value": 1.0}, "back_pressure_n": {"value": 0.0},
            "vr_indicator": {"stream": "pedal", "source": "cue"}}
    cases = [
        ({**base, "pedal_angle_deg": {"stream": "robot", "source": "angle"}},
         r"e\.xdf, column 'columns\.pedal_angle_deg\.stream': no stream named 'robot' \(the file has \['pedal'\]"),
        ({**base, "pedal_angle_deg": {"stream": "pedal", "source": "ankle"}},
         r"column 'columns\.pedal_angle_deg': stream 'pedal' has no channel labelled 'ankle' \(its channels: "
         r"\['angle', 'cue'\]\)"),
        ({**base, "vr_indicator": {"stream": "pedal", "index": 5}},
         r"column 'columns\.vr_indicator': stream 'pedal' has 2 channel\(s\): no channel 5"),
        ({**base, "vr_indicator": {"source": "cue"}}, r"map, column 'columns\.vr_indicator\.stream': an XDF column "
                                                      r"needs the stream"),
    ]
    for columns, message in cases:
        with pytest.raises(InputError, match=message):
            read_recording(path, column_map_from_dict({"columns": columns}, where="map"))
    with pytest.raises(InputError, match=r"e\.xdf: an XDF recording needs a column map \(--map MAP\.toml\)"):
        read_recording(path)
    with pytest.raises(InputError, match=r"e\.xdf, column 'stream pedal, channel angle': unit 'rad' is not a unit of "
                                         r"motor_torque_nm .*declared unit; give columns\.motor_torque_nm\.unit"):
        read_recording(path, column_map_from_dict({"columns": {**base, "motor_torque_nm": {"stream": "pedal",
                                                                                           "source": "angle"}}}))
    pedal = _pedal_stream(t, 10 * t, np.r_[np.zeros(5), 4, np.zeros(4)])
    with pytest.raises(InputError, match=r"column 'stream pedal, channel cue': sample 5: indicator must be an integer"):
        read_recording(write_xdf(tmp_path / "i.xdf", [pedal]), column_map_from_dict({"columns": base}))


XDF_MAP = """
# the bundled subject-1 recording as a lab would stream it: the robot at 100 Hz (units in the
# stream's channel description), a force amplifier at 1 kHz on its own clock
[columns]
ref_angle_deg = { stream = "dammrl-pedal", source = "ref" }
pedal_angle_deg = { stream = "dammrl-pedal", source = "angle" }
motor_torque_nm = { stream = "dammrl-pedal", source = "torque" }
vr_indicator = { stream = "dammrl-pedal", source = "indicator" }
front_pressure_n = { stream = "force-amp", source = "toe", unit = "lbf" }
back_pressure_n = { stream = "force-amp", index = 1 }
"""


def _xdf_twin(tmp_path: Path, rec: Recording) -> Path:
    """Subject 1 over two streams at different rates: ``dammrl-pedal`` (100 Hz, the recording's samples, LSL
    clock starting at 1000 s) and ``force-amp`` (1 kHz, float32, the pressures interpolated linearly
    between the 100 Hz samples, stamped half a millisecond off the 100 Hz grid on a device clock 3.5 s
    ahead, corrected by the file's clock offsets)."""
    c, t = rec.columns, rec.time_s
    lsl0, ahead = 1000.0, 3.5
    pedal = XdfStream("dammrl-pedal", "Mocap", 100.0, "double64", ["ref", "angle", "torque", "indicator"],
                      ["rad", "radians", "N m", ""], t + lsl0,
                      np.column_stack([np.radians(c["ref_angle_deg"]), np.radians(c["pedal_angle_deg"]),
                                       c["motor_torque_nm"], c["vr_indicator"]]),
                      clock_offsets=[(lsl0 + 5.0 * k, 0.0) for k in range(14)])
    tf = np.arange(-0.0005, t[-1] + 0.001, 0.001)
    force = XdfStream("force-amp", "Force", 1000.0, "float32", ["toe", "heel"], ["lbf", "N"], tf + lsl0 + ahead,
                      np.column_stack([np.interp(tf, t, c["front_pressure_n"]) / LBF_N,
                                       np.interp(tf, t, c["back_pressure_n"])]),
                      clock_offsets=[(lsl0 + ahead + 5.0 * k, -ahead) for k in range(14)])
    path = write_xdf(tmp_path / "s01.xdf", [pedal, force])
    sidecar_path(path).write_text(json.dumps({**rec.metadata, "start_time_utc": "2024-02-28T10:15:30Z"}))
    (tmp_path / "s01.toml").write_text(XDF_MAP)
    return path


def test_xdf_recording_identifies_like_the_csv(tmp_path, rec01, fit01):
    """Tolerance: the identification's own reported standard deviation of each parameter (the 1-sigma of
    ``std`` in MODEL.json, from s^2 (J'J)^-1): every parameter of the XDF fit lies within 1 std of the CSV
    fit's, with the same structure (measured: 0.28 std at most, the delay)."""
    pytest.importorskip("pyxdf")
    path = _xdf_twin(tmp_path, rec01)
    rec = read_recording(path, tmp_path / "s01.toml")
    assert rec.n_samples == rec01.n_samples
    np.testing.assert_allclose(rec.time_s, rec01.time_s, atol=1e-9)
    np.testing.assert_allclose(rec.numeric("lsl_time_s"), rec01.time_s + 1000.0, atol=1e-9)
    np.testing.assert_allclose(rec.columns["pedal_angle_deg"], rec01.columns["pedal_angle_deg"], atol=1e-12)
    np.testing.assert_array_equal(rec.columns["vr_indicator"], rec01.columns["vr_indicator"])
    err = np.abs(rec.columns["front_pressure_n"] - rec01.columns["front_pressure_n"])
    assert 0 < err.max() < 0.5   # the 1 kHz interpolation is not exact, and stays below the sensor noise
    res = identify([path], column_map=tmp_path / "s01.toml")
    assert res.biofeedback.structure == fit01.biofeedback.structure
    ref, got, std = _params(fit01), _params(res), _std(fit01)
    for k in ref:
        assert abs(got[k] - ref[k]) <= std[k], f"{k}: {got[k]} vs {ref[k]} +- {std[k]}"


def test_xdf_identify_and_convert_commands(tmp_path, rec01):
    pytest.importorskip("pyxdf")
    path = _xdf_twin(tmp_path, rec01)
    out = tmp_path / "conv" / "s01.csv"
    assert main(["convert", str(path), "--map", str(tmp_path / "s01.toml"), "--out", str(out)]) == 0
    back = load_recording(out)
    assert back.metadata["start_time_utc"] == "2024-02-28T10:15:30Z" and back.n_samples == rec01.n_samples
    np.testing.assert_array_equal(back.numeric("lsl_time_s"), read_recording(path, tmp_path / "s01.toml")
                                  .numeric("lsl_time_s"))
    model = tmp_path / "m.json"
    assert main(["identify", str(path), "--map", str(tmp_path / "s01.toml"), "--out", str(model), "--no-plot"]) == 0
    direct = SubjectModel.load(model)
    again = identify([out])
    assert direct.biofeedback.gain_n == pytest.approx(again.biofeedback.params["gain_n"], rel=1e-12)
    assert main(["identify", str(path), "--out", str(model), "--no-plot"]) == exit_codes.BAD_INPUT   # an XDF file needs --map


# ---------------------------------------------------------------------------------------
# Models and banks out
# ---------------------------------------------------------------------------------------
FOPDT_MODEL = SubjectModel(subject="s1", biofeedback=FOPDT(gain_n=19.0, time_constant_s=0.085, delay_s=0.2034),
                           plant=PedalParams(inertia_kg_m2=0.048, damping_nm_s_per_rad=1.8, stiffness_nm_per_rad=12.0),
                           lever_arm_m=0.12, max_pressure_difference_n=60.0)
SOPDT_MODEL = SubjectModel(subject="s2", biofeedback=SOPDT(gain_n=15.0, natural_frequency_rad_s=9.0,
                                                           damping_ratio=0.7, delay_s=0.22))
DOCUMENTED = ["export_format", "model_schema", "subject", "sample_time_s", "bio_structure", "bio_num", "bio_den",
              "bio_delay_s", "bio_numd", "bio_dend", "bio_delay_samples", "bio_gain_n", "plant_num", "plant_den",
              "plant_numd", "plant_dend", "plant_inertia_kg_m2", "plant_damping_nm_s_per_rad",
              "plant_stiffness_nm_per_rad", "plant_coulomb_friction_nm", "plant_gravity_torque_nm",
              "plant_torque_limit_nm", "lever_arm_m", "max_pressure_difference_n", "noise_encoder_noise_rad",
              "noise_pressure_noise_n"]


def _check_plant(v: dict, p: PedalParams, T: float) -> None:
    j, b, k = p.inertia_kg_m2, p.damping_nm_s_per_rad, p.stiffness_nm_per_rad
    np.testing.assert_allclose(v["plant_num"], [0, 0, 1 / j], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(v["plant_den"], [1, b / j, k / j], rtol=1e-12)
    numd, dend, _ = scipy.signal.cont2discrete(([1.0], [j, b, k]), T, method="zoh")  # the peer's ZOH
    np.testing.assert_allclose(v["plant_numd"], numd.ravel(), rtol=1e-7, atol=1e-15)
    np.testing.assert_allclose(v["plant_dend"], dend, rtol=1e-10)
    assert v["plant_inertia_kg_m2"] == j and v["plant_torque_limit_nm"] == p.torque_limit_nm


def test_export_subject_model_to_mat(tmp_path):
    FOPDT_MODEL.save(tmp_path / "m.json")
    assert main(["export-model", str(tmp_path / "m.json"), "--format", "mat"]) == 0
    v = scipy.io.loadmat(tmp_path / "m.mat", simplify_cells=True)
    assert set(DOCUMENTED) <= set(v)
    assert v["export_format"] == "dammrl.matlab-model/1" and v["model_schema"] == "dammrl.submodels/1"
    assert v["subject"] == "s1" and v["bio_structure"] == "fopdt" and v["sample_time_s"] == 1e-3
    K, tau, L, T = 19.0, 0.085, 0.2034, 1e-3
    np.testing.assert_allclose(v["bio_num"], [0, K / tau], rtol=1e-12)          # K / (tau s + 1), monic
    np.testing.assert_allclose(v["bio_den"], [1, 1 / tau], rtol=1e-12)
    a = math.exp(-T / tau)                                                       # exact ZOH, by hand
    np.testing.assert_allclose(v["bio_numd"], [0, K * (1 - a)], rtol=1e-10, atol=1e-15)
    np.testing.assert_allclose(v["bio_dend"], [1, -a], rtol=1e-12)
    assert v["bio_delay_s"] == L and v["bio_delay_samples"] == 203.0 and v["bio_time_constant_s"] == tau
    assert v["lever_arm_m"] == 0.12 and v["max_pressure_difference_n"] == 60.0
    _check_plant(v, FOPDT_MODEL.plant, T)
    raw = scipy.io.loadmat(tmp_path / "m.mat")
    assert raw["bio_den"].shape == (1, 2) and raw["bio_delay_s"].dtype == np.float64  # rows, doubles


def test_export_model_bank_to_mat_and_json(tmp_path):
    bank = build_bank([FOPDT_MODEL, SOPDT_MODEL], 2)
    bank.save(tmp_path / "bank.json")
    T = 0.01
    export_model(tmp_path / "bank.json", tmp_path / "bank.mat", sample_time_s=T)
    v = scipy.io.loadmat(tmp_path / "bank.mat", simplify_cells=True)
    assert v["model_schema"] == "dammrl.model-bank/1" and v["bank_size"] == 2.0 and v["sample_time_s"] == T
    np.testing.assert_array_equal(v["bank_weights"], [0.5, 0.5])
    assert list(v["bank_representatives"]) == bank.representatives
    by_subject = {m["subject"]: m for m in v["bank_models"]}
    s2 = by_subject["s2"]
    K, wn, z = 15.0, 9.0, 0.7
    np.testing.assert_allclose(s2["bio_num"], [0, 0, K * wn ** 2], rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(s2["bio_den"], [1, 2 * z * wn, wn ** 2], rtol=1e-12)
    numd, dend, _ = scipy.signal.cont2discrete(([K * wn ** 2], [1, 2 * z * wn, wn ** 2]), T, method="zoh")
    np.testing.assert_allclose(s2["bio_numd"], numd.ravel(), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(s2["bio_dend"], dend, rtol=1e-12)
    assert s2["bio_natural_frequency_rad_s"] == wn and s2["bio_damping_ratio"] == z and s2["bio_delay_samples"] == 22
    _check_plant(by_subject["s1"], FOPDT_MODEL.plant, T)
    assert main(["export-model", str(tmp_path / "bank.json"), "--out", str(tmp_path / "bank.export.json"),
                 "--sample-time", "0.01"]) == 0
    j = json.loads((tmp_path / "bank.export.json").read_text())
    assert set(j) == set(k for k in v if not k.startswith("__"))
    assert j["bank_models"][0]["bio_den"] == pytest.approx(list(v["bank_models"][0]["bio_den"]), rel=1e-15)


def test_export_controller_bank_to_mat_and_json(tmp_path):
    """A designed controller bank for a Simulink servo: the gains in bank order and the PID's filter at T."""
    bank = {"schema": "dammrl.controller-bank/1", "subject": "s1",
            "machine_pid": [{"gains": {"kp": 120.0, "ki": 30.0, "kd": 6.0}}, {"gains": {"kp": 60.0, "ki": 0.0, "kd": 2.0}}],
            "human_pd": [{"gains": {"kp": 8.0, "ki": 0.0, "kd": 0.5}}, {"gains": {"kp": 4.0, "ki": 0.0, "kd": 0.2}}]}
    (tmp_path / "c.json").write_text(json.dumps(bank))
    assert main(["export-model", str(tmp_path / "c.json")]) == 0
    v = scipy.io.loadmat(tmp_path / "c.mat", simplify_cells=True)
    assert v["model_schema"] == "dammrl.controller-bank/1" and v["subject"] == "s1"
    np.testing.assert_array_equal(v["machine_pid_kp"], [120.0, 60.0])
    np.testing.assert_array_equal(v["machine_pid_ki"], [30.0, 0.0])
    np.testing.assert_array_equal(v["machine_pid_kd"], [6.0, 2.0])
    np.testing.assert_array_equal(v["human_pd_kp"], [8.0, 4.0])
    np.testing.assert_array_equal(v["human_pd_kd"], [0.5, 0.2])
    tf, T = 0.01, 1e-3                                   # ControllerBank's derivative filter, the 1 kHz servo
    assert v["pid_derivative_time_constant_s"] == tf and v["pid_filter_coefficient_n"] == pytest.approx(100.0)
    assert v["pid_filter_pole"] == pytest.approx(tf / (tf + T)) and v["pid_filter_gain"] == pytest.approx(1 / (tf + T))
    assert v["pid_bumpless_time_constant_s"] == 0.05 and v["pid_tracking_time_constant_s"] == 0.1
    assert scipy.io.loadmat(tmp_path / "c.mat")["machine_pid_kp"].shape == (1, 2)
    assert main(["export-model", str(tmp_path / "c.json"), "--format", "json"]) == 0
    j = json.loads((tmp_path / "c.export.json").read_text())
    assert j["machine_pid_kd"] == [6.0, 2.0] and set(j) == set(k for k in v if not k.startswith("__"))


def test_export_model_errors(tmp_path, capsys):
    (tmp_path / "x.json").write_text(json.dumps({"schema": "dammrl.settings/1"}))
    assert main(["export-model", str(tmp_path / "x.json")]) == exit_codes.BAD_INPUT
    assert "x.json, column 'schema': not a subject model, model bank or controller bank" in capsys.readouterr().err
    (tmp_path / "c.json").write_text(json.dumps({"schema": "dammrl.controller-bank/1"}))
    assert main(["export-model", str(tmp_path / "c.json")]) == exit_codes.BAD_INPUT
    assert "c.json, column 'machine_pid': must be a non-empty list of controllers" in capsys.readouterr().err
    FOPDT_MODEL.save(tmp_path / "m.json")
    assert main(["export-model", str(tmp_path / "m.json"), "--sample-time", "0"]) == exit_codes.BAD_INPUT
    assert "column '--sample-time': must be a finite number > 0" in capsys.readouterr().err
    assert not (tmp_path / "m.mat").exists()


def test_xdf_without_pyxdf_names_the_extra(tmp_path, monkeypatch, capsys):
    t = np.arange(10) / 10.0
    path = write_xdf(tmp_path / "e.xdf", [_pedal_stream(t, 10 * t, np.zeros(10))])
    (tmp_path / "m.toml").write_text("[columns]\npedal_angle_deg = { stream = 'pedal', source = 'angle' }\n")
    monkeypatch.setitem(sys.modules, "pyxdf", None)  # what an install without the [lsl] extra sees
    assert main(["convert", str(path), "--map", str(tmp_path / "m.toml"), "--out", str(tmp_path / "e.csv")]) == exit_codes.USAGE
    err = capsys.readouterr().err
    assert "pip install 'dammrl-workbench[lsl]'" in err and "Traceback" not in err
    assert not (tmp_path / "e.csv").exists()
