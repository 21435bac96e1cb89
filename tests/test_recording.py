"""Recording loader, validation errors (file, line, column) and segmentation."""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import numpy as np
import pytest

from identification.recording import (REQUIRED_COLUMNS, SegmentationOptions, check_segment, find_segments,
                                      load_recording, load_recordings, sidecar_path)
from submodels.errors import InputError

DATA = Path(__file__).resolve().parents[1] / "data"


@pytest.fixture(scope="module")
def lines() -> list[str]:
    """The bundled subject01 recording as text lines (header first)."""
    return gzip.decompress((DATA / "subject01.csv.gz").read_bytes()).decode().splitlines()


def write(tmp_path: Path, lines: list[str], name: str = "rec.csv") -> Path:
    p = tmp_path / name
    p.write_text("\n".join(lines) + "\n")
    return p


def set_cell(lines: list[str], line_no: int, column: str, value: str) -> list[str]:
    """Copy of ``lines`` with one cell replaced (``line_no`` is the 1-based file line)."""
    out = list(lines)
    header = out[0].split(",")
    cells = out[line_no - 1].split(",")
    cells[header.index(column)] = value
    out[line_no - 1] = ",".join(cells)
    return out


def test_bundled_recording_loads_with_units_and_sidecar():
    rec = load_recording(DATA / "subject01.csv.gz")
    assert rec.n_samples == 6750
    assert rec.dt_s == pytest.approx(0.01)
    assert set(REQUIRED_COLUMNS) <= set(rec.columns)
    assert rec.subject == "subject01"
    assert rec.calibration["lever_arm_m"] == 0.1
    assert set(np.unique(rec.indicator)) <= {-2, -1, 0, 1, 2}
    np.testing.assert_allclose(rec.pressure_difference_n,
                               rec.columns["front_pressure_n"] - rec.columns["back_pressure_n"])
    np.testing.assert_allclose(rec.angle_rad, np.radians(rec.columns["pedal_angle_deg"]))


def test_column_order_free_and_extra_columns_kept(tmp_path, lines):
    header = lines[0].split(",")
    order = list(reversed(range(len(header))))
    shuffled = [",".join([row.split(",")[j] for j in order] + ["note" if i == 0 else f"x{i}"])
                for i, row in enumerate(lines)]
    shuffled[0] = ",".join([header[j] for j in order] + ["event"])
    rec = load_recording(write(tmp_path, shuffled), sidecar=False)
    ref = load_recording(DATA / "subject01.csv.gz")
    for name in REQUIRED_COLUMNS:
        np.testing.assert_array_equal(rec.columns[name], ref.columns[name])
    assert rec.extra["event"][:2] == ["x1", "x2"]  # kept verbatim, nothing dropped
    with pytest.raises(InputError, match=r"rec\.csv, line 2, column 'event': not a number: 'x1'"):
        rec.numeric("event")


@pytest.mark.parametrize("line_no, column, value, message", [
    (10, "motor_torque_nm", "abc", r"line 10, column 'motor_torque_nm': not a number: 'abc'"),
    (11, "front_pressure_n", "", r"line 11, column 'front_pressure_n': empty cell"),
    (12, "back_pressure_n", "nan", r"line 12, column 'back_pressure_n': non-finite value 'nan'"),
    (13, "pedal_angle_deg", "inf", r"line 13, column 'pedal_angle_deg': non-finite value 'inf'"),
    (14, "vr_indicator", "3", r"line 14, column 'vr_indicator': indicator must be an integer in -2..2, got '3'"),
    (15, "vr_indicator", "1.5", r"line 15, column 'vr_indicator': indicator must be an integer in -2..2, got '1.5'"),
    (16, "vr_indicator", "-3", r"line 16, column 'vr_indicator': indicator must be an integer"),
    (20, "time_s", "0.17", r"line 20, column 'time_s': time not strictly increasing"),
    (21, "time_s", "0.195", r"line 21, column 'time_s': irregular sample time"),
])
def test_bad_cell_names_file_line_and_column(tmp_path, lines, line_no, column, value, message):
    path = write(tmp_path, set_cell(lines, line_no, column, value))
    with pytest.raises(InputError, match=r"rec\.csv, " + message):
        load_recording(path)


def test_missing_column(tmp_path, lines):
    header = lines[0].split(",")
    j = header.index("vr_indicator")
    cut = [",".join(c for i, c in enumerate(row.split(",")) if i != j) for row in lines]
    with pytest.raises(InputError, match=r"rec\.csv, line 1, column 'vr_indicator': missing column"):
        load_recording(write(tmp_path, cut))


def test_missing_sample_is_irregular_time(tmp_path, lines):
    cut = lines[:29] + lines[30:]  # drop file line 30
    with pytest.raises(InputError, match=r"line 30, column 'time_s': irregular sample time: step 0\.02 s.*"
                                         r"missing samples"):
        load_recording(write(tmp_path, cut))


def test_ragged_row_duplicate_header_and_short_file(tmp_path, lines):
    ragged = list(lines)
    ragged[40] = ragged[40].rsplit(",", 1)[0]
    with pytest.raises(InputError, match=r"line 41: row has 6 cells, the header has 7"):
        load_recording(write(tmp_path, ragged))
    dup = [lines[0].replace("ref_angle_deg", "time_s")] + lines[1:]
    with pytest.raises(InputError, match=r"line 1, column 'time_s': duplicate column name"):
        load_recording(write(tmp_path, dup))
    with pytest.raises(InputError, match=r"needs at least two data rows, found 1"):
        load_recording(write(tmp_path, lines[:2]))
    with pytest.raises(InputError, match=r"nothere\.csv: file not found"):
        load_recording(tmp_path / "nothere.csv")


