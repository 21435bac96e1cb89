"""Crash-safe session logs: the sample CSV, the event log, and their readers.

A deployment writes three files next to each other (``SESSION`` is the ``--log`` path without
its suffix):

``SESSION.csv``
    One row per sensor sample in the recording format (``time_s, ref_angle_deg,
    pedal_angle_deg, motor_torque_nm, front_pressure_n, back_pressure_n, vr_indicator``, see
    :data:`RECORDING_COLUMNS`) followed by the agents' actions and the runtime's signals
    (:data:`SESSION_COLUMNS`). Rows are buffered and appended one *block* at a time (default
    10 rows, one decision period), each block flushed to the operating system at once and
    ``fsync``-ed every few blocks (on a helper thread, so a slow disk never stalls the control
    loop), so a crash of the process loses at most the block in
    progress and a power cut at most the blocks since the last ``fsync``. A line is written
    whole or not at all from the reader's point of view: the writer ends every line with a
    newline, so a final line without one is a torn write.
``SESSION.events.jsonl``
    One JSON object per line, written and flushed immediately: session start, every rejected
    frame with its reason, sequence gaps, every safety trip with its cause, the end.
``SESSION.json``
    The recording sidecar (subject, calibration, session facts), written atomically at the
    start, so ``identification.recording.load_recording`` reads the CSV as a recording. Its
    ``session.start_utc`` is the absolute start time (ISO 8601, UTC) and
    ``session.start_lsl_time_s`` the :data:`LSL_TIME_COLUMN` clock read at the same moment, so
    every row's UTC time is ``start_utc + (lsl_time_s - start_lsl_time_s)`` (aligning the session
    with EMG/EEG recordings of the same lab); at the end the recording format's ``start_time_utc``
    (the ``time_s = 0`` sample's) is added.
``SESSION.summary.json``
    Written atomically at the end (:func:`submodels.io.write_json_atomic`): outcome, exit
    code, latency statistics, counts.

:func:`read_session_log` reads the CSV back. A file whose tail is torn (a crash mid-write)
is refused unless ``recover=True``, in which case the torn rows are dropped and reported in
:attr:`SessionLog.dropped`; damage anywhere but the tail is always an error naming the line.
"""

from __future__ import annotations

import contextlib
import json
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, NamedTuple, Sequence

import numpy as np

from submodels.errors import InputError, WriteFailure
from submodels.io import fsync, jsonable, refused_write
from submodels.recording_file import (
    RECORDING_COLUMNS,
    DroppedLine,
    base_name,
    read_table,
)

#: Extra columns of a deployment session log, after :data:`RECORDING_COLUMNS`.
SESSION_EXTRA_COLUMNS = (
    "human_action",          # human agent's action index 0..4 in force (indicator = action - 2)
    "machine_action",        # machine agent's action: index of the machine PID in force
    "machine_torque_nm",     # mean machine PID output over the sample interval (robot report)
    "human_pd_torque_nm",    # mean human PD output over the sample interval (robot report)
    "est_angle_deg",         # estimator's pedal angle
    "est_velocity_deg_s",    # estimator's angular velocity
    "est_human_torque_nm",   # estimator's human torque
    "sample_seq",            # sensor frame sequence number
    "robot_status",          # robot status bits (workbench.robot.protocol.Status)
    "drive_enabled",         # 1 if the command sent for this sample enabled the drive
    "step_latency_us",       # controller compute time for this sample [us]
    "lsl_time_s",            # when the sample was received, LSL's clock [s] (see LSL_TIME_COLUMN)
)
#: The receive-time column: :func:`pylsl.local_clock` when the sample was taken up, the timestamp
#: the sample has on the ``dammrl-pedal`` stream (``deploy --lsl``, :mod:`workbench.robot.lsl`). Without
#: ``--lsl`` it is :func:`time.monotonic`, which on Linux is the same clock (``CLOCK_MONOTONIC``,
#: what liblsl's ``local_clock`` reads). Printed to the microsecond; the streams' timestamps are
#: rounded likewise, so the two are equal. ``session.start_utc`` and ``session.start_lsl_time_s``
#: in ``SESSION.json`` map it to absolute UTC time.
LSL_TIME_COLUMN = "lsl_time_s"
SESSION_COLUMNS = RECORDING_COLUMNS + SESSION_EXTRA_COLUMNS
_INT_COLUMNS = frozenset({"vr_indicator", "human_action", "machine_action", "sample_seq", "robot_status",
                          "drive_enabled"})
_COLUMN_FORMATS = {LSL_TIME_COLUMN: "%.6f"}     # a clock of days of uptime, to the microsecond


class SessionPaths(NamedTuple):
    """The files of one session beside its CSV ``SESSION.csv``."""

    events: Path      #: ``SESSION.events.jsonl``
    summary: Path     #: ``SESSION.summary.json``
    metadata: Path    #: ``SESSION.json``, the recording sidecar (subject, calibration) the identification loader reads


def sidecar_paths(log_path: str | Path) -> SessionPaths:
    """The event log, summary and recording-sidecar paths beside a session CSV."""
    p = Path(log_path)
    name = base_name(p)
    return SessionPaths(p.with_name(name + ".events.jsonl"), p.with_name(name + ".summary.json"),
                        p.with_name(name + ".json"))


