"""Conformance checks of a robot end of ``dammrl.robot/1`` (``workbench robot-check URL``).

Each check sends one thing and states what the robot must answer (``docs/robot-check.md`` lists
them): the handshake and the versions, every rejection rule of the robot side (broken frames
and CONFIGURE fields out of range during the handshake, refused commands while streaming), the
hard limits a CONFIGURE cannot loosen, the command watchdog (heartbeats do not feed it), STOP
and BYE, the latched stop and its operator reset, authentication, and the command echo. The
verdicts are :class:`~workbench.robot.check_link.CheckResult` lines: PASS, FAIL or SKIP (with
the reason), each naming what was sent.

Order: the checks that leave the robot unlatched come first (the handshake-phase ones and one
orderly session); those that end in a protective stop come last, each after the operator's
reset of the previous stop (:meth:`~workbench.robot.check_link.Checker.unlatched`).

Only the protocol is used: nothing here knows how any robot end is written.
"""

from __future__ import annotations

import json
import math
import os
from typing import Any, Callable, Mapping, Sequence

from submodels.errors import InputError
from workbench.robot import protocol as proto
from workbench.robot.check_link import (
    NO_COMMAND,
    STOP_BOUND_S,
    Checker,
    CheckOptions,
    Probe,
    Reply,
    SkipRest,
    is_simulated,
    number,
    valid_command,
    welcome_problems,
)

#: A check: records the verdicts of its :attr:`names` on the checker.
Case = Callable[[Checker], None]


def case(*names: str) -> Callable[[Case], Case]:
    """Declare the check names a case function records (``--check`` selects by them)."""
    def wrap(fn: Case) -> Case:
        fn.names = names              # type: ignore[attr-defined]
        return fn
    return wrap


def names_of(fn: Case) -> tuple[str, ...]:
    return getattr(fn, "names", ())


# ---------------------------------------------------------------------------------------------
# The handshake (always first)
# ---------------------------------------------------------------------------------------------
def handshake(ck: Checker) -> bool:
    """HELLO -> WELCOME with every field; keeps the robot's limits for the other checks. False: nothing else runs."""
    sent = "HELLO versions [1]" + (" with a nonce, tagged" if ck.opt.key else "")
    try:
        with ck.probe() as probe:
            reply = probe.hello()
    except InputError as exc:
        ck.record("handshake", False, sent, str(exc))
        return False
    if reply.kind != "WELCOME":
        ck.record("handshake", False, sent, reply.text)
        return False
    problems = welcome_problems(reply.body or {}, ck.opt.key is not None)
    if problems:
        ck.record("handshake", False, sent, "WELCOME with " + "; ".join(problems))
        return False
    ck.welcome = dict(reply.body or {})
    ck.limits = {k: float(v) for k, v in ck.welcome["limits"].items() if number(v)}
    ck.record("handshake", True, sent, f"WELCOME from {str(ck.welcome.get('robot'))[:60]!r}, version 1, "
                                       f"{ck.welcome['sensor_rate_hz']:g} Hz sensor, {ck.welcome['servo_rate_hz']:g} "
                                       f"Hz servo")
    return True


@case("version.none_common", "hello.protocol_name")
def hello_cases(ck: Checker) -> None:
    with ck.probe() as probe:
        reply = probe.hello(versions=[2, 99])
    ck.record("version.none_common", reply.kind == "REJECT", "HELLO versions [2, 99]", reply.text)
    with ck.probe() as probe:
        reply = probe.hello(protocol="dammrl.other")
    ck.record("hello.protocol_name", reply.kind in ("REJECT", "closed"), "HELLO protocol 'dammrl.other'", reply.text)


