"""Soak: a whole rehabilitation session against ``workbench robot-sim``, with the HMI open and LSL on.

Prints JSON. The deployment runtime (:class:`workbench.robot.runtime.DeployRuntime`, what
``workbench deploy --lsl --hmi-port P`` runs) drives a ``workbench robot-sim --speed SPEED`` child
for ``--minutes`` of robot time (default 30 at speed 4, about 7.5 minutes of wall time); beside it:

* a patient's page: a child process reading the HMI's event stream (``/events``) and polling
  ``/state`` twice a second (:data:`HMI_CLIENT`);
* a recorder: a child process pulling the three LSL streams (:data:`workbench.benchmarking.LSL_CONSUMER`),
  stopped (``SIGSTOP``) for ``--stall`` seconds of wall time (default 10) in the middle of the session,
  then continued. LSL stays on this machine (``LSLAPICFG`` = ``tests/lsl_api.cfg``).

Reported:

``per_minute``
    for every minute of robot time: the step's p50/p99 (the runtime's whole per-sample path, the
    sample's decoding excepted: :meth:`DeployRuntime._on_sample` with the log row and the LSL
    pushes), the runtime's own ``step_latency_us`` column's p50/p99, the process's RSS and open
    file descriptors at the minute's end (sampled every second of wall time while the session runs,
    not after its last sample, when the outlets and the HMI close).
``rss_growth_mb``, ``fd_growth``
    the last minute's end against the first minute's end (the first minute includes the warm-up of
    caches and allocators); a session that tripped is measured up to its last minute with samples,
    and ``outcome``, ``trip`` and ``notes`` say why it ended.
``effective_speed``
    robot time per wall time achieved: the simulated robot waits for a controller that lags (its
    elastic clock), so on a busy machine the session runs slower than ``--speed``.
``p99_last_over_first``
    the step p99 of the last minute over the first's.
``stall``
    the step p99 while the recorder was stopped against the same length of session right before it
    (``p99_minus_before_us``), the samples published, dropped by the publishing queue and received.
``rows``
    rows in the session log, the rows expected (``minutes * 60 * 100``), and the gaps in its
    ``time_s`` (consecutive rows more than a sensor period apart).

``acceptance`` holds the issue's criteria (RSS growth < 20 MB, no fd growth, last-minute p99 within
1.5x of the first's, every row logged, the stall costing the step no more than 1 ms at p99).
The wall-clock watchdogs of both ends (the controller's link watchdog, the robot's command watchdog)
are ``--watchdog`` seconds, default 1: on a shared, loaded machine the 0.25 s of the hardware default
measures the scheduler and ends the session with a protective stop, which is not what this measures
(``tests/test_deploy.py`` checks the 0.25 s watchdog). A nightly real-time run, on a quiet machine with
the hardware default: ``python benchmarks/bench_soak.py --speed 1 --watchdog 0.25 --out soak-nightly.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# Lab Streaming Layer on loopback only, before anything imports pylsl
os.environ["LSLAPICFG"] = str(ROOT / "tests" / "lsl_api.cfg")
sys.path.insert(0, str(ROOT / "tests"))

import numpy as np  # noqa: E402
from robot_helpers import RobotSimProcess, coach_actors_file  # noqa: E402

from workbench.benchmarking import (  # noqa: E402
    consumer_count,
    emit,
    machine,
    session_source_ids,
    start_lsl_consumer,
)
from workbench.robot.runtime import DeployConfig, DeployRuntime, load_actors  # noqa: E402
from workbench.robot.safety import SafetyLimits  # noqa: E402
from workbench.robot.session_log import read_session_log, sidecar_paths  # noqa: E402

SENSOR_RATE_HZ = 100.0
SETTING = 3

#: The patient's page in a child process: one thread reads ``/events``, the main loop polls ``/state``
#: every 0.5 s; once the server has gone (ten polls in a row fail: the session ended) it prints the counts
#: as JSON (a failed poll followed by a good one counts as an error before the end).
HMI_CLIENT = """
import json, sys, threading, time, urllib.request, urllib.error
base = sys.argv[1]
counts = {"events_bytes": 0, "state_polls": 0, "state_errors_before_end": 0}
def events():
    try:
        with urllib.request.urlopen(base + "/events", timeout=10) as r:
            while True:
                chunk = r.read1(65536)
                if not chunk:
                    return
                counts["events_bytes"] += len(chunk)
    except OSError:
        return
deadline = time.monotonic() + 60
while True:
    try:
        urllib.request.urlopen(base + "/state", timeout=5).read()
        break
    except OSError:
        if time.monotonic() > deadline:
            sys.exit("the HMI did not come up")
        time.sleep(0.05)
threading.Thread(target=events, daemon=True).start()
misses = 0
while misses < 10:
    time.sleep(0.5)
    try:
        urllib.request.urlopen(base + "/state", timeout=5).read()
        counts["state_polls"] += 1
        counts["state_errors_before_end"] += misses
        misses = 0
    except OSError:
        misses += 1