class SessionLogWriter:
    """Append-only CSV writer with per-block flushing.

    Parameters
    ----------
    path : str or Path
        The CSV to create.
    columns : sequence of str, default :data:`SESSION_COLUMNS`
    block_rows : int, default 10
        Rows per block; a block is written and flushed in one ``write`` call.
    fsync_every_blocks : int, default 10
        ``os.fsync`` after this many blocks (and at :meth:`close`); 1 fsyncs every block.
    overwrite : bool, default False
        Replace an existing file; by default an existing session log is never touched.

    Raises
    ------
    InputError
        If the file exists (without ``overwrite``) or cannot be created.

    Notes
    -----
    A failed ``fsync`` on the helper thread is kept in :attr:`sync_error` and raised (as
    ``OSError``) by the next :meth:`flush_block`, so the control loop learns of it at once.
    """

    def __init__(self, path: str | Path, columns: Sequence[str] = SESSION_COLUMNS, *, block_rows: int = 10,
                 fsync_every_blocks: int = 10, overwrite: bool = False):
        if block_rows < 1 or fsync_every_blocks < 1:
            raise InputError("block_rows and fsync_every_blocks must be >= 1", column="block_rows")
        self.path = Path(path)
        self.columns = tuple(columns)
        self.block_rows = int(block_rows)
        self.fsync_every_blocks = int(fsync_every_blocks)
        self._fmt = ",".join(_COLUMN_FORMATS.get(c, "%d" if c in _INT_COLUMNS else "%.10g")
                             for c in self.columns) + "\n"
        self._pending: list[str] = []
        self.rows_written = 0
        self.blocks_written = 0
        self._sync_wanted = threading.Event()
        self._sync_stop = False
        #: The error of a failed ``fsync`` on the helper thread (None while every one succeeded).
        self.sync_error: OSError | None = None
        self._syncer: threading.Thread | None = None
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = open(self.path, "w" if overwrite else "x", encoding="utf-8", newline="")
        except FileExistsError:
            raise InputError("session log already exists; choose a new name (a session log is never "
                             "overwritten unless asked)", path=self.path) from None
        except OSError as exc:
            _raise_refused(exc, self.path)
            raise InputError(f"cannot create session log: {exc.strerror or exc}", path=self.path) from None
        with refused_write(self.path):
            self._fh.write(",".join(self.columns) + "\n")
        self._sync()
        # fsync off the control loop: a slow disk must not stall the loop (flush already hands
        # every block to the OS, which is what survives a crash of this process)
        self._syncer = threading.Thread(target=self._sync_loop, name=f"fsync-{self.path.name}", daemon=True)
        self._syncer.start()

    def _sync_loop(self) -> None:
        while True:
            self._sync_wanted.wait()
            self._sync_wanted.clear()
            if self._sync_stop:
                return
            try:
                self._fsync()
            except OSError as exc:
                self.sync_error = exc          # raised by the next flush_block, on the control thread
                return
            except ValueError:                 # the file was closed under us: close() is running
                return

    def _fsync(self) -> None:
        fsync(self._fh.fileno(), self.path)

    def append(self, row: Sequence[float]) -> None:
        """Buffer one row (values in :attr:`columns` order); writes a block when it is full."""
        if len(row) != len(self.columns):
            raise ValueError(f"row has {len(row)} values, log has {len(self.columns)} columns")
        self._pending.append(self._fmt % tuple(row))
        if len(self._pending) >= self.block_rows:
            self.flush_block()

    def flush_block(self) -> None:
        """Write the buffered rows (if any) in one call and flush them to the OS.

        Raises
        ------
        WriteFailure
            The write failed (e.g. the disk is full), or an earlier ``fsync`` did (:attr:`sync_error`);
            an ``OSError``, so the runtime's protective stop for a failing log applies.
        """
        err = self.sync_error
        if err is not None:
            raise WriteFailure(self.path, err.errno or 0, None, getattr(err, "free_bytes", None), "fsync failed")
        if not self._pending:
            return
        block = "".join(self._pending)
        with refused_write(self.path, needed_bytes=len(block.encode())):
            self._fh.write(block)
            self._fh.flush()
        self.rows_written += len(self._pending)
        self._pending.clear()
        self.blocks_written += 1
        if self.blocks_written % self.fsync_every_blocks == 0:
            self._sync_wanted.set()

    def _sync(self) -> None:
        with refused_write(self.path):
            self._fh.flush()
        self._fsync()

    @property
    def closed(self) -> bool:
        return self._fh.closed

    def close(self) -> None:
        """Write what is buffered, fsync and close (idempotent)."""
        if self._fh.closed:
            return
        try:
            try:
                self.flush_block()
            finally:
                if self._syncer is not None:        # stopped even when the last write failed
                    self._sync_stop = True
                    self._sync_wanted.set()
                    self._syncer.join()
            self._sync()
        finally:
            self._fh.close()

    def __enter__(self) -> "SessionLogWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class EventLog:
    """JSON-lines event log, one object per line, flushed (and fsync-ed) per event.

    Every event has ``event`` (its kind) and ``wall_time_s`` (seconds since the log was
    opened, monotonic clock) plus its own fields.
    """

    def __init__(self, path: str | Path, *, overwrite: bool = False, clock=None):

        self.path = Path(path)
        self._clock = clock or time.monotonic
        self._t0 = self._clock()
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = open(self.path, "w" if overwrite else "x", encoding="utf-8")
        except FileExistsError:
            raise InputError("event log already exists; choose a new session name", path=self.path) from None
        except OSError as exc:
            _raise_refused(exc, self.path)
            raise InputError(f"cannot create event log: {exc.strerror or exc}", path=self.path) from None
        self.count = 0

    def write(self, event: str, *, sync: bool = False, **fields: Any) -> dict[str, Any]:
        """Append one event; ``sync=True`` also fsyncs (used for trips and the end)."""
        record = {"event": event, "wall_time_s": round(self._clock() - self._t0, 6)}
        record.update({k: jsonable(v, non_finite="name") for k, v in fields.items()})  # "nan" stays readable
        if not self._fh.closed:
            with refused_write(self.path):
                self._fh.write(json.dumps(record, allow_nan=False, separators=(",", ":")) + "\n")
                self._fh.flush()
            if sync:
                fsync(self._fh.fileno(), self.path)
        self.count += 1
        return record

    def close(self) -> None:
        if not self._fh.closed:
            try:
                with refused_write(self.path):
                    self._fh.flush()
                fsync(self._fh.fileno(), self.path)
            finally:
                with contextlib.suppress(OSError):     # the buffered rest of a refused write: raised above
                    self._fh.close()


