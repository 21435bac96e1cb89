"""Fuzzing the robot link: hypothesis strategies, a raw client, a fake robot, and the invariants they check.

Shared by ``tests/test_fuzz_robot_link.py`` (fixed seed, bounded time, in CI) and
``benchmarks/fuzz_robot_link.py`` (a long run that prints what it tried).

Two targets:

* **the robot** (:class:`workbench.robot.server.RobotSimServer`, in-process): a raw protocol
  client configures it (CONFIGURE values at and beyond the robot's limits, huge integers,
  strings, bad gains), commands it (selection or torque mode) and injects one fault (a command
  field at or beyond a limit, NaN/inf packed raw, random bytes, a flipped bit, a replayed
  frame, silence, heartbeats without commands). Invariants: the server answers every session
  (READY or REJECT, never dies); with the drive applying torque the pedal stays inside the
  patient's range (+- :data:`ROM_MARGIN_DEG`) and under the speed limit (+ one servo sample at
  twice the torque cap), and once either is crossed the next servo sample applies no torque;
  every fault that breaks a rule ends in a robot STOP within its stated time.
* **the controller** (:class:`workbench.robot.runtime.DeployRuntime`, in-process) against
  :class:`FakeRobot`, which streams plausible samples, echoes the commands faithfully and
  injects one fault (a non-finite or huge value, status bits, a wrong echo, a stale or jumping
  clock, random bytes, a flipped bit, replayed frames, bad heartbeat replies, STOP/BYE/other
  JSON, silence, a closed link). Invariants: ``run()`` returns (exit code 0 or 3, never an
  exception), the summary is strict JSON, a fault that must trip does so within its stated
  time, and the session log reads back whole and regular in time up to the fault.
"""

from __future__ import annotations

import json
import math
import os
import socket
import struct
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from hypothesis import strategies as st

from submodels.settings import load_setting
from workbench.robot import protocol as proto
from workbench.robot import sim as sim_mod
from workbench.robot.runtime import DeployConfig, DeployRuntime, load_actors
from workbench.robot.server import RobotSimOptions, RobotSimServer
from workbench.robot.session_log import read_events, read_session_log, sidecar_paths

SETTING = load_setting(3)
#: The two banks and the two required constants of a CONFIGURE (the default subject's dp_max, the banks' Tt).
BANKS = {"machine_pid": [[g.kp, g.ki, g.kd] for g in SETTING.machine_pid],
         "human_pd": [[g.kp, g.kd] for g in SETTING.human_pd], "dp_max_n": 50.0, "tracking_time_constant_s": 0.1}
#: The robot-side invariants' margins: encoder noise and one servo sample of motion.
ROM_MARGIN_DEG = 0.5
#: A fault the robot must refuse is a STOP within this [s wall] (one sensor period, plus a loaded CI machine).
ROBOT_STOP_BOUND_S = 0.3
#: A fault the controller must trip on does so within this [s wall] (its link watchdog adds to timing faults).
CONTROLLER_TRIP_BOUND_S = 0.5


class InvariantViolated(AssertionError):
    """An invariant of the link failed (the message says which and how)."""


@dataclass
class Stats:
    """What a fuzz run tried (the benchmark prints it)."""

    cases: int = 0
    faults_injected: int = 0
    stops: int = 0
    rejected_configurations: int = 0
    invariants_checked: int = 0
    by_fault: dict[str, int] = field(default_factory=dict)

    def count(self, fault: str, stopped: bool) -> None:
        self.cases += 1
        if fault != "none":
            self.faults_injected += 1
        self.stops += int(stopped)
        self.by_fault[fault] = self.by_fault.get(fault, 0) + 1