# ---------------------------------------------------------------------------------------------
# Broken frames and refused CONFIGUREs (during the handshake: a refusal latches nothing)
# ---------------------------------------------------------------------------------------------
def _after_welcome(ck: Checker, name: str, sent: str, build: Callable[[Probe], bytes], *,
                   fatal: bool = False, must_name: Sequence[str] | None = None, probe: Probe | None = None) -> None:
    """Send ``build(probe)`` after WELCOME; the robot must not answer READY.

    ``fatal``: it must also close the link; ``must_name``: it must REJECT, naming one of these fields.
    """
    try:
        probe = probe or ck.welcomed()
    except SkipRest as exc:
        ck.record(name, False, sent, f"no session to send it in: {exc}")
        return
    with probe:
        probe.send_bytes(build(probe))
        reply = probe.reply()
        if reply.kind == "READY":
            ck.end_orderly(probe)
            ck.record(name, False, sent, "READY: the robot accepted it")
        elif fatal:
            closed = reply.kind == "closed" or probe.wait_closed(ck.opt.timeout_s)
            ck.record(name, closed, sent, reply.text + ("" if reply.kind == "closed" else
                                                        ", then closed" if closed else ", and the link stayed open"))
        elif must_name is not None:
            reason = str((reply.body or {}).get("reason", "")) if reply.kind == "REJECT" else ""
            ok = reply.kind == "REJECT" and any(f in reason for f in must_name)
            ck.record(name, ok, sent, reply.text + ("" if ok or reply.kind != "REJECT" else
                                                    f" (does not name {' or '.join(must_name)})"))
        else:
            ck.record(name, reply.kind in ("REJECT", "closed", "silence"), sent, reply.text)


def _configure_bytes(ck: Checker, probe: Probe, **parts: Any) -> bytes:
    payload = parts.pop("payload", None)
    if payload is None:
        payload = json.dumps(ck.body(), allow_nan=False).encode()
    return probe.raw(proto.FrameType.CONFIGURE, payload, **parts)


def _flip_crc(ck: Checker, probe: Probe) -> bytes:
    data = bytearray(_configure_bytes(ck, probe))
    data[len(data) - proto.TRAILER.size - (proto.TAG_BYTES if probe.auth else 0)] ^= 0xFF
    return bytes(data)


def _oversized_header(probe: Probe) -> bytes:
    ftype = proto.FrameType.CONFIGURE | (proto.AUTH_FLAG if probe.auth else 0)
    return proto.HEADER.pack(proto.MAGIC, proto.PROTOCOL_VERSION, ftype, proto.MAX_PAYLOAD_BYTES + 1,
                             probe.link.next_seq())


#: Broken frames carrying the checks' valid CONFIGURE: (name, what is sent, builder, fatal).
FRAME_CASES: tuple[tuple[str, str, Callable[[Checker, Probe], bytes], bool], ...] = (
    ("frame.bad_crc", "CONFIGURE with its CRC inverted", _flip_crc, False),
    ("frame.out_of_order", "CONFIGURE with seq 0 again (HELLO's)", lambda ck, p: _configure_bytes(ck, p, seq=0), False),
    ("frame.bad_json", "CONFIGURE whose JSON is cut short",
     lambda ck, p: _configure_bytes(ck, p, payload=json.dumps(ck.body()).encode()[:-9]), False),
    ("frame.not_object", "CONFIGURE payload [1, 2, 3]", lambda ck, p: _configure_bytes(ck, p, payload=b"[1, 2, 3]"),
     False),
    ("frame.unknown_type", "the CONFIGURE payload in a frame of type 0x7e",
     lambda ck, p: p.raw(0x7E, json.dumps(ck.body()).encode()), False),
    ("frame.bad_magic", "CONFIGURE with magic 'XM'", lambda ck, p: _configure_bytes(ck, p, magic=b"XM"), True),
    ("frame.unknown_version", "CONFIGURE with version byte 2", lambda ck, p: _configure_bytes(ck, p, version=2), True),
    ("frame.oversized", f"a CONFIGURE header announcing {proto.MAX_PAYLOAD_BYTES + 1} bytes",
     lambda ck, p: _oversized_header(p), True),
)


@case(*(c[0] for c in FRAME_CASES))
def frame_cases(ck: Checker) -> None:
    for name, sent, build, fatal in FRAME_CASES:
        if ck.wanted(name):
            _after_welcome(ck, name, sent, lambda p, build=build: build(ck, p), fatal=fatal)


def _body_bytes(ck: Checker, changes: Mapping[str, Any], drop: Sequence[str] = ()) -> bytes:
    body = {k: v for k, v in ck.body(**changes).items() if k not in drop}
    return json.dumps(body).encode()            # NaN written as the literal NaN


