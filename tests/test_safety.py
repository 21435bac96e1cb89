"""The safety layer: per-patient limits, every check's trip, command authorisation."""

import dataclasses
import json
import math
import socket

import pytest

from submodels import PedalParams, load_setting
from submodels.errors import ConfigError, InputError
from workbench.robot import protocol as proto
from workbench.robot.safety import CommandProposal, SafeCommandChannel, SafetyLayer, SafetyLimits

S = load_setting(3)
OK_STATUS = int(proto.Status.DRIVE_ENABLED | proto.Status.DEADMAN_PRESSED)


class Clock:
    """A hand-advanced monotonic clock, so timing checks are exact."""

    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def layer(limits=None, clock=None):
    return SafetyLayer(limits or SafetyLimits(), sensor_period_s=0.01, machine_gains=S.machine_pid,
                       human_gains=S.human_pd, clock=clock or Clock())


def sample(k, *, angle_deg=0.0, front=21.0, back=19.0, torque=1.0, status=OK_STATUS, time_s=None, **kw):
    t = k * 0.01 if time_s is None else time_s
    return proto.SensorFrame(k, t, math.radians(angle_deg), front + 1e-3 * k, back - 1e-3 * k, torque, torque, 0.0,
                             status, kw.get("indicator", 0), 0)


def run_ok(sl, n=5):
    for k in range(n):
        assert sl.check_sample(sample(k)) is None
    return n


# -- limits -----------------------------------------------------------------------------------
def test_default_limits_fit_the_default_pedal():
    lim = SafetyLimits()
    lim.check_against(PedalParams())
    assert lim.angle_min_rad == pytest.approx(math.radians(-25)) and lim.velocity_limit_rad_s == pytest.approx(
        math.radians(120))


@pytest.mark.parametrize("field, value, match", [
    ("angle_max_deg", 45.0, "not inside the mechanical stop at 40"),
    ("angle_min_deg", -30.0, "not inside the mechanical stop at -30"),
    ("torque_max_nm", 50.0, "exceeds the motor limit 43.7"),
])
def test_limits_outside_the_pedal_are_refused(field, value, match):
    lim = dataclasses.replace(SafetyLimits(), **{field: value})
    with pytest.raises(ConfigError, match=match) as err:
        lim.check_against(PedalParams(), where="patient.json")
    assert err.value.column == field and "patient.json" in str(err.value)


@pytest.mark.parametrize("field, value, match", [("link_timeout_s", 0.0, "must be > 0"),
                                                 ("frozen_samples", 2.5, "integer >= 1"),
                                                 ("torque_min_nm", 3.0, "straddle 0"),
                                                 ("velocity_limit_deg_s", math.nan, "finite")])
def test_bad_limits_name_the_field(field, value, match):
    with pytest.raises(ConfigError, match=match) as err:
        SafetyLimits(**{field: value})
    assert err.value.column == field or field in str(err.value) or err.value.column == "torque_min_nm"


def test_limits_file_round_trip_and_errors(tmp_path):
    p = tmp_path / "patient.json"
    p.write_text(json.dumps({"schema": "dammrl.safety/1", "angle_max_deg": 20.0, "torque_max_nm": 15.0}))
    lim = SafetyLimits.load(p)
    assert lim.angle_max_deg == 20.0 and lim.torque_max_nm == 15.0 and lim.angle_min_deg == -25.0
    p.write_text(json.dumps({"angle_max": 20.0}))
    with pytest.raises(InputError, match="unknown safety limit") as err:
        SafetyLimits.load(p)
    assert err.value.column == "angle_max" and str(p) in str(err.value)
    p.write_text(json.dumps({"link_timeout_s": -1}))
    with pytest.raises(InputError, match="must be > 0"):
        SafetyLimits.load(p)


# -- sample checks ----------------------------------------------------------------------------
def test_clean_samples_pass():
    sl = layer()
    run_ok(sl, 50)
    assert sl.tripped is None and sl.samples_checked == 50