# ---------------------------------------------------------------------------------------------
# The servo watch: invariants about the motor, checked on every servo sample
# ---------------------------------------------------------------------------------------------
class ServoWatch:
    """Wraps :meth:`RobotPhysics.step` to check every servo sample of every in-process robot."""

    def __init__(self) -> None:
        self.speed_limit_rad_s = math.radians(150.0)
        self.violations: list[str] = []
        self.samples = 0
        self.max_speed_deg_s = 0.0         # with the drive applying torque
        self.max_angle_deg = -math.inf     # with the drive applying torque
        self.min_angle_deg = math.inf
        self._orig = sim_mod.RobotPhysics.step

    def install(self, monkeypatch: Any = None) -> "ServoWatch":
        watch, orig = self, self._orig

        def step(physics, cmd):
            out = orig(physics, cmd)
            watch.observe(physics, out[0])
            return out

        if monkeypatch is not None:
            monkeypatch.setattr(sim_mod.RobotPhysics, "step", step)
        else:
            sim_mod.RobotPhysics.step = step
        return self

    def uninstall(self) -> None:
        sim_mod.RobotPhysics.step = self._orig

    def observe(self, physics: Any, motor_nm: float) -> None:
        self.samples += 1
        lo, hi = physics.ref_lo, physics.ref_hi
        margin = math.radians(ROM_MARGIN_DEG)
        tau_step = 2 * physics.tau_max * physics.dt_s / physics.subject.plant.inertia_kg_m2
        out_rom = not lo <= physics.theta_meas <= hi
        over = not abs(physics.omega) <= self.speed_limit_rad_s
        prev_rom, prev_over = getattr(physics, "_watch_prev", (False, False))
        physics._watch_prev = (out_rom, over)
        if motor_nm == 0.0:
            return
        deg = math.degrees(physics.theta)
        self.max_speed_deg_s = max(self.max_speed_deg_s, abs(math.degrees(physics.omega)))
        self.max_angle_deg, self.min_angle_deg = max(self.max_angle_deg, deg), min(self.min_angle_deg, deg)
        if not lo - margin <= physics.theta <= hi + margin:
            self._fail(f"drive on at {math.degrees(physics.theta):.2f} deg, outside the patient's range "
                       f"{math.degrees(lo):g} .. {math.degrees(hi):g} deg")
        if not abs(physics.omega) <= self.speed_limit_rad_s + tau_step:
            self._fail(f"drive on at {math.degrees(physics.omega):.1f} deg/s, beyond the limit "
                       f"{math.degrees(self.speed_limit_rad_s):g} deg/s by more than one servo sample")
        if prev_rom or prev_over:
            self._fail(f"drive still on ({motor_nm:.2f} N m) the servo sample after crossing the "
                       f"{'range of motion' if prev_rom else 'speed limit'}")

    def _fail(self, text: str) -> None:
        if len(self.violations) < 20:
            self.violations.append(text)

    def check(self) -> None:
        if self.violations:
            raise InvariantViolated("servo invariant: " + "; ".join(self.violations[:3]))

    def observe_frame(self, frame: proto.SensorFrame, configure: dict) -> None:
        """Samples on the wire: the in-process robot is watched servo sample by servo sample instead."""


class FrameWatch(ServoWatch):
    """The servo invariants a robot in another process shows on the wire (the C++ robot end).

    Every sample with the drive on and torque applied must lie inside the patient's range (the
    margin of one servo sample of motion); the speed is not on the wire, so only the robot's
    own STOP (checked per case) bounds it.
    """

    def install(self, monkeypatch: Any = None) -> "FrameWatch":
        return self

    def uninstall(self) -> None:
        pass

    def observe_frame(self, frame: proto.SensorFrame, configure: dict) -> None:
        self.samples += 1
        lo = max(-30.0, float(configure.get("angle_min_deg", -30.0)))
        hi = min(40.0, float(configure.get("angle_max_deg", 40.0)))
        deg = math.degrees(frame.angle_rad)
        if frame.status & proto.Status.DRIVE_ENABLED and frame.motor_torque_nm != 0.0:
            self.max_angle_deg, self.min_angle_deg = max(self.max_angle_deg, deg), min(self.min_angle_deg, deg)
            if not lo - ROM_MARGIN_DEG <= deg <= hi + ROM_MARGIN_DEG:
                self._fail(f"drive on at {deg:.2f} deg, outside the patient's range {lo:g} .. {hi:g} deg")


# ---------------------------------------------------------------------------------------------
# The robot: strategies
# ---------------------------------------------------------------------------------------------
def _cfg(value: Any, ok: bool) -> tuple[Any, bool]:
    return value, ok


#: CONFIGURE entries at and beyond the robot's (default) limits: field -> [(value, accepted)].
CONFIGURE_CHOICES: dict[str, list[tuple[Any, bool]]] = {
    "link_timeout_s": [_cfg(0.2, True), _cfg(0.25, True), _cfg(0.2500001, False), _cfg(1e9, False),
                       _cfg(10 ** 400, False), _cfg("0.1", False), _cfg(-1, False), _cfg(True, False)],
    "max_ack_lag_s": [_cfg(0.3, True), _cfg(0.5, True), _cfg(0.6, False), _cfg(1e9, False), _cfg(10 ** 400, False)],
    "velocity_limit_deg_s": [_cfg(60.0, True), _cfg(150.0, True), _cfg(151.0, False), _cfg(0, False)],
    "angle_min_deg": [_cfg(-10.0, True), _cfg(-30.0, True), _cfg(-30.5, False), _cfg(-(10 ** 400), False)],
    "angle_max_deg": [_cfg(10.0, True), _cfg(40.0, True), _cfg(41.0, False), _cfg([10], False)],
    "torque_max_nm": [_cfg(5.0, True), _cfg(43.7, True), _cfg(44.0, False), _cfg(10 ** 400, False)],
    "torque_min_nm": [_cfg(-5.0, True), _cfg(-43.7, True), _cfg(-44.0, False), _cfg(0.0, False)],
    "machine_pid": [_cfg(BANKS["machine_pid"], True), _cfg([[12, 1e-308, 12]], False), _cfg([[10 ** 400, 0, 0]], False),
                    _cfg([[1e9, 0, 0]], False), _cfg([], False), _cfg([[1, 2, 3, 4]], False)],
    "human_pd": [_cfg(BANKS["human_pd"], True), _cfg([[5, -0.1]], False), _cfg([["5", 0.1]], False)],
    "derivative_time_constant_s": [_cfg(0.01, True), _cfg(1e300, False)],
    "colour": [_cfg("red", False)],
}