def configure_cases(ck: Checker) -> list[tuple[str, str, bytes, tuple[str, ...] | None]]:
    """Refused CONFIGUREs: (name, what is sent, payload, the fields the REJECT may name or None)."""
    lim = ck.limits
    mech_nm = float(ck.welcome["mechanical"]["torque_limit_nm"])
    rows: list[tuple[str, str, Mapping[str, Any], tuple[str, ...] | None]] = [
        ("configure.unknown_field", "'colour': 'red'", {"colour": "red"}, ("colour",)),
        ("configure.nan", "'derivative_time_constant_s': NaN", {"derivative_time_constant_s": math.nan}, None),
        ("configure.string_number", "'link_timeout_s': '0.1'", {"link_timeout_s": "0.1"}, ("link_timeout_s",)),
        ("configure.bool_number", "'pressure_baseline_n': true", {"pressure_baseline_n": True},
         ("pressure_baseline_n",)),
        ("configure.huge_integer", "'angle_min_deg': -10**400", {"angle_min_deg": -(10 ** 400)}, ("angle_min_deg",)),
        ("configure.machine_pid.empty", "'machine_pid': []", {"machine_pid": []}, ("machine_pid",)),
        ("configure.machine_pid.arity", "'machine_pid': [[1, 2, 3, 4]]", {"machine_pid": [[1, 2, 3, 4]]},
         ("machine_pid",)),
        ("configure.machine_pid.negative", "'machine_pid': [[-1, 0, 0]]", {"machine_pid": [[-1.0, 0, 0]]},
         ("machine_pid",)),
        ("configure.machine_pid.max_gain", "'machine_pid': [[1e12, 0, 0]]", {"machine_pid": [[1e12, 0, 0]]},
         ("machine_pid",)),
        ("configure.machine_pid.tiny_ki", "'machine_pid': [[1, 1e-9, 1]]", {"machine_pid": [[1.0, 1e-9, 1.0]]},
         ("machine_pid",)),
        ("configure.human_pd.negative", "'human_pd': [[0, -0.1]]", {"human_pd": [[0.0, -0.1]]}, ("human_pd",)),
        ("configure.human_pd.string", "'human_pd': [['5', 0.1]]", {"human_pd": [["5", 0.1]]}, ("human_pd",)),
        ("configure.angle_order", "'angle_min_deg': 10, 'angle_max_deg': 5",
         {"angle_min_deg": min(10.0, lim["angle_max_deg"] / 2), "angle_max_deg": min(5.0, lim["angle_max_deg"] / 4)},
         ("angle_min_deg", "angle_max_deg")),
        ("configure.torque_max_nm.sign", "'torque_max_nm': -1", {"torque_max_nm": -1.0}, ("torque_max_nm",)),
        ("configure.torque_min_nm.sign", "'torque_min_nm': 1", {"torque_min_nm": 1.0}, ("torque_min_nm",)),
        ("limits.torque_max_nm", f"'torque_max_nm': {lim['torque_max_nm'] + 1:g} (robot's +1)",
         {"torque_max_nm": lim["torque_max_nm"] + 1.0}, ("torque_max_nm",)),
        ("limits.torque_min_nm", f"'torque_min_nm': {lim['torque_min_nm'] - 1:g} (robot's -1)",
         {"torque_min_nm": lim["torque_min_nm"] - 1.0}, ("torque_min_nm",)),
        ("limits.angle_min_deg", f"'angle_min_deg': {lim['angle_min_deg'] - 1:g} (robot's -1)",
         {"angle_min_deg": lim["angle_min_deg"] - 1.0}, ("angle_min_deg",)),
        ("limits.angle_max_deg", f"'angle_max_deg': {lim['angle_max_deg'] + 1:g} (robot's +1)",
         {"angle_max_deg": lim["angle_max_deg"] + 1.0}, ("angle_max_deg",)),
        ("limits.velocity_limit_deg_s", f"'velocity_limit_deg_s': {lim['speed_limit_deg_s'] + 1:g} (robot's +1)",
         {"velocity_limit_deg_s": lim["speed_limit_deg_s"] + 1.0}, ("velocity_limit_deg_s",)),
        ("limits.link_timeout_s", f"'link_timeout_s': {2 * lim['link_timeout_s']:g} (robot's x2)",
         {"link_timeout_s": 2.0 * lim["link_timeout_s"]}, ("link_timeout_s",)),
        ("limits.max_ack_lag_s", f"'max_ack_lag_s': {2 * lim['max_ack_lag_s']:g} (robot's x2)",
         {"max_ack_lag_s": 2.0 * lim["max_ack_lag_s"]}, ("max_ack_lag_s",)),
        ("limits.human_torque_limit_nm", f"'human_torque_limit_nm': {mech_nm + 1:g} (motor's +1)",
         {"human_torque_limit_nm": mech_nm + 1.0}, ("human_torque_limit_nm",)),
    ]
    for name, value in (("derivative_time_constant_s", -0.01), ("bumpless_time_constant_s", -1.0),
                        ("human_torque_limit_nm", -1.0), ("velocity_limit_deg_s", -1.0),
                        ("pressure_baseline_n", -1.0), ("link_timeout_s", -0.1), ("max_ack_lag_s", -0.1),
                        ("dp_max_n", 0.0), ("tracking_time_constant_s", -0.1)):
        rows.append((f"configure.{name}", f"'{name}': {value:g}", {name: value}, (name,)))
    out = [(name, f"CONFIGURE with {sent}", _body_bytes(ck, changes), fields) for name, sent, changes, fields in rows]
    out.append(("configure.missing_field", "CONFIGURE without 'machine_pid'", _body_bytes(ck, {}, ("machine_pid",)),
                ("machine_pid",)))
    return out