print(json.dumps(counts), flush=True)
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def process_usage() -> tuple[float, int]:
    """This process's resident set [MB] and open file descriptors."""
    with open("/proc/self/status") as f:
        rss_kb = next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))
    return rss_kb / 1024.0, len(os.listdir("/proc/self/fd"))


class Recorder:
    """Per-sample step times and robot times, preallocated (the recording itself must not grow the process)."""

    def __init__(self, n: int):
        # filled now: np.zeros' pages would be mapped on first write, and count as the session's growth
        self.step_s = np.full(n, np.nan)
        self.robot_s = np.full(n, np.nan)
        self.wall_s = np.full(n, np.nan)
        self.n = 0

    def wrap(self, rt: DeployRuntime) -> None:
        on_sample = rt._on_sample

        def timed(frame, *args):
            t0 = time.perf_counter()
            trip = on_sample(frame, *args)
            i = self.n
            if i < len(self.step_s):
                self.step_s[i], self.robot_s[i], self.wall_s[i] = time.perf_counter() - t0, frame.time_s, t0
                self.n = i + 1
            return trip
        rt._on_sample = timed


class Usage(threading.Thread):
    """Samples RSS and open fds once a second of wall time, with the robot time reached then."""

    def __init__(self, recorder: Recorder):
        super().__init__(daemon=True)
        self.recorder = recorder
        self.samples: list[tuple[float, float, int]] = []    # (robot time [s], RSS [MB], fds)
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.wait(1.0):
            n = self.recorder.n
            self.samples.append((self.recorder.robot_s[n - 1] if n else 0.0, *process_usage()))


def stall_later(proc: subprocess.Popen, at_s: float, stall_s: float, marks: dict) -> threading.Timer:
    """Stop ``proc`` ``at_s`` [s wall] from now for ``stall_s``; the wall times (perf_counter) go into ``marks``."""
    def stop():
        marks["stop"] = time.perf_counter()
        proc.send_signal(signal.SIGSTOP)
        time.sleep(stall_s)
        proc.send_signal(signal.SIGCONT)
        marks["cont"] = time.perf_counter()
    timer = threading.Timer(at_s, stop)
    timer.daemon = True
    timer.start()
    return timer


def pct(values, q: float) -> float | None:
    return float(np.percentile(values, q) * 1e6) if len(values) else None


def per_minute(rec: Recorder, log, usage: list[tuple[float, float, int]], minutes: int) -> list[dict]:
    step, robot = rec.step_s[:rec.n], rec.robot_s[:rec.n]
    logged = np.asarray(log.data["step_latency_us"]) * 1e-6
    logged_t = np.asarray(log.data["time_s"])
    out = []
    running = [u for u in usage if len(robot) and u[0] < robot[-1]]    # not the teardown after the last sample
    for m in range(minutes):
        sel = (robot >= 60 * m) & (robot < 60 * (m + 1))
        lsel = (logged_t >= 60 * m) & (logged_t < 60 * (m + 1))
        at_end = [u for u in running if u[0] < 60 * (m + 1)]
        rss, fds = (at_end[-1][1], at_end[-1][2]) if at_end else (None, None)
        out.append({"minute": m + 1, "samples": int(sel.sum()), "step_p50_us": pct(step[sel], 50),
                    "step_p99_us": pct(step[sel], 99), "runtime_step_p50_us": pct(logged[lsel], 50),
                    "runtime_step_p99_us": pct(logged[lsel], 99), "rss_mb": rss, "open_fds": fds})
    return out


def stall_figures(rec: Recorder, marks: dict) -> dict:
    step, wall = rec.step_s[:rec.n], rec.wall_s[:rec.n]
    if "cont" not in marks:
        return {"happened": False}
    length = marks["cont"] - marks["stop"]
    during = step[(wall >= marks["stop"]) & (wall < marks["cont"])]
    before = step[(wall >= marks["stop"] - length) & (wall < marks["stop"])]
    p_during, p_before = pct(during, 99), pct(before, 99)
    return {"happened": True, "wall_s": length, "samples_during": int(len(during)), "step_p99_during_us": p_during,
            "step_p99_before_us": p_before, "step_p50_during_us": pct(during, 50),
            "step_p50_before_us": pct(before, 50),
            "p99_minus_before_us": None if p_during is None or p_before is None else p_during - p_before}