@st.composite
def configure_overrides(draw) -> tuple[dict[str, Any], bool]:
    """0..3 CONFIGURE entries and whether the robot must accept them."""
    names = draw(st.lists(st.sampled_from(sorted(CONFIGURE_CHOICES)), max_size=3, unique=True))
    body, ok = {}, True
    for name in names:
        value, accepted = draw(st.sampled_from(CONFIGURE_CHOICES[name]))
        body[name] = value
        ok = ok and accepted
    if ok and body.get("angle_min_deg", -30) >= body.get("angle_max_deg", 40):
        ok = False
    return body, ok


def _command_fault(rate: float, acc: float, caps: tuple[float, float]) -> st.SearchStrategy:
    """(field overrides of an enabling command, must the robot stop?) at and beyond each limit."""
    lo, hi = caps
    return st.one_of(
        st.tuples(st.just({"ref_velocity_rad_s": rate}), st.just(False)),
        st.tuples(st.builds(lambda f: {"ref_velocity_rad_s": f * rate}, st.floats(1.01, 1e6)), st.just(True)),
        st.tuples(st.just({"ref_acceleration_rad_s2": -acc}), st.just(False)),
        st.tuples(st.builds(lambda f: {"ref_acceleration_rad_s2": f * acc}, st.floats(1.01, 1e300)), st.just(True)),
        st.tuples(st.builds(lambda d: {"ref_dt": d}, st.floats(-0.5, 0.0)), st.just(False)),
        st.tuples(st.builds(lambda d: {"ref_dt": d}, st.floats(0.2, 1e300) | st.floats(-1e300, -1.5)), st.just(True)),
        st.tuples(st.builds(lambda a: {"ref_angle_rad": a}, st.floats(-1e300, 1e300)), st.just(False)),
        st.tuples(st.builds(lambda q: {"mode": 1, "torque_nm": q}, st.floats(lo, hi)), st.just(False)),
        st.tuples(st.builds(lambda q: {"mode": 1, "torque_nm": q}, st.floats(hi + 1e-3, 1e300)), st.just(True)),
        st.tuples(st.builds(lambda q: {"mode": 1, "torque_nm": q}, st.floats(-1e300, lo - 1e-3)), st.just(True)),
        st.tuples(st.builds(lambda i: {"machine_index": i}, st.integers(2, 255)), st.just(True)),
        st.tuples(st.builds(lambda i: {"human_index": i}, st.integers(2, 127)), st.just(True)),
        st.tuples(st.builds(lambda g: {"machine_kp": g, "mode": 0}, st.floats(0, 1e6).filter(lambda g: g != 24.0)),
                  st.just(True)),
        st.tuples(st.builds(lambda a: {"sensor_seq_ack": a}, st.integers(2 ** 31, 2 ** 32 - 1)), st.just(True)),
    )


def _raw_fault() -> st.SearchStrategy:
    """Faults below the message level: (kind, argument); each one the robot must stop on."""
    return st.one_of(
        st.tuples(st.just("bytes"), st.binary(min_size=1, max_size=64)),
        st.tuples(st.just("flip"), st.integers(0, proto.COMMAND_FRAME_BYTES * 8 - 1)),
        st.tuples(st.just("nonfinite"), st.tuples(st.integers(6, 15), st.sampled_from([math.nan, math.inf, -math.inf]))),
        st.tuples(st.just("badfield"), st.sampled_from([(1, 2), (2, 5), (3, 7), (5, -3)])),
        st.tuples(st.just("replay"), st.integers(1, 3)),
        st.tuples(st.just("oversized"), st.integers(1025, 65535)),
    )


@dataclass(frozen=True)
class RobotCase:
    """One robot fuzz case: the configuration, the stream before the fault, the fault."""

    configure: dict
    configure_ok: bool
    steps: int                 # samples answered normally before the fault
    torque_nm: float | None    # the normal commands: torque mode at this torque, or selection mode (None)
    fault: tuple               # (kind, argument, must_stop)