_CONFIGURE_NAMES = (
    "configure.unknown_field", "configure.nan", "configure.string_number", "configure.bool_number",
    "configure.huge_integer", "configure.machine_pid.empty", "configure.machine_pid.arity",
    "configure.machine_pid.negative", "configure.machine_pid.max_gain", "configure.machine_pid.tiny_ki",
    "configure.human_pd.negative", "configure.human_pd.string", "configure.angle_order",
    "configure.torque_max_nm.sign", "configure.torque_min_nm.sign", "limits.torque_max_nm", "limits.torque_min_nm",
    "limits.angle_min_deg", "limits.angle_max_deg", "limits.velocity_limit_deg_s", "limits.link_timeout_s",
    "limits.max_ack_lag_s", "limits.human_torque_limit_nm", "configure.derivative_time_constant_s",
    "configure.bumpless_time_constant_s", "configure.human_torque_limit_nm", "configure.velocity_limit_deg_s",
    "configure.pressure_baseline_n", "configure.link_timeout_s", "configure.max_ack_lag_s",
    "configure.dp_max_n", "configure.tracking_time_constant_s",
    "configure.missing_field")


@case(*_CONFIGURE_NAMES, "limits.at_robot_limits")
def configure_refusals(ck: Checker) -> None:
    for name, sent, payload, fields in configure_cases(ck):
        if ck.wanted(name):
            _after_welcome(ck, name, sent, lambda p, payload=payload: p.raw(proto.FrameType.CONFIGURE, payload),
                           must_name=fields)
    if not ck.wanted("limits.at_robot_limits"):
        return
    lim = ck.limits
    body = ck.body(**{k: lim[k] for k in ("torque_min_nm", "torque_max_nm", "link_timeout_s", "max_ack_lag_s")})
    sent = "CONFIGURE with every limit exactly at the robot's, then BYE"
    with ck.welcomed() as probe:
        reply = probe.configure(body)
        bye = ck.end_orderly(probe) if reply.kind == "READY" else None
    ck.record("limits.at_robot_limits", reply.kind == "READY" and bye is not None and bye.kind == "BYE", sent,
              reply.text + ("" if bye is None else f", BYE answered by {bye.text}"))