def _raise_refused(exc: OSError, path: Path) -> None:
    """A log that cannot be created because the file system refuses (read-only, full): a WriteFailure."""
    failure = WriteFailure.from_os_error(exc, path, detail="creating it")
    if failure is not None and not isinstance(exc, (FileNotFoundError, NotADirectoryError)):
        raise failure from None


# ---------------------------------------------------------------------------------------------
# Readers
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SessionLog:
    """A session CSV read back.

    Attributes
    ----------
    path : Path
    columns : tuple of str
    data : dict of str -> ndarray, shape (n_rows,)
    dropped : tuple of DroppedLine
        Torn lines dropped from the end of the file (only with ``recover=True``).
    """

    path: Path
    columns: tuple[str, ...]
    data: dict[str, np.ndarray]
    dropped: tuple[DroppedLine, ...] = field(default=())

    @property
    def n_rows(self) -> int:
        return int(self.data[self.columns[0]].size) if self.columns else 0

    @property
    def truncated(self) -> bool:
        """True when a torn tail was dropped."""
        return bool(self.dropped)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.data[name]

    def report(self) -> str:
        """One-line account of what was read and dropped."""
        text = f"{self.path}: {self.n_rows} rows"
        if self.dropped:
            text += "; dropped " + "; ".join(f"line {d.line} ({d.reason})" for d in self.dropped)
        return text


def read_session_log(path: str | Path, *, recover: bool = False,
                     required: Iterable[str] = RECORDING_COLUMNS) -> SessionLog:
    """Read a session CSV written by :class:`SessionLogWriter`.

    Parameters
    ----------
    path : str or Path
    recover : bool, default False
        Drop a torn tail (a last line without its newline, or trailing lines with the wrong
        number of fields or unparsable numbers) and report it in :attr:`SessionLog.dropped`.
        Without it such a file raises :class:`InputError` naming the line.
    required : iterable of str
        Columns that must be present (default: the recording format).

    Returns
    -------
    SessionLog

    Raises
    ------
    InputError
        Missing file or header, missing column, a bad line before the tail, a torn tail
        without ``recover`` (:func:`submodels.recording_file.read_table` reads the file), or
        non-increasing ``time_s``.
    """
    path = Path(path)
    table = read_table(path, required=required, noun="session log", append_only=True, recover=recover)
    if "time_s" in table.values and table.n_rows > 1:
        dt = np.diff(table.values["time_s"])
        if np.any(dt <= 0):
            raise table.error(int(np.argmax(dt <= 0)) + 1, "time_s does not increase", column="time_s")
    return SessionLog(path, table.header, table.values, table.dropped)


def read_events(path: str | Path, *, recover: bool = True) -> list[dict[str, Any]]:
    """Read an event log; a torn last line is dropped when ``recover`` (the default), else an error."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError("event log not found", path=path) from None
    out: list[dict[str, Any]] = []
    lines = text.split("\n")
    for i, line in enumerate(lines, start=1):
        if not line:
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            if i == len(lines) and recover:
                break
            raise InputError("invalid JSON event line", path=path, line=i) from None
        out.append(rec)
    return out


__all__ = ["RECORDING_COLUMNS", "SESSION_EXTRA_COLUMNS", "SESSION_COLUMNS", "LSL_TIME_COLUMN", "SessionPaths",
           "sidecar_paths", "SessionLogWriter",
           "EventLog", "DroppedLine", "SessionLog", "read_session_log", "read_events"]