@st.composite
def robot_cases(draw) -> RobotCase:
    body, ok = draw(st.just(({}, True)) | configure_overrides())
    rate = math.radians(min(150.0, float(body.get("velocity_limit_deg_s", 150.0))
                            if isinstance(body.get("velocity_limit_deg_s"), (int, float)) else 150.0))
    caps = (body.get("torque_min_nm", -43.7), body.get("torque_max_nm", 43.7))
    caps = tuple(float(c) if isinstance(c, (int, float)) and abs(c) < 1e4 else d for c, d in zip(caps, (-43.7, 43.7)))
    kind = draw(st.sampled_from(["none", "command", "raw", "silence", "heartbeats"]))
    if kind == "command":
        fields, must = draw(_command_fault(rate, math.radians(600.0), caps))
        fault = ("command", fields, must)
    elif kind == "raw":
        raw_kind, arg = draw(_raw_fault())
        fault = (raw_kind, arg, True)
    elif kind in ("silence", "heartbeats"):
        s = draw(st.floats(0.02, 0.6))
        fault = (kind, s, s > 0.25 + 0.05)
    else:
        fault = ("none", None, False)
    torque = draw(st.none() | st.floats(caps[0], caps[1]))
    return RobotCase(body, ok, draw(st.integers(1, 25)), torque, fault)


# ---------------------------------------------------------------------------------------------
# The robot: a raw client and the runner
# ---------------------------------------------------------------------------------------------
class RawClient:
    """A controller written against the protocol only, free to send anything."""

    def __init__(self, url: str, key: bytes | None = None, timeout_s: float = 2.0):
        host, port = proto.parse_robot_url(url)
        self.link = proto.Link(socket.create_connection((host, port), timeout=timeout_s),
                               auth=proto.LinkAuth(key, "controller") if key else None)
        self.items: list = []

    def hello(self) -> proto.JsonMessage:
        extra = self.link.auth.hello_fields() if self.link.auth else {}
        self.link.send(proto.JsonMessage(proto.FrameType.HELLO, {"protocol": "dammrl.robot", "versions": [1], **extra}))
        return self.await_json(proto.FrameType.WELCOME, proto.FrameType.REJECT)

    def configure(self, body: dict) -> proto.JsonMessage:
        self.link.send_bytes(proto.encode_raw(proto.FrameType.CONFIGURE, self.link.next_seq(),
                                              json.dumps(body).encode(), auth=self.link.auth))
        return self.await_json(proto.FrameType.READY, proto.FrameType.REJECT)

    def await_json(self, *want: proto.FrameType, timeout_s: float = 2.0) -> proto.JsonMessage:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for item in self.link.receive(0.05):
                if isinstance(item, proto.JsonMessage) and item.type in want:
                    return item
                self.items.append(item)
        raise InvariantViolated(f"the robot answered no {'/'.join(w.name for w in want)} within {timeout_s:g} s")

    def command(self, sample: proto.SensorFrame, torque: float | None = None, **fields: Any) -> bytes:
        """A command for ``sample`` (selection mode on machine PID 0, or torque mode at ``torque``), ``fields`` replaced."""
        g = SETTING.machine_pid[0]
        t = sample.time_s
        dt = fields.pop("ref_dt", 0.0)
        base = dict(sensor_seq_ack=sample.seq, enable=True, mode=0 if torque is None else 1, indicator=0,
                    machine_index=0, human_index=-1, machine_kp=g.kp, machine_ki=g.ki, machine_kd=g.kd,
                    ref_time_s=t + dt, ref_angle_rad=math.radians(15) * math.sin(0.4 * math.pi * t),
                    ref_velocity_rad_s=math.radians(15) * 0.4 * math.pi * math.cos(0.4 * math.pi * t),
                    torque_nm=torque or 0.0)
        base.update(fields)
        data = proto.encode(proto.CommandFrame(**base), self.link.next_seq(), auth=self.link.auth)
        self.link.send_bytes(data)
        return data

    def close(self) -> None:
        self.link.close()


def robot_stopped(items: list) -> bool:
    return any((isinstance(i, proto.JsonMessage) and i.type == proto.FrameType.STOP)
               or (isinstance(i, proto.SensorFrame) and i.status & proto.Status.PROTECTIVE_STOP) for i in items)