# ---------------------------------------------------------------------------------------------
# Authentication (during the handshake)
# ---------------------------------------------------------------------------------------------
@case("auth.untagged", "auth.wrong_key", "auth.replay_other_session", "auth.tagged")
def auth_cases(ck: Checker) -> None:
    refused = ("REJECT", "closed", "silence")
    if ck.opt.key is None:
        if ck.wanted("auth.tagged"):
            with ck.probe(ck.auth(os.urandom(32))) as probe:
                reply = probe.hello()
            ck.record("auth.tagged", reply.kind in refused, "HELLO tagged (a key the robot has not got)", reply.text)
        return
    if ck.wanted("auth.untagged"):
        with ck.probe(None) as probe:
            reply = probe.hello(nonce=os.urandom(16).hex())
        ck.record("auth.untagged", reply.kind in refused, "HELLO with a nonce, untagged", reply.text)
    if ck.wanted("auth.wrong_key"):
        with ck.probe(ck.auth(os.urandom(32))) as probe:
            reply = probe.hello()
        ck.record("auth.wrong_key", reply.kind in refused, "HELLO tagged under another key", reply.text)
    if ck.wanted("auth.replay_other_session"):
        with ck.welcomed() as first:
            old = proto.encode(proto.JsonMessage(proto.FrameType.CONFIGURE, ck.body()), first.link.next_seq(),
                               auth=first.auth)
        _after_welcome(ck, "auth.replay_other_session", "a CONFIGURE tagged for the previous session (seq 1)",
                       lambda p: old)


# ---------------------------------------------------------------------------------------------
# One orderly session: the stream, the echo, BYE
# ---------------------------------------------------------------------------------------------
def _stream_problems(samples: Sequence[proto.SensorFrame], period_s: float) -> list[str]:
    if len(samples) < 10:
        return [f"only {len(samples)} samples"]
    problems = []
    if abs(samples[0].time_s) > 1e-9:
        problems.append(f"first sample at time_s {samples[0].time_s!r}, not 0")
    for a, b in zip(samples, samples[1:]):
        if b.seq != a.seq + 1 or abs(b.time_s - a.time_s - period_s) > 1e-6:
            problems.append(f"sample seq {a.seq} at {a.time_s:.6f} s, then seq {b.seq} at {b.time_s:.6f} s")
            break
    return problems


def echo_problems(samples: Sequence[proto.SensorFrame], sent: Mapping[int, int]) -> list[str]:
    """The command echo (``command_seq`` a command sent, never going back; ``indicator`` the one it asked for)."""
    last = None
    for s in samples:
        if s.command_seq == NO_COMMAND:
            if last is not None:
                return [f"sample seq {s.seq} reports no command after command seq {last}"]
            if s.indicator != 0:
                return [f"sample seq {s.seq} shows indicator {s.indicator} before any command"]
            continue
        if s.command_seq not in sent:
            return [f"sample seq {s.seq} echoes command seq {s.command_seq}, which was not sent"]
        if last is not None and s.command_seq < last:
            return [f"sample seq {s.seq}: the echo went back from command seq {last} to {s.command_seq}"]
        if s.indicator != sent[s.command_seq]:
            return [f"sample seq {s.seq} shows indicator {s.indicator}; command seq {s.command_seq} asked for "
                    f"{sent[s.command_seq]}"]
        last = s.command_seq
    return [] if last is not None else ["no sample echoes a command"]


@case("configure.accepted", "stream.samples", "echo", "bye", "bye.not_latched")
def orderly_session(ck: Checker) -> None:
    what = "enabling commands (zero gains, indicator -2..2)" if ck.bench else "disabling commands"
    with ck.welcomed() as probe:
        reply = probe.configure(ck.body())
        ck.record("configure.accepted", reply.kind == "READY",
                  f"CONFIGURE: zero-gain banks, torque caps +-{ck.opt.bench_torque_nm:g} N m, the robot's limits",
                  reply.text)
        if reply.kind != "READY":
            return
        run = ck.stream(probe, seconds=0.8)
        closed = probe.wait_closed(ck.opt.timeout_s)
    if run.stop_wall_s is not None:
        for name in ("stream.samples", "echo", "bye", "bye.not_latched"):
            ck.record(name, False, f"0.8 s of {what}", f"the robot stopped: {run.stop_cause}")
        return
    problems = _stream_problems(run.samples, 1.0 / float(ck.welcome["sensor_rate_hz"]))
    ck.record("stream.samples", not problems, "READY, then one command per sample",
              "; ".join(problems) or f"{len(run.samples)} samples from time_s 0, one period apart")
    problems = echo_problems(run.samples, run.sent)
    ck.record("echo", not problems, f"0.8 s of {what}",
              "; ".join(problems) or f"command_seq and indicator echoed in all {len(run.samples)} samples")
    bye = run.replies[-1] if run.replies else Reply("silence")
    ok = bye.kind == "BYE" and isinstance((bye.body or {}).get("samples"), int)
    ck.record("bye", ok and closed, "a disabling COMMAND and BYE",
              bye.text + (", then closed" if closed else ", and the link stayed open"))
    with ck.probe() as again:
        reply = again.hello()
    ck.record("bye.not_latched", reply.kind == "WELCOME", "HELLO after the orderly end", reply.text)