@pytest.mark.parametrize("kwargs, velocity, check, match", [
    (dict(angle_deg=36.0), 0.0, "range_of_motion", "36.00 deg outside the patient's range -25 .. 35 deg"),
    (dict(angle_deg=-25.5), 0.0, "range_of_motion", "-25.50 deg outside"),
    (dict(), math.radians(130.0), "velocity", "130.0 deg/s beyond the limit 120"),
    (dict(torque=31.0), 0.0, "torque", "31.00 N m outside the patient's limits -20 .. 30 N m"),
    (dict(torque=2.0, status=int(proto.Status.DEADMAN_PRESSED)), 0.0, "torque", "disabled but applying 2.00"),
    (dict(status=int(proto.Status.DRIVE_ENABLED)), 0.0, "deadman", "dead-man) switch released"),
    (dict(status=OK_STATUS | int(proto.Status.PROTECTIVE_STOP)), 0.0, "robot_stop", "robot reports a protective"),
    (dict(status=OK_STATUS | int(proto.Status.SENSOR_FAULT)), 0.0, "robot_stop", "sensor fault"),
    (dict(front=math.nan), 0.0, "non_finite", "front_pressure_n = nan in sample seq 5"),
    (dict(torque=math.inf), 0.0, "non_finite", "motor_torque_nm = inf"),
    (dict(), math.nan, "non_finite", "estimated velocity is nan"),
    (dict(time_s=0.04), 0.0, "stale", "did not advance past 0.0400 s"),
    (dict(time_s=0.03), 0.0, "stale", "did not advance"),
    (dict(time_s=0.15), 0.0, "stale", "sensor time jumped 0.110 s"),
    # found by the 10-minute fuzz run: the previous time plus a rounding residue is no new sample
    (dict(time_s=0.04 + 1e-15), 0.0, "stale", "did not advance"),
])
def test_each_check_trips_with_its_cause(kwargs, velocity, check, match):
    sl = layer()
    run_ok(sl, 5)
    trip = sl.check_sample(sample(5, **kwargs), velocity)
    assert trip is not None and trip.check == check and match in trip.cause
    assert sl.tripped is trip and trip.sample_seq == 5


def test_a_small_gap_is_tolerated():
    sl = layer()
    run_ok(sl, 5)
    assert sl.check_sample(sample(9)) is None          # 5 periods: allowed (max_sample_gap = 5)


def test_frozen_pressure_sensor_trips_after_the_stated_count():
    sl = layer(SafetyLimits(frozen_samples=10))
    run_ok(sl, 3)
    frozen = [proto.SensorFrame(k, k * 0.01, 0.0, 21.0, 19.0 - k * 1e-3, 0.0, 0.0, 0.0, OK_STATUS, 0, 0)
              for k in range(3, 20)]
    trips = [sl.check_sample(f) for f in frozen]
    first = next(i for i, t in enumerate(trips) if t is not None)
    assert first == 9                                   # the 10th identical reading trips
    assert trips[first].check == "frozen" and "front_pressure_n read exactly 21 N for 10 samples" in trips[first].cause


def test_resting_encoder_is_not_frozen():
    sl = layer(SafetyLimits(frozen_samples=5))
    for k in range(50):                                  # same angle, live pressure noise
        assert sl.check_sample(sample(k, angle_deg=3.0)) is None


def test_first_trip_is_latched_and_later_ones_recorded():
    sl = layer()
    run_ok(sl, 3)
    first = sl.check_sample(sample(3, angle_deg=50.0))
    sl.check_sample(sample(4, torque=40.0))
    assert sl.tripped is first and first.check == "range_of_motion"
    assert [t.check for t in sl.later_trips] == ["torque"]


def test_link_watchdog_trips_only_after_the_timeout():
    clock = Clock()
    sl = layer(SafetyLimits(link_timeout_s=0.2), clock)
    assert sl.check_link() is None                      # before the first sample: not armed
    run_ok(sl, 1)
    clock.t += 0.199
    assert sl.check_link() is None
    assert sl.deadline_s() == pytest.approx(100.2)
    clock.t += 0.002
    trip = sl.check_link()
    assert trip.check == "link_watchdog" and "no sensor sample for 0.201 s (limit 0.2 s)" in trip.cause


def test_rejected_frames_trip_at_the_count_within_the_window():
    clock = Clock()
    sl = layer(SafetyLimits(max_rejected_frames=3, rejected_window_s=1.0), clock)
    bad = proto.Rejected("malformed", "frame seq 7: CRC mismatch", False, 7)
    assert sl.note_rejected(bad) is None
    clock.t += 0.6
    assert sl.note_rejected(bad) is None
    clock.t += 0.6                                       # the first one left the window
    assert sl.note_rejected(bad) is None
    clock.t += 0.1
    trip = sl.note_rejected(bad)
    assert trip.check == "rejected_frames" and "3 frames rejected within 1 s, last: frame seq 7: CRC" in trip.cause