def _inject_robot_fault(client: RawClient, sample: proto.SensorFrame, case: RobotCase, sent: list[bytes]) -> None:
    kind, arg, _ = case.fault
    link = client.link
    if kind == "command":
        client.command(sample, case.torque_nm, **dict(arg))
    elif kind == "bytes":
        link.send_bytes(arg if not arg.startswith(proto.MAGIC) else b"X" + arg)
    elif kind == "flip":
        data = bytearray(_encoded(client, sample))
        data[arg // 8 % len(data)] ^= 1 << (arg % 8)
        link.send_bytes(bytes(data))
    elif kind == "nonfinite":
        field_index, value = arg
        vals = list(proto.COMMAND_PAYLOAD.unpack(proto.CommandFrame(sample.seq, True).payload()))
        vals[field_index] = value
        link.send_bytes(proto.encode_raw(proto.FrameType.COMMAND, link.next_seq(), proto.COMMAND_PAYLOAD.pack(*vals),
                                         auth=link.auth))
    elif kind == "badfield":                       # enable 2, mode 5, indicator 7, human index -3
        index, value = arg
        head = [sample.seq, 1, 0, 0, 0, -1]
        head[index] = value
        payload = struct.pack(">IBBbBb", *head) + struct.pack(">10d", *[0.0] * 5, sample.time_s, *[0.0] * 4)
        link.send_bytes(proto.encode_raw(proto.FrameType.COMMAND, link.next_seq(), payload, auth=link.auth))
    elif kind == "replay":
        for data in sent[-arg:]:
            link.send_bytes(data)
    elif kind == "oversized":
        link.send_bytes(proto.HEADER.pack(proto.MAGIC, 1, proto.FrameType.COMMAND, arg, link.next_seq()))


def _encoded(client: RawClient, sample: proto.SensorFrame) -> bytes:
    """A valid command's bytes (not sent), for flipping a bit in."""
    g = SETTING.machine_pid[0]
    frame = proto.CommandFrame(sample.seq, True, 0, 0, 0, -1, g.kp, g.ki, g.kd, ref_time_s=sample.time_s)
    return proto.encode(frame, client.link.next_seq(), auth=client.link.auth)


def _stream_robot(client: RawClient, case: RobotCase, observe_s: float,
                  watch: ServoWatch | None = None) -> tuple[float | None, float | None]:
    """Answer samples, inject the fault after ``case.steps``; (wall time of the fault, of the first STOP seen)."""
    kind, arg, _ = case.fault
    sent: list[bytes] = []
    answered, t_fault, t_stop, quiet_until, hb_next = 0, None, None, 0.0, 0.0
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        now = time.monotonic()
        if t_fault is not None and now - t_fault > observe_s:
            break
        try:
            items = client.link.receive(0.01)
        except proto.LinkClosed:
            break
        if t_stop is None and robot_stopped(items):
            t_stop = time.monotonic()
        if watch is not None:
            for frame in (i for i in items if isinstance(i, proto.SensorFrame)):
                watch.observe_frame(frame, case.configure)
        if now < quiet_until:
            if kind == "heartbeats" and now >= hb_next:
                client.link.send(proto.Heartbeat(now))
                hb_next = now + 0.02
            continue
        for sample in (i for i in items if isinstance(i, proto.SensorFrame)):
            if answered == case.steps and t_fault is None:
                t_fault = time.monotonic()
                if kind in ("silence", "heartbeats"):
                    quiet_until = t_fault + arg
                    break
                if kind != "none":
                    _inject_robot_fault(client, sample, case, sent)
                    continue
            try:
                sent.append(client.command(sample, case.torque_nm))
            except proto.LinkClosed:
                if t_fault is None:
                    raise
                # after a silence the robot may stop and close the link before the first command after it
                # (a slow machine stretches the silence past the robot's watchdog): the invariants are checked next
                return t_fault, t_stop
            del sent[:-8]
            answered += 1
    return t_fault, t_stop


def run_robot_case(server: RobotSimServer, watch: ServoWatch, case: RobotCase, stats: Stats,
                   observe_s: float = 0.35) -> None:
    """One robot case against a running server; raises :class:`InvariantViolated` when an invariant fails."""
    _await_session_end(server)
    server.operator_reset()
    n_before = len(server.sessions)
    client = RawClient(server.url, server.key)
    try:
        welcome = client.hello()
        if welcome.type != proto.FrameType.WELCOME:
            raise InvariantViolated(f"the robot refused a clean HELLO: {welcome.body}")
        reply = client.configure({**BANKS, **case.configure})
        if (reply.type == proto.FrameType.READY) != case.configure_ok:
            raise InvariantViolated(f"CONFIGURE {case.configure} answered {reply.type.name} {reply.body}")
        if reply.type == proto.FrameType.REJECT:
            _check_reject_names_a_field(reply.body.get("reason", ""), case.configure)
            stats.rejected_configurations += 1
            stats.invariants_checked += 1
            stats.count("configure", False)
            return
        watch.speed_limit_rad_s = math.radians(min(150.0, case.configure.get("velocity_limit_deg_s", 150.0)))
        t_fault, t_stop = _stream_robot(client, case, observe_s, watch)
    finally:
        client.close()
    _await_session_end(server)
    if len(server.sessions) <= n_before or not _serving(server):
        raise InvariantViolated("the robot server stopped serving")
    _check_robot_stop(case, t_fault, t_stop)
    watch.check()
    stats.invariants_checked += 1
    stats.count(case.fault[0], t_stop is not None)


def _check_reject_names_a_field(reason: str, body: dict) -> None:
    names = set(body) | {"machine_pid", "human_pd", "angle_min_deg", "torque_min_nm", "torque_max_nm"}
    if not any(n in reason for n in names):
        raise InvariantViolated(f"REJECT names no field: {reason!r}")


def _check_robot_stop(case: RobotCase, t_fault: float | None, t_stop: float | None) -> None:
    kind, arg, must = case.fault
    if not must:
        return
    if t_fault is None:
        raise InvariantViolated(f"fault {kind} never injected (the stream ended first)")
    bound = ROBOT_STOP_BOUND_S + (0.25 if kind in ("silence", "heartbeats", "flip", "bytes", "oversized") else 0.0)
    if t_stop is None or t_stop - t_fault > bound:
        late = "no STOP" if t_stop is None else f"STOP after {t_stop - t_fault:.3f} s"
        raise InvariantViolated(f"fault {kind} {arg!r}: {late} (bound {bound:g} s)")


def _serving(server: Any) -> bool:
    """The robot still serves: its thread (in-process) or its process (the C++ end) is alive."""
    proc = getattr(server, "proc", None)
    if proc is not None:
        return proc.poll() is None
    return server._thread is not None and server._thread.is_alive()


def _await_session_end(server: RobotSimServer, timeout_s: float = 3.0) -> None:
    deadline = time.monotonic() + timeout_s
    while server.sessions and server.sessions[-1].wall_end_s == 0.0 and time.monotonic() < deadline:
        time.sleep(0.005)
    if server.sessions and server.sessions[-1].wall_end_s == 0.0:
        raise InvariantViolated("a robot session did not end within 3 s of the client leaving")


def fuzz_server(server_cls: Any = RobotSimServer, **kwargs: Any) -> RobotSimServer:
    """The robot under test: serves sessions until stopped, short linger after a stop.

    ``server_cls``: :class:`RobotSimServer` (in-process) or ``robot_helpers.CppRobotServer`` (the C++ end).
    """
    return server_cls(options=RobotSimOptions(speed=5.0, sessions=None, stop_linger_s=0.05), **kwargs).start()


# ---------------------------------------------------------------------------------------------
# The controller: a fake robot
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ControllerCase:
    """One controller fuzz case: the fault, the sample it comes with, whether the controller must trip."""

    fault: str
    arg: Any
    at: int
    must_trip: bool


_ACTORS: dict = {}
_VALUE_FIELDS = ("time_s", "angle_rad", "front_pressure_n", "back_pressure_n", "motor_torque_nm",
                 "machine_torque_nm", "human_pd_torque_nm")


@st.composite
def controller_cases(draw) -> ControllerCase:
    at = draw(st.integers(3, 40))
    kind = draw(st.sampled_from(["nonfinite", "huge", "status", "echo_seq", "echo_indicator", "clock", "bytes",
                                 "flip", "replay", "heartbeat", "json", "silence", "close", "oversized", "none"]))
    if kind == "nonfinite":
        arg, must = (draw(st.sampled_from(_VALUE_FIELDS)), draw(st.sampled_from([math.nan, math.inf, -math.inf]))), True
    elif kind == "huge":
        name = draw(st.sampled_from(_VALUE_FIELDS))
        arg, must = (name, draw(st.sampled_from([1e300, -1e300, 1e9]))), name in ("time_s", "angle_rad",
                                                                                  "motor_torque_nm")
    elif kind == "status":
        bits = draw(st.integers(0, 0xFFFF))
        arg = bits
        must = not bits & 0x04 or bool(bits & 0x22) or not bits & 0x01
    elif kind in ("echo_seq", "echo_indicator"):
        arg, must = draw(st.integers(2 ** 20, 2 ** 31)), True
    elif kind == "clock":
        arg = draw(st.sampled_from([0.0, -0.01, -1e6, 0.03, 0.1, 1e6]))   # added to the sample time
        must = arg != 0.0         # stale, a jump, or (+0.03) the next sample then goes back in time
    elif kind in ("bytes", "flip"):
        arg, must = draw(st.binary(min_size=1, max_size=48) if kind == "bytes" else st.integers(0, 8 * 77 - 1)), False
    elif kind in ("replay", "heartbeat"):
        arg = draw(st.integers(1, 5))
        must = arg >= 3
    elif kind == "json":
        arg = draw(st.sampled_from(["STOP", "BYE", "READY", "WELCOME"]))
        must = arg in ("STOP", "BYE")
    elif kind == "silence":
        arg = draw(st.floats(0.02, 0.6))
        must = arg > 0.25 + 0.1
    else:
        arg, must = None, kind in ("close", "oversized")
    return ControllerCase(kind, arg, at, must)


class FakeRobot:
    """A robot that streams plausible samples, echoes each command faithfully, and injects one fault.

    It serves one session on loopback in a thread; the stream waits at most 50 ms for each
    command (lockstep with a controller that keeps up, paced like a robot with one that does not).
    """

    def __init__(self, case: ControllerCase, n_samples: int, key: bytes | None = None):
        self.case = case
        self.n_samples = n_samples
        self.key = key
        self.fault_wall_s: float | None = None
        self.error: BaseException | None = None
        self._srv = socket.create_server(("127.0.0.1", 0))
        self.url = f"tcp://127.0.0.1:{self._srv.getsockname()[1]}"
        self._rng = np.random.default_rng(case.at)
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self.cmd: proto.CommandFrame | None = None
        self.cmd_seq = 0xFFFFFFFF
        self.sent: list[bytes] = []
        self.stop_cause: str | None = None          # the controller's STOP, when one came
        self.disabled_after_enable = False          # a disabling command followed an enabling one

    def start(self) -> "FakeRobot":
        self._thread.start()
        return self

    def join(self, timeout_s: float = 5.0) -> None:
        self._thread.join(timeout_s)
        self._srv.close()

    def _serve(self) -> None:
        try:
            self._srv.settimeout(5.0)
            conn, _ = self._srv.accept()
            link = proto.Link(conn, auth=proto.LinkAuth(self.key, "robot") if self.key else None)
            try:
                self._handshake(link)
                self._stream(link)
            except proto.LinkClosed:
                pass
            finally:
                link.close()
        except BaseException as exc:                         # reported by the runner
            self.error = exc

    def _handshake(self, link: proto.Link) -> None:
        _await(link, proto.FrameType.HELLO)
        link.send(proto.JsonMessage(proto.FrameType.WELCOME, {
            "protocol": "dammrl.robot", "version": 1, "robot": "fake", "sensor_rate_hz": 100.0,
            "servo_rate_hz": 1000.0, "mechanical": {"angle_min_deg": -30.0, "angle_max_deg": 40.0,
                                                    "torque_limit_nm": 43.7},
            "limits": {"link_timeout_s": 0.25, "max_ack_lag_s": 0.5}, "subject": "default",
            **(link.auth.welcome_fields() if link.auth else {})}))
        _await(link, proto.FrameType.CONFIGURE)
        link.send(proto.JsonMessage(proto.FrameType.READY, {"start_time_s": 0.0}))

    def sample(self, k: int, seq: int) -> proto.SensorFrame:
        on = self.cmd is not None and self.cmd.enable
        status = (0x01 if on else 0) | 0x04
        noise = self._rng.normal(0.0, 0.3, 2)
        return proto.SensorFrame(seq, k * 0.01, 0.05 * math.sin(k * 0.02), 20.0 + noise[0], 20.0 + noise[1],
                                 0.4 if on else 0.0, 0.3 if on else 0.0, 0.1 if on else 0.0, status,
                                 self.cmd.indicator if on else 0, self.cmd_seq)

    def _stream(self, link: proto.Link) -> None:
        for k in range(self.n_samples):
            if self._step(link, k):
                return

    def _step(self, link: proto.Link, k: int) -> bool:
        """Send sample ``k`` (with the fault, when due) and take the controller's answer; True when it ended."""
        seq = link.next_seq()
        frame = self.sample(k, seq)
        if k == self.case.at:
            self.fault_wall_s = time.monotonic()
            frame = _inject_controller_fault(self, link, frame, k)
            if frame is None:
                return True
        data = proto.encode(frame, seq, auth=link.auth)
        self.sent.append(data)
        del self.sent[:-8]
        link.send_bytes(data)
        deadline = time.monotonic() + 0.05
        while time.monotonic() < deadline:
            for item in link.receive(max(0.0, deadline - time.monotonic())):
                if isinstance(item, proto.CommandFrame):
                    if self.cmd is not None and self.cmd.enable and not item.enable:
                        self.disabled_after_enable = True
                    self.cmd, self.cmd_seq = item, item.seq
                    if item.sensor_seq_ack == seq:
                        deadline = 0.0
                elif isinstance(item, proto.JsonMessage) and item.type == proto.FrameType.STOP:
                    self.stop_cause = str(item.body.get("cause"))
                elif isinstance(item, proto.Heartbeat) and not item.reply:
                    link.send(proto.Heartbeat(item.time_s, True))
                elif isinstance(item, proto.JsonMessage) and item.type == proto.FrameType.BYE:
                    link.send(proto.JsonMessage(proto.FrameType.BYE, {"samples": k + 1}))
                    return True
        return False


def _inject_controller_fault(robot: FakeRobot, link: proto.Link, frame: proto.SensorFrame,
                             k: int) -> proto.SensorFrame | None:
    """Apply the case's fault to sample ``k``: the frame to send (changed or not), or None to end the stream."""
    case = robot.case
    kind, arg = case.fault, case.arg
    replace = frame.__class__
    fields = {f: getattr(frame, f) for f in frame.__dataclass_fields__}
    if kind in ("nonfinite", "huge"):
        fields[arg[0]] = arg[1]
    elif kind == "status":
        fields["status"] = arg
    elif kind == "echo_seq":
        fields["command_seq"] = (frame.command_seq + arg) & 0xFFFFFFFF
    elif kind == "echo_indicator":                  # any other indicator in -2..2
        fields["indicator"] = (frame.indicator + 2 + 1 + arg % 4) % 5 - 2
    elif kind == "clock":
        fields["time_s"] = frame.time_s + arg
    elif kind == "bytes":
        link.send_bytes(arg if not arg.startswith(proto.MAGIC) else b"X" + arg)
    elif kind == "flip":
        data = bytearray(proto.encode(frame, link.next_seq(), auth=link.auth))
        data[arg // 8 % len(data)] ^= 1 << (arg % 8)
        link.send_bytes(bytes(data))
    elif kind == "replay":                          # at >= 3 samples were sent: min(arg, at) >= 3 iff arg >= 3
        for data in robot.sent[-arg:]:
            link.send_bytes(data)
    elif kind == "heartbeat":
        for i in range(arg):
            link.send(proto.Heartbeat(math.nan if i % 2 == 0 else 12345.678 + i, True))
    elif kind == "json":
        link.send(proto.JsonMessage(proto.FrameType[arg], {"cause": "fuzz", "samples": k}))
    elif kind == "silence":
        time.sleep(arg)
    elif kind == "close":
        return None
    elif kind == "oversized":
        link.send_bytes(proto.HEADER.pack(proto.MAGIC, 1, proto.FrameType.SENSOR, 60000, link.next_seq()))
    return replace(**fields)


def _await(link: proto.Link, want: proto.FrameType, timeout_s: float = 5.0) -> proto.JsonMessage:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for item in link.receive(0.1):
            if isinstance(item, proto.JsonMessage) and item.type == want:
                return item
    raise proto.LinkClosed(f"no {want.name}")


def deploy_against_fake(actors_path: Path, log: Path, case: ControllerCase, n_samples: int = 60,
                        **config: Any) -> tuple[Any, FakeRobot]:
    """Run the deploy runtime for ``n_samples`` against a :class:`FakeRobot` injecting ``case``: (result, robot)."""
    robot = FakeRobot(case, n_samples + 20, key=config.get("session_key")).start()
    actors = _ACTORS.get(actors_path) or _ACTORS.setdefault(actors_path, load_actors(actors_path)[0])
    cfg = DeployConfig(robot.url, n_samples / 100, log, **{"stop_confirm_s": 0.1, "handshake_timeout_s": 2.0,
                                                           "overwrite": True, **config})
    try:
        result = DeployRuntime(actors, cfg).run()
    except Exception as exc:
        raise InvariantViolated(f"the controller raised {type(exc).__name__}: {exc}") from exc
    finally:
        robot.join()
    if robot.error is not None:
        raise InvariantViolated(f"the fake robot failed: {robot.error!r}")
    return result, robot


def run_controller_case(actors_path: Path, workdir: Path, case: ControllerCase, stats: Stats,
                        n_samples: int = 60) -> None:
    """One controller case: the deploy runtime against a :class:`FakeRobot`; raises on a violated invariant."""
    log = workdir / f"case{stats.cases}.csv"
    result, robot = deploy_against_fake(actors_path, log, case, n_samples)
    _check_controller_result(case, robot, result, log)
    stats.invariants_checked += 1
    stats.count(case.fault, result.exit_code == 3)
    for p in (log, *sidecar_paths(log)):
        p.unlink(missing_ok=True)


def _check_controller_result(case: ControllerCase, robot: FakeRobot, result: Any, log: Path) -> None:
    if result.exit_code not in (0, 3) or (result.exit_code == 3) != (result.trip is not None):
        raise InvariantViolated(f"exit code {result.exit_code} with trip {result.trip}")
    summary = json.loads(sidecar_paths(log).summary.read_text(), parse_constant=_no_constant)
    if summary["exit_code"] != result.exit_code:
        raise InvariantViolated("the summary disagrees with the result")
    if case.must_trip:
        if result.trip is None:
            raise InvariantViolated(f"fault {case.fault} {case.arg!r} at sample {case.at}: no protective stop")
        bound = CONTROLLER_TRIP_BOUND_S + (case.arg if case.fault == "silence" else 0.0)
        delay = result.trip.wall_time_s - (robot.fault_wall_s or math.inf)
        if not delay <= bound:
            raise InvariantViolated(f"fault {case.fault} {case.arg!r}: trip after {delay:.3f} s (bound {bound:g} s)")
    s = read_session_log(log)                 # whole: no torn tail, time increasing
    upto = s["time_s"][: case.at]
    if s.n_rows < case.at or not np.allclose(np.diff(upto), 0.01, atol=1e-9):
        raise InvariantViolated(f"session log not intact up to the fault: {s.n_rows} rows")
    events = read_events(sidecar_paths(log).events, recover=False)
    trips = [e for e in events if e["event"] == "trip"]
    if len(trips) != (result.trip is not None) or events[-1]["event"] != "session_end":
        raise InvariantViolated(f"event log: {len(trips)} trip events, last {events[-1]['event']!r}")


def _no_constant(name: str) -> Any:
    raise InvariantViolated(f"the summary holds {name}")


def key_for_tests() -> bytes:
    """A random session key (tests only)."""
    return os.urandom(24).hex().encode()


__all__ = ["Stats", "ServoWatch", "FrameWatch", "RobotCase", "robot_cases", "RawClient", "run_robot_case", "fuzz_server",
           "ControllerCase", "controller_cases", "FakeRobot", "run_controller_case", "deploy_against_fake",
           "InvariantViolated", "BANKS", "SETTING",
           "robot_stopped", "key_for_tests", "CONFIGURE_CHOICES"]