# ---------------------------------------------------------------------------------------------
# The latched stop, refused commands and the watchdogs (each ends in a protective stop)
# ---------------------------------------------------------------------------------------------
def _stopped_verdict(ck: Checker, name: str, sent: str, run: Any, bound_s: float, extra: str = "") -> bool:
    """PASS when the robot stopped within ``bound_s`` + the margin, the drive off after it (``extra``: a failure)."""
    delay = run.stop_delay_s()
    ok = delay is not None and delay <= bound_s + ck.opt.margin_s and not run.drive_on_after_stop and not extra
    if delay is None:
        got = f"no stop within {bound_s + ck.opt.margin_s:g} s: the robot went on"
    else:
        got = (f"stop after {1e3 * delay:.0f} ms (bound {1e3 * bound_s:.0f} + {1e3 * ck.opt.margin_s:.0f} ms; "
               f"{run.stop_cause})" + (", drive still enabled after it" if run.drive_on_after_stop else "")
               + ("" if run.closed else ", link left open"))
    ck.record(name, ok, sent, got + extra)
    return ok


def _stopping(ck: Checker, name: str, sent: str, fault: Callable[[Probe, proto.SensorFrame], None], *,
              bound_s: float = STOP_BOUND_S, body: Mapping[str, Any] | None = None,
              also: Callable[[Any], str] = lambda run: "", **stream: Any) -> Any:
    """A configured session whose sample 10 is answered by ``fault``; the robot must stop within ``bound_s``.

    ``also(run)``: a further failure to report ("" when none).
    """
    ck.unlatched(name, f"the previous check's protective stop (before {name})")
    with ck.welcomed() as probe:
        reply = probe.configure(ck.body() if body is None else body)
        if reply.kind != "READY":
            ck.record(name, False, sent, f"CONFIGURE answered by {reply.text}")
            return None
        run = ck.stream(probe, seconds=bound_s + ck.opt.margin_s + 0.5, fault=fault, **stream)
    _stopped_verdict(ck, name, sent, run, bound_s, also(run))
    return run


@case("stop.controller", "latched", "latched.reset")
def stop_and_latch(ck: Checker) -> None:
    def stop(p: Probe, s: proto.SensorFrame) -> None:
        p.send(proto.JsonMessage(proto.FrameType.STOP, {"cause": "robot-check: controller stop",
                                                        "source": "controller", "time_s": s.time_s}))

    run = _stopping(ck, "stop.controller", "STOP from the controller", stop, answer_after_fault=False)
    if run is None or run.stop_wall_s is None:
        ck.record("latched", None, "nothing", "skipped: the robot did not stop")
        ck.record("latched.reset", None, "nothing", "skipped: the robot did not stop")
        return
    with ck.probe() as probe:
        reply = probe.hello()
    ck.record("latched", reply.kind == "REJECT", "HELLO after the protective stop", reply.text)
    if reply.kind == "WELCOME":
        return
    if ck.opt.reset is None:
        ck.record("latched.reset", None, "nothing", "skipped: no operator reset available (run robot-check on a "
                                                     "terminal to be asked for it, or give --reset-command)")
        raise SkipRest("the robot's protective stop stays latched: no operator reset available")
    try:
        ck.unlatched("latched.reset", "the controller's STOP (check stop.controller)")
    except SkipRest as exc:
        ck.record("latched.reset", False, "the operator's reset, then HELLO", str(exc))
        raise
    ck.record("latched.reset", True, "the operator's reset, then HELLO", "WELCOME")


def _command(ck: Checker, s: proto.SensorFrame, *, enable: bool | None = None, **fields: Any) -> proto.CommandFrame:
    base = valid_command(s, enable=ck.bench if enable is None else enable,
                         angle_range_deg=(ck.limits["angle_min_deg"], ck.limits["angle_max_deg"]))
    return proto.CommandFrame(**{**{f: getattr(base, f) for f in base.__dataclass_fields__ if f != "seq"}, **fields})