def soak(tmp: Path, minutes: int, speed: float, stall_s: float, watchdog_s: float) -> dict:
    duration_s = 60.0 * minutes
    actors, actors_path = load_actors(coach_actors_file(tmp / "actors.json", setting=SETTING))
    log_path = tmp / "soak.csv"
    hmi_port = free_port()
    rec = Recorder(int(duration_s * SENSOR_RATE_HZ) + 1000)
    limits = dataclasses.replace(SafetyLimits(), link_timeout_s=watchdog_s)
    with RobotSimProcess("--speed", f"{speed:g}", "--sessions", "1", "--link-timeout", f"{watchdog_s:g}",
                         via_cli=True, timeout_s=120.0) as sim:
        rt = DeployRuntime(actors, DeployConfig(sim.url, duration_s, log_path, limits=limits, hmi_port=hmi_port,
                                                lsl=True, lsl_wait_s=30.0), actors_path=str(actors_path))
        rec.wrap(rt)
        pushed_dropped: list = [{}, {}]
        close_streams = rt._close_streams

        def counted_close():            # the publisher's counts, read as the runtime closes its streams
            if rt.streams is not None:
                streams = rt.streams
                close_streams()
                pushed_dropped[:] = [streams.pushed, streams.dropped]
            else:
                close_streams()
        rt._close_streams = counted_close
        consumer = start_lsl_consumer(session_source_ids(log_path.name))
        hmi = subprocess.Popen([sys.executable, "-c", HMI_CLIENT, f"http://127.0.0.1:{hmi_port}"],
                               stdout=subprocess.PIPE, text=True)
        usage = Usage(rec)
        marks: dict = {}
        timer = stall_later(consumer, duration_s / speed / 2.0, stall_s, marks)
        usage.start()
        t0 = time.perf_counter()
        try:
            result = rt.run()
        finally:
            wall_s = time.perf_counter() - t0
            usage.stop.set()
            timer.cancel()
            consumer.send_signal(signal.SIGCONT)
        streams_info = {"pushed": pushed_dropped[0], "dropped": pushed_dropped[1],
                    "received_by_consumer": consumer_count(consumer, 120.0)}
        hmi_counts = json.loads(hmi.communicate(timeout=120)[0].strip().splitlines()[-1])
    usage.join()
    log = read_session_log(log_path, required=("time_s", "step_latency_us", "sample_seq"))
    events_path = sidecar_paths(log_path)[0]
    events = [json.loads(line) for line in events_path.read_text().splitlines()]
    drop_events = [e for e in events if e.get("event") == "lsl_dropped"]
    pushed_note = [n for n in result.notes if n.startswith("LSL:")]
    robot_t = np.asarray(log.data["time_s"])
    minutes_out = per_minute(rec, log, usage.samples, minutes)
    ran = [m for m in minutes_out if m["samples"]]            # a session that tripped ends early
    first, last = ran[0], ran[-1]
    stall = stall_figures(rec, marks)
    stall.update(lsl=streams_info, lsl_dropped_events=drop_events, notes=pushed_note)
    gaps = np.abs(np.diff(robot_t) - 1.0 / SENSOR_RATE_HZ) > 1e-6
    rows = {"logged": int(len(robot_t)), "expected": int(round(duration_s * SENSOR_RATE_HZ)),
            "time_gaps": int(gaps.sum())}
    rss_growth = last["rss_mb"] - first["rss_mb"]
    fd_growth = last["open_fds"] - first["open_fds"]
    ratio = last["step_p99_us"] / first["step_p99_us"]
    acceptance = {"session_finished": result.outcome == "finished" and last["minute"] == minutes,
                  "rss_growth_below_20_mb": rss_growth < 20.0, "no_fd_growth": fd_growth <= 0,
                  "p99_last_within_1_5x_first": ratio <= 1.5,
                  "every_row_logged": rows["logged"] == rows["expected"] and rows["time_gaps"] == 0,
                  "stall_costs_at_most_1_ms_p99": bool(stall.get("happened"))
                  and stall["p99_minus_before_us"] <= 1000.0}
    return {"outcome": result.outcome, "exit_code": result.exit_code,
            "trip": None if result.trip is None else result.trip.to_dict(), "notes": result.notes,
            "robot_minutes_run": last["minute"], "wall_s": wall_s, "effective_speed": rows["logged"] / 100.0 / wall_s,
            "rss_growth_mb": rss_growth, "fd_growth": fd_growth, "p99_last_over_first": ratio,
            "rows": rows, "stall": stall, "hmi_client": hmi_counts, "per_minute": minutes_out,
            "acceptance": acceptance, "accepted": all(acceptance.values())}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=int, default=30, help="session length in robot minutes (default 30)")
    ap.add_argument("--speed", type=float, default=4.0, help="robot time per wall time (default 4; 1 = real time)")
    ap.add_argument("--stall", type=float, default=10.0,
                    help="the recorder's stall in the middle [s wall] (default 10)")
    ap.add_argument("--watchdog", type=float, default=1.0,
                    help="the wall-clock watchdog of both ends [s] (default 1; the hardware default is 0.25)")
    ap.add_argument("--out", help="also write the JSON here")
    args = ap.parse_args(argv)
    if args.minutes < 2:
        ap.error("--minutes must be at least 2 (the first minute is compared with the last)")
    with tempfile.TemporaryDirectory() as d:
        out = soak(Path(d), args.minutes, args.speed, args.stall, args.watchdog)
    emit({"benchmark": "bench_soak", "minutes": args.minutes, "speed": args.speed, "stall_s": args.stall,
          "watchdog_s": args.watchdog, **out,
          "machine": machine()}, args.out)


if __name__ == "__main__":
    main()