def test_fatal_rejection_trips_at_once():
    sl = layer()
    trip = sl.note_rejected(proto.Rejected("desync", "bad magic b'XX'", True))
    assert trip.check == "desync" and "bad magic" in trip.cause


def test_backlog_trips_beyond_the_limit():
    sl = layer(SafetyLimits(max_backlog_s=0.25))
    assert sl.check_backlog(25) is None
    trip = sl.check_backlog(26)
    assert trip.check == "backlog" and "26 sensor samples (0.26 s of robot time) wait unread" in trip.cause


# -- commands ---------------------------------------------------------------------------------
def test_authorised_command_takes_gains_from_the_configured_bank():
    sl = layer()
    run_ok(sl, 2)
    cmd = sl.authorise(CommandProposal(1, indicator=-2, machine_index=1, human_index=0, ref_time_s=0.01,
                                       ref_angle_rad=0.1, ref_velocity_rad_s=0.2))
    g, h = S.machine_pid[1], S.human_pd[0]
    assert cmd.enable and cmd.mode == proto.MODE_SELECTION and cmd.indicator == -2
    assert (cmd.machine_kp, cmd.machine_ki, cmd.machine_kd) == (g.kp, g.ki, g.kd)
    assert (cmd.human_kp, cmd.human_kd) == (h.kp, h.kd)
    rest = sl.authorise(CommandProposal(1, human_index=-1))
    assert (rest.human_kp, rest.human_kd) == (0.0, 0.0)
    assert not any(f.name.endswith(("_kp", "_ki", "_kd")) for f in dataclasses.fields(CommandProposal))


def test_reference_and_torque_are_clamped_into_the_limits():
    sl = layer()
    run_ok(sl, 2)
    cmd = sl.authorise(CommandProposal(1, ref_angle_rad=math.radians(60), ref_velocity_rad_s=-10.0))
    assert cmd.ref_angle_rad == pytest.approx(math.radians(35)) and cmd.ref_velocity_rad_s == pytest.approx(
        -math.radians(120))
    cmd = sl.authorise(CommandProposal(1, torque_nm=-80.0))
    assert cmd.mode == proto.MODE_TORQUE and cmd.torque_nm == -20.0
    assert sl.commands_clamped == 2 and sl.tripped is None


@pytest.mark.parametrize("proposal, match", [
    (CommandProposal(1, machine_index=2), "machine PID index 2 outside 0..1"),
    (CommandProposal(1, human_index=2), "human PD index 2 outside -1..1"),
    (CommandProposal(1, indicator=3), "indicator 3 outside -2..2"),
    (CommandProposal(1, ref_angle_rad=math.nan), "ref_angle_rad is not finite"),
    (CommandProposal(1, torque_nm=math.inf), "torque is not finite"),
])
def test_bad_proposals_trip_and_disable_the_drive(proposal, match):
    sl = layer()
    run_ok(sl, 2)
    cmd = sl.authorise(proposal)
    assert not cmd.enable and cmd.torque_nm == 0.0 and cmd.indicator == 0
    assert sl.tripped.check == "command" and match in sl.tripped.cause


def test_after_a_trip_every_command_disables_the_drive():
    sl = layer()
    run_ok(sl, 2)
    sl.check_sample(sample(2, angle_deg=50.0))
    for p in (CommandProposal(2, indicator=2, machine_index=0, human_index=0), CommandProposal(2, torque_nm=10.0)):
        cmd = sl.authorise(p)
        assert not cmd.enable and cmd.torque_nm == 0.0 and cmd.human_kp == 0.0 and cmd.indicator == 0


def test_no_enable_before_the_deadman_is_seen_held():
    sl = layer()
    assert not sl.authorise(CommandProposal(0)).enable       # no sample yet: the switch state is unknown
    run_ok(sl, 1)
    assert sl.authorise(CommandProposal(0)).enable


def test_channel_sends_only_authorised_commands_over_loopback():
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    a = proto.Link(socket.create_connection(srv.getsockname(), timeout=2))
    b = proto.Link(srv.accept()[0])
    srv.close()
    try:
        sl = layer()
        run_ok(sl, 2)
        ch = SafeCommandChannel(a, sl)
        ch.send(CommandProposal(1, indicator=1, machine_index=0, human_index=1, ref_angle_rad=1.0))
        sl.check_sample(sample(2, angle_deg=-40.0))
        ch.send(CommandProposal(2, indicator=2, machine_index=1, human_index=0))
        assert ch.stop(sl.tripped.cause, 2, 0.02)
        items = []
        while len(items) < 4:
            items += b.receive(1.0)
        first, second, disable, stop = items
        assert first.enable and first.ref_angle_rad == pytest.approx(math.radians(35)) and first.human_kp == S.human_pd[1].kp
        assert not second.enable and not disable.enable
        assert stop.type == proto.FrameType.STOP and "outside the patient's range" in stop.body["cause"]
        assert stop.body["source"] == "controller"
    finally:
        a.close()
        b.close()