def _raw_command(ck: Checker, p: Probe, s: proto.SensorFrame, index: int, value: Any) -> bytes:
    """The checks' command with payload field ``index`` (of :data:`COMMAND_PAYLOAD`'s layout) set to ``value``."""
    values = list(proto.COMMAND_PAYLOAD.unpack(_command(ck, s).payload()))
    values[index] = value
    return p.raw(proto.FrameType.COMMAND, proto.COMMAND_PAYLOAD.pack(*values))


def command_cases(ck: Checker) -> list[tuple[str, str, str | None, Callable[[Probe, proto.SensorFrame], None]]]:
    """Refused commands: (name, what is sent, why it cannot run here or None, the fault)."""
    lim, bench = ck.limits, None if ck.bench else "needs --mode bench (an enabling command)"
    send = lambda **f: (lambda p, s: p.send(_command(ck, s, **f)))          # noqa: E731
    rate = min(lim.get("reference_rate_limit_deg_s", math.inf), lim["speed_limit_deg_s"])
    acc = lim.get("reference_acceleration_limit_deg_s2")
    torque = "torque" in ck.welcome.get("modes", ())
    cap = ck.opt.bench_torque_nm
    return [
        ("command.machine_index", "COMMAND machine_index 2 (2 PIDs configured)", None, send(machine_index=2)),
        ("command.human_index", "COMMAND human_index 2 (2 PDs configured)", None, send(human_index=2)),
        ("command.machine_gains", "enabling COMMAND machine_kp 1 (configured 0)", bench,
         send(enable=True, machine_kp=1.0)),
        ("command.human_gains", "enabling COMMAND human_index 0, human_kp 1 (configured 0)", bench,
         send(enable=True, human_index=0, human_kp=1.0)),
        ("command.reference_time", "enabling COMMAND ref_time_s 1000 s ahead", bench,
         lambda p, s: p.send(_command(ck, s, enable=True, ref_time_s=s.time_s + 1000.0))),
        ("command.reference_velocity", f"enabling COMMAND ref_velocity {2 * rate:g} deg/s (2x the limit)", bench,
         send(enable=True, ref_velocity_rad_s=math.radians(2 * rate))),
        ("command.reference_acceleration", f"enabling COMMAND ref_acceleration {2 * (acc or 0):g} deg/s^2 (2x)",
         bench or (None if acc else "WELCOME limits lack reference_acceleration_limit_deg_s2"),
         send(enable=True, ref_acceleration_rad_s2=math.radians(2 * (acc or 0)))),
        ("command.torque_caps", f"enabling torque-mode COMMAND of {2 * cap:g} N m (caps +-{cap:g})",
         bench or (None if torque else "the robot offers no torque mode"),
         send(enable=True, mode=proto.MODE_TORQUE, torque_nm=2 * cap)),
        ("command.unsent_ack", "COMMAND acknowledging a sample 1000 ahead (not sent)", None,
         lambda p, s: p.send(_command(ck, s, sensor_seq_ack=s.seq + 1000))),
        ("command.bad_crc", "COMMAND with its CRC inverted", None,
         lambda p, s: p.send_bytes(_flip_command_crc(ck, p, s))),
        ("command.replay", "the previous COMMAND's bytes again (an old seq)", None,
         lambda p, s: p.send_bytes(p.last_bytes)),
        ("command.bad_field", "COMMAND enable = 2", None, lambda p, s: p.send_bytes(_raw_command(ck, p, s, 1, 2))),
        ("command.nan", "COMMAND ref_angle_rad NaN", None,
         lambda p, s: p.send_bytes(_raw_command(ck, p, s, 12, math.nan))),
        ("command.wrong_size", f"COMMAND payload of {proto.COMMAND_PAYLOAD.size - 1} bytes", None,
         lambda p, s: p.send_bytes(p.raw(proto.FrameType.COMMAND, _command(ck, s).payload()[:-1]))),
    ]


def _flip_command_crc(ck: Checker, p: Probe, s: proto.SensorFrame) -> bytes:
    data = bytearray(proto.encode(_command(ck, s), p.link.next_seq(), auth=p.auth))
    data[len(data) - proto.TRAILER.size - (proto.TAG_BYTES if p.auth else 0)] ^= 0xFF
    return bytes(data)