def test_blank_lines_keep_line_numbers(tmp_path, lines):
    spaced = lines[:5] + [""] + set_cell(lines, 8, "motor_torque_nm", "oops")[5:]
    with pytest.raises(InputError, match=r"line 9, column 'motor_torque_nm': not a number: 'oops'"):
        load_recording(write(tmp_path, spaced))


def test_sidecar_is_validated(tmp_path, lines):
    path = write(tmp_path, lines)
    sidecar_path(path).write_text(json.dumps({"subject": "s", "colour": "red"}))
    with pytest.raises(InputError, match=r"rec\.json, column 'colour': unknown sidecar key"):
        load_recording(path)
    sidecar_path(path).write_text(json.dumps({"calibration": {"lever_arm_m": -1}}))
    with pytest.raises(InputError, match=r"rec\.json, column 'calibration.lever_arm_m': must be a finite number > 0"):
        load_recording(path)
    sidecar_path(path).write_text("{\"subject\": ")
    with pytest.raises(InputError, match=r"rec\.json, line 1: invalid JSON"):
        load_recording(path)


def test_recordings_fitted_jointly_must_share_the_rate(tmp_path, lines):
    slow = [lines[0]] + [",".join([f"{0.02 * i:.2f}"] + row.split(",")[1:]) for i, row in enumerate(lines[1:])]
    a = write(tmp_path, lines, "a.csv")
    b = write(tmp_path, slow, "b.csv")
    with pytest.raises(InputError, match=r"b\.csv, column 'time_s': sample time 0\.02 s differs"):
        load_recordings([a, b])


def test_segments_match_the_protocol():
    rec = load_recording(DATA / "subject01.csv.gz")
    truth = json.loads((DATA / "subject01.truth.json").read_text())["segments_s"]
    segs = {s.kind: s for s in find_segments(rec)}
    assert set(segs) == {"biofeedback", "plant"}
    t = rec.time_s
    pl = segs["plant"]
    assert t[pl.start] == pytest.approx(truth["plant"][0], abs=0.011)
    assert t[pl.stop - 1] == pytest.approx(truth["plant"][1], abs=0.011)
    bio = segs["biofeedback"]
    assert t[bio.start] <= truth["biofeedback"][0] and t[bio.stop - 1] >= truth["biofeedback"][1] - 1.0
    assert bio.stop <= pl.start


def test_sidecar_segments_override(tmp_path, lines):
    path = write(tmp_path, lines)
    sidecar_path(path).write_text(json.dumps({"segments": {"biofeedback": [[1.0, 30.0]]}}))
    segs = find_segments(load_recording(path))
    assert [s.kind for s in segs] == ["biofeedback"]
    assert segs[0].recording.time_s[segs[0].start] == pytest.approx(1.0)


def test_segment_too_short_names_its_lines(tmp_path, lines):
    path = write(tmp_path, lines)
    sidecar_path(path).write_text(json.dumps({"segments": {"biofeedback": [[1.0, 6.0]], "plant": [[47.0, 50.0]]}}))
    bio, plant = find_segments(load_recording(path))
    with pytest.raises(InputError, match=r"rec\.csv, line 102, column 'vr_indicator': biofeedback segment "
                                         r"\(lines 102-602, 5\.0 s\) too short to fit"):
        check_segment(bio)
    with pytest.raises(InputError, match=r"line 4702, column 'motor_torque_nm': plant segment .* too short"):
        check_segment(plant, SegmentationOptions())


def test_session_log_with_extra_columns_and_required_subset(tmp_path):
    """The deployment runtime's session log: the same columns plus its own (text) ones."""
    rows = ["time_s,vr_indicator,front_pressure_n,back_pressure_n,machine_controller,safety"]
    for i in range(50):
        rows.append(f"{i * 0.01:.2f},{(i // 10) % 3 - 1},{30 + i % 5},{31},{i % 2},ok")
    path = write(tmp_path, rows, "session.csv")
    with pytest.raises(InputError, match=r"session\.csv, line 1, column 'ref_angle_deg': missing column"):
        load_recording(path)
    rec = load_recording(path, required=("vr_indicator", "front_pressure_n", "back_pressure_n"))
    assert rec.n_samples == 50 and rec.extra["safety"][0] == "ok"
    np.testing.assert_array_equal(rec.numeric("machine_controller")[:3], [0, 1, 0])


def test_a_bad_early_line_stops_the_read_before_the_rest_of_the_file(tmp_path, lines):
    """The reader streams: a bad 3rd line is reported without reading on. The file's far end is
    not UTF-8 at all, which a reader that read the whole file first would report instead."""
    bad = lines[:2] + [lines[2].replace(lines[2].split(",")[1], "abc", 1)]
    p = tmp_path / "long.csv"
    with p.open("wb") as fh:
        fh.write(("\n".join(bad + lines[3:] * 4) + "\n").encode())
        fh.write(b"\xff\xfe not text \xff\n")
    with pytest.raises(InputError, match="not a number: 'abc'") as exc:
        load_recording(p)
    assert exc.value.line == 3 and exc.value.column == "ref_angle_deg"
    p.write_bytes(("\n".join(lines[:3]) + "\n").encode() + b"\xff\xfe\n")   # ... while a bad tail is still found
    with pytest.raises(InputError, match="not UTF-8"):
        load_recording(p)


def test_time_order_message_prints_plain_numbers(tmp_path, lines):
    t = [ln.split(",") for ln in lines[1:4]]
    swapped = [lines[0], ",".join(t[1]), ",".join(t[0])] + lines[4:50]
    with pytest.raises(InputError, match=r"time not strictly increasing \(0\.01 then 0\.0\)") as exc:
        load_recording(write(tmp_path, swapped))
    assert "np.float64" not in str(exc.value)