# -- every forwarded field bounded; the robot's echo checked (issue 16) ------------------------------
def test_authorise_clamps_the_reference_acceleration():
    sl = layer()
    run_ok(sl, 2)
    cmd = sl.authorise(CommandProposal(1, ref_time_s=0.01, ref_acceleration_rad_s2=1e6))
    assert cmd.enable and cmd.ref_acceleration_rad_s2 == pytest.approx(math.radians(300))
    cmd = sl.authorise(CommandProposal(1, ref_time_s=0.01, ref_acceleration_rad_s2=-1e6))
    assert cmd.ref_acceleration_rad_s2 == pytest.approx(-math.radians(300)) and sl.commands_clamped == 2


@pytest.mark.parametrize("proposal, match", [
    (CommandProposal(1, ref_time_s=1000.01), "ref_time_s 1000.01 outside the window"),
    (CommandProposal(1, ref_time_s=-5.0), "ref_time_s -5.0 outside the window"),
    (CommandProposal(7), "acknowledges sample seq 7, the newest checked is 1"),
    (CommandProposal(1, ref_acceleration_rad_s2=math.inf), "ref_acceleration_rad_s2 is not finite"),
])
def test_authorise_trips_on_fields_it_cannot_bound(proposal, match):
    sl = layer()
    run_ok(sl, 2)
    cmd = sl.authorise(proposal)
    assert not cmd.enable and sl.tripped.check == "command" and match in sl.tripped.cause
    assert math.isfinite(cmd.ref_time_s) and abs(cmd.ref_time_s - 0.01) < 1.0


def echo_sample(k, command_seq, indicator):
    return proto.SensorFrame(k, k * 0.01, 0.0, 21.0, 19.0, 1.0, 1.0, 0.0, OK_STATUS, indicator, command_seq)


def test_a_faithful_echo_passes():
    sl = layer()
    sent = {10: 1, 12: 0, 14: -2}
    assert sl.check_echo(echo_sample(0, 0xFFFFFFFF, 0), sent) is None          # nothing applied yet
    for k, (seq, ind) in enumerate(((10, 1), (10, 1), (12, 0), (14, -2)), start=1):
        assert sl.check_echo(echo_sample(k, seq, ind), sent) is None
    assert sl.tripped is None


@pytest.mark.parametrize("frames, match", [
    ([echo_sample(1, 11, 0)], "applying command seq 11, which this controller did not send"),
    ([echo_sample(1, 10, 2)], "displays indicator 2, command seq 10 asked for 1"),
    ([echo_sample(1, 12, 0), echo_sample(2, 10, 1)], "went back from seq 12 to 10"),
    ([echo_sample(1, 10, 1), echo_sample(2, 0xFFFFFFFF, 0)], "no command applied after command seq 10"),
    ([echo_sample(1, 0xFFFFFFFF, -1)], "displays indicator -1 before any command"),
])
def test_a_wrong_echo_trips(frames, match):
    sl = layer()
    sent = {10: 1, 12: 0}
    trips = [sl.check_echo(f, sent) for f in frames]
    assert trips[-1] is not None and trips[-1].check == "echo" and match in trips[-1].cause


def test_channel_remembers_what_each_command_asked_the_robot_to_show():
    class Sink:
        seq = 0

        def send(self, frame):
            self.seq += 1
            return self.seq

    sl = layer()
    run_ok(sl, 2)
    ch = SafeCommandChannel(Sink(), sl)
    ch.send(CommandProposal(1, indicator=2, ref_time_s=0.01))
    sl.check_sample(sample(2, status=int(proto.Status.DRIVE_ENABLED)))       # dead-man released: disabling
    ch.send(CommandProposal(2, indicator=-1, ref_time_s=0.02))
    assert ch.sent == {1: 2, 2: 0}
    for i in range(300):
        ch.send(CommandProposal(2, ref_time_s=0.02))
    assert len(ch.sent) == 256 and min(ch.sent) == 47