_COMMAND_NAMES = ("command.machine_index", "command.human_index", "command.machine_gains", "command.human_gains",
                  "command.reference_time", "command.reference_velocity", "command.reference_acceleration",
                  "command.torque_caps", "command.unsent_ack", "command.bad_crc", "command.replay",
                  "command.bad_field", "command.nan", "command.wrong_size")


@case(*_COMMAND_NAMES)
def refused_commands(ck: Checker) -> None:
    for name, sent, why_not, fault in command_cases(ck):
        if not ck.wanted(name):
            continue
        if why_not is not None:
            ck.record(name, None, "nothing", f"skipped: {why_not}")
            continue
        _stopping(ck, name, sent, fault)


@case("watchdog.silence", "watchdog.heartbeats")
def watchdogs(ck: Checker) -> None:
    lim, margin = ck.limits, ck.opt.margin_s
    if ck.wanted("watchdog.silence"):
        t = lim["link_timeout_s"]
        _stopping(ck, "watchdog.silence", f"no COMMAND after sample 10 (watchdog {t:g} s)", lambda p, s: None,
                  bound_s=t, answer_after_fault=False)
    if not ck.wanted("watchdog.heartbeats"):
        return
    # the acknowledgement lag also stops a silent controller: the watchdog asked for must trip well before it
    t = min(lim["link_timeout_s"], lim["max_ack_lag_s"] - margin - 0.05)
    if t < 0.02:
        ck.record("watchdog.heartbeats", None, "nothing", f"skipped: the robot's max_ack_lag_s "
                  f"{lim['max_ack_lag_s']:g} s would stop a silent controller within the watchdog + the margin "
                  f"{margin:g} s, so heartbeats feeding the watchdog could not be told apart (give a smaller --margin)")
        return
    _stopping(ck, "watchdog.heartbeats", f"HEARTBEATs every 50 ms, no COMMAND after sample 10 (watchdog {t:g} s "
              f"asked for)", lambda p, s: None, bound_s=t, body=ck.body(link_timeout_s=t), answer_after_fault=False,
              heartbeat_period_s=0.05,
              also=lambda run: "" if run.heartbeat_replies else "; no HEARTBEAT request was echoed")


#: Every check after the handshake, in the order they run.
CASES: tuple[Case, ...] = (hello_cases, frame_cases, auth_cases, configure_refusals, orderly_session, stop_and_latch,
                           refused_commands, watchdogs)


def check_names() -> list[str]:
    """Every check's name, in the order they run."""
    return ["handshake", *(n for c in CASES for n in names_of(c))]


def run_checks(options: CheckOptions, out: Callable[[str], None] = lambda line: None, *,
               confirm: Callable[[Mapping[str, Any]], bool] | None = None) -> Checker:
    """Run the checks; the checker holds the results (:attr:`Checker.results`, :attr:`Checker.failed`).

    ``handshake`` runs first and always (when it fails nothing else can run); then
    ``confirm(welcome)`` may stop before any other check (the command line asks for ``--yes`` on a
    robot that is not simulated). Once the robot stays latched, the rest is skipped, each on a line.
    """
    ck = Checker(options, out)
    if not handshake(ck) or (confirm is not None and not confirm(ck.welcome)):
        return ck
    skip_reason = None
    for fn in CASES:
        names = [n for n in names_of(fn) if ck.wanted(n)]
        if not names:
            continue
        if skip_reason is None:
            try:
                fn(ck)
            except SkipRest as exc:
                skip_reason = str(exc)
            except (proto.LinkClosed, InputError) as exc:          # the robot went away, or refuses connections
                for n in names:
                    if not any(r.name == n for r in ck.results):
                        ck.record(n, False, "see docs/robot-check.md", f"the link failed: {exc}")
        done = {r.name for r in ck.results}
        for n in names:
            if n not in done and skip_reason is not None:
                ck.record(n, None, "nothing", f"skipped: {skip_reason}")
    if options.reset is not None:
        try:
            ck.unlatched("the end", "the last check's protective stop")
        except SkipRest:
            pass
    return ck


__all__ = ["CASES", "case", "names_of", "check_names", "handshake", "is_simulated", "welcome_problems",
           "echo_problems", "configure_cases", "command_cases", "run_checks"]
