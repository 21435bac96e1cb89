"""Session logs: per-block flushing, what a crash leaves on disk, torn-tail recovery, the event log."""

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from submodels.errors import InputError
from workbench.robot.session_log import (RECORDING_COLUMNS, SESSION_COLUMNS, EventLog, SessionLogWriter,
                                         read_events, read_session_log, sidecar_paths)


def row(k):
    r = [0.0] * len(SESSION_COLUMNS)
    r[0] = k * 0.01
    r[1] = np.sin(k * 0.01)
    r[2] = 0.5 * k
    r[6] = (k // 10) % 5 - 2
    return r


def disk_rows(path):
    return len(path.read_text().splitlines()) - 1


def test_rows_reach_the_disk_one_block_at_a_time(tmp_path):
    p = tmp_path / "s.csv"
    w = SessionLogWriter(p, block_rows=10)
    assert p.read_text().splitlines() == [",".join(SESSION_COLUMNS)]
    for k in range(25):
        w.append(row(k))
        assert disk_rows(p) == (k + 1) // 10 * 10       # another reader sees whole blocks only
    w.close()
    log = read_session_log(p)
    assert log.n_rows == 25 and not log.truncated and log.columns == SESSION_COLUMNS
    np.testing.assert_allclose(log["pedal_angle_deg"], 0.5 * np.arange(25))
    np.testing.assert_array_equal(log["vr_indicator"], [(k // 10) % 5 - 2 for k in range(25)])


def test_existing_log_is_never_overwritten(tmp_path):
    p = tmp_path / "s.csv"
    p.write_text("precious\n")
    with pytest.raises(InputError, match="already exists"):
        SessionLogWriter(p)
    assert p.read_text() == "precious\n"
    SessionLogWriter(p, overwrite=True).close()
    assert p.read_text().startswith("time_s,")


def test_a_killed_writer_loses_at_most_the_block_in_progress(tmp_path):
    """A real crash: the writing process dies (os._exit, no close, no flush) mid-block."""
    p = tmp_path / "crash.csv"
    code = textwrap.dedent(f"""
        import os
        from workbench.robot.session_log import SessionLogWriter, SESSION_COLUMNS
        w = SessionLogWriter({str(p)!r}, block_rows=10)
        for k in range(57):
            w.append([k * 0.01] + [1.0] * (len(SESSION_COLUMNS) - 1))
        os._exit(9)
    """)
    assert subprocess.run([sys.executable, "-c", code], timeout=60).returncode == 9
    log = read_session_log(p)
    assert log.n_rows == 50                              # 5 whole blocks; the 7 rows in progress are lost
    np.testing.assert_allclose(log["time_s"], 0.01 * np.arange(50))


def write_log(p, n=30):
    with SessionLogWriter(p, block_rows=10) as w:
        for k in range(n):
            w.append(row(k))


def test_torn_tail_is_refused_then_recovered_explicitly(tmp_path):
    p = tmp_path / "s.csv"
    write_log(p)
    data = p.read_bytes()
    p.write_bytes(data[:-17])                             # cut in the middle of the last row
    with pytest.raises(InputError, match="torn tail .*recover=True") as err:
        read_session_log(p)
    assert err.value.line == 31 and str(p) in str(err.value)
    log = read_session_log(p, recover=True)
    assert log.n_rows == 29 and log.truncated
    assert log.dropped[0].line == 31 and "no newline" in log.dropped[0].reason
    assert "dropped line 31" in log.report()


def test_torn_multi_line_tail_is_recovered(tmp_path):
    p = tmp_path / "s.csv"
    write_log(p)
    with open(p, "a") as fh:
        fh.write("0.31,1,2\n0.32,1,")                       # a short row and a torn one
    log = read_session_log(p, recover=True)
    assert log.n_rows == 30 and [d.line for d in log.dropped] == [32, 33]


def test_damage_before_the_tail_is_always_an_error(tmp_path):
    p = tmp_path / "s.csv"
    write_log(p)
    lines = p.read_text().splitlines(keepends=True)
    lines[5] = "0.04,oops\n"
    p.write_text("".join(lines))
    with pytest.raises(InputError, match="not a torn tail") as err:
        read_session_log(p, recover=True)
    assert err.value.line == 6


@pytest.mark.parametrize("text, match", [("", "empty session log"), ("time_s,ref_angle_deg\n0,0\n", "missing column"),
                                         ("time_s", "header line is torn")])
def test_header_problems(tmp_path, text, match):
    p = tmp_path / "s.csv"
    p.write_text(text)
    with pytest.raises(InputError, match=match):
        read_session_log(p)


def test_time_must_increase(tmp_path):
    p = tmp_path / "s.csv"
    p.write_text(",".join(RECORDING_COLUMNS) + "\n0,0,0,0,0,0,0\n0.01,0,0,0,0,0,0\n0.01,0,0,0,0,0,0\n")
    with pytest.raises(InputError, match="time_s does not increase") as err:
        read_session_log(p)
    assert err.value.line == 4


def test_event_log_and_sidecar_names(tmp_path):
    paths = sidecar_paths(tmp_path / "day1" / "session.csv")
    assert [q.name for q in paths] == ["session.events.jsonl", "session.summary.json", "session.json"]
    ev = EventLog(paths.events)
    ev.write("rejected", reason="frame seq 4: CRC mismatch", value=float("nan"))
    ev.write("trip", sync=True, cause="link watchdog")
    with open(paths.events, "a") as fh:                   # a torn last event (crash mid-write)
        fh.write('{"event": "ses')
    events = read_events(paths.events)
    assert [e["event"] for e in events] == ["rejected", "trip"]
    assert events[0]["value"] == "nan" and "wall_time_s" in events[0]
    with pytest.raises(InputError, match="invalid JSON event line"):
        read_events(paths.events, recover=False)
    assert json.loads(paths.events.read_text().splitlines()[1])["cause"] == "link watchdog"
