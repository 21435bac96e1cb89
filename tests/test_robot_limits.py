"""Robot-side hard limits no client can loosen (issue 16, Build 1): robot-sim against a raw protocol client.

Each issue-table row about the robot is one test here, ending in its safe outcome; so are the
read-from-code items about the robot (a 400-digit integer in CONFIGURE, heartbeats feeding the
command watchdog, a new connection clearing a latched stop). The servo-level invariants are
checked on every servo sample by :class:`fuzz_link.ServoWatch`.
"""

import math
import os
import signal
import time

import pytest

from fuzz_link import BANKS, RawClient, ServoWatch, robot_stopped
from robot_helpers import RobotSimProcess
from submodels import PedalParams
from submodels.errors import ConfigError, InputError
from workbench.robot import protocol as proto
from workbench.robot.server import RobotLimits, RobotSimOptions, RobotSimServer

pytestmark = pytest.mark.timeout(60)


def configured(srv, **body):
    client = RawClient(srv.url, srv.key)
    assert client.hello().type == proto.FrameType.WELCOME
    reply = client.configure({**BANKS, **body})
    return client, reply


#: The longest wait for a condition a test waits on [s wall] (the tests wait for the condition, not a time).
PATIENCE_S = 30.0


def stream(client, seconds, answer=lambda c, s: c.command(s), stop_answering_after=None, until=None):
    """Answer every sample with ``answer`` (until ``stop_answering_after`` samples); the items received.

    Reads for ``seconds`` [s wall]; with ``until``, then on until ``until(items)`` holds (at most
    :data:`PATIENCE_S` in all).
    """
    items, answered = [], 0
    t0 = time.monotonic()
    window_end, deadline = t0 + seconds, t0 + max(seconds, PATIENCE_S if until else 0.0)
    try:
        while time.monotonic() < deadline and (time.monotonic() < window_end or (until and not until(items))):
            got = client.link.receive(0.01)
            items += got
            for s in (i for i in got if isinstance(i, proto.SensorFrame)):
                if stop_answering_after is None or answered < stop_answering_after:
                    answer(client, s)
                    answered += 1
    except proto.LinkClosed:
        pass
    return items


def fully_stopped(items) -> bool:
    """The robot's STOP message has arrived, and after it a sample flagged PROTECTIVE_STOP."""
    first = next((k for k, i in enumerate(items) if isinstance(i, proto.JsonMessage)
                  and i.type == proto.FrameType.STOP), None)
    return first is not None and any(isinstance(i, proto.SensorFrame) and i.status & proto.Status.PROTECTIVE_STOP
                                     for i in items[first:])


def any_sample(items) -> bool:
    return any(isinstance(i, proto.SensorFrame) for i in items)


def wait_for_text(path, text) -> bool:
    """Poll the file ``path`` until it holds ``text`` (at most :data:`PATIENCE_S`)."""
    deadline = time.monotonic() + PATIENCE_S
    while time.monotonic() < deadline:
        if path.exists() and text in path.read_text():
            return True
        time.sleep(0.02)
    return False


def stop_cause(items):
    stops = [i for i in items if isinstance(i, proto.JsonMessage) and i.type == proto.FrameType.STOP]
    return stops[0].body["cause"] if stops else None


@pytest.fixture
def watch(monkeypatch):
    return ServoWatch().install(monkeypatch)


# -- issue table, row 1: a client cannot raise the robot's watchdogs ------------------------------
@pytest.mark.parametrize("field, own", [("link_timeout_s", "0.25"), ("max_ack_lag_s", "0.5")])
def test_configure_cannot_raise_the_robot_watchdogs(field, own, robot_server_cls):
    with robot_server_cls(options=RobotSimOptions(speed=1.0, sessions=2)) as srv:
        client, reply = configured(srv, link_timeout_s=1e9, max_ack_lag_s=1e9) if field == "link_timeout_s" \
            else configured(srv, **{field: 1e9})
        client.close()
        assert reply.type == proto.FrameType.REJECT
        assert f"column '{field}'" in reply.body["reason"] and f".. {own}, got 1000000000.0" in reply.body["reason"]
        client, reply = configured(srv, **{field: 0.2})           # tighter: accepted; the server kept serving
        client.close()
        assert reply.type == proto.FrameType.READY


def test_silent_client_is_stopped_by_the_robot_watchdog(robot_server_cls):
    with robot_server_cls(options=RobotSimOptions(speed=1.0)) as srv:
        client, reply = configured(srv)
        assert reply.type == proto.FrameType.READY
        items = stream(client, 0.0, stop_answering_after=20, until=fully_stopped)  # enables the drive, goes silent
        client.close()
        srv.join(3)
    assert "command watchdog" in stop_cause(items)
    samples = [i for i in items if isinstance(i, proto.SensorFrame)]
    assert any(s.status & proto.Status.DRIVE_ENABLED for s in samples)
    last = samples[-1]
    assert last.status & proto.Status.PROTECTIVE_STOP and not last.status & proto.Status.DRIVE_ENABLED
    assert srv.sessions[0].outcome == "protective_stop"


# -- row 2: a reference 1000 s ahead with an acceleration ------------------------------------------
@pytest.mark.parametrize("fields, cause", [({"ref_dt": 1000.0, "ref_acceleration_rad_s2": 1.0}, "ref_time_s"),
                                           ({"ref_acceleration_rad_s2": 1000.0}, "ref_acceleration_rad_s2"),
                                           ({"ref_velocity_rad_s": 10.0}, "ref_velocity_rad_s")])
def test_reference_beyond_its_bounds_is_a_protective_stop(watch, fields, cause, robot_server_cls):
    with robot_server_cls(options=RobotSimOptions(speed=1.0)) as srv:
        client, _ = configured(srv)
        n = [0]

        def answer(c, s):
            n[0] += 1
            c.command(s, **(dict(fields) if n[0] == 10 else {}))

        items = stream(client, 0.0, answer, until=fully_stopped)
        client.close()
        srv.join(3)
    assert cause in stop_cause(items) and "refused command" in stop_cause(items)
    watch.check()
    assert watch.max_speed_deg_s < 150.0
    angles = [math.degrees(i.angle_rad) for i in items if isinstance(i, proto.SensorFrame)]
    assert max(map(abs, angles)) < 5.0                     # no sweep to the stops


def test_reference_jump_is_rate_limited(watch, robot_server_cls):
    """A reference stepped to the far stop inside its time window is followed at the rate limit, never faster."""
    with robot_server_cls(options=RobotSimOptions(speed=1.0)) as srv:
        client, _ = configured(srv, velocity_limit_deg_s=60.0)
        items = stream(client, 0.6, lambda c, s: c.command(s, ref_angle_rad=math.radians(35.0), ref_velocity_rad_s=0.0))
        client.close()
        srv.join(3)
    watch.speed_limit_rad_s = math.radians(60.0)
    watch.check()
    assert watch.max_speed_deg_s <= 60.0 + 2 * 43.7 * 1e-3 / 0.05 * 180 / math.pi
    cause = stop_cause(items)
    assert cause is None or "speed limit" in cause                 # a valid command: never refused


# -- row 3: torque mode against the patient's range ------------------------------------------------
def test_torque_mode_cannot_leave_the_patient_range_or_exceed_the_speed_limit(watch, robot_server_cls):
    with robot_server_cls(options=RobotSimOptions(speed=1.0)) as srv:
        client, reply = configured(srv, angle_min_deg=-10.0, angle_max_deg=10.0)
        assert reply.type == proto.FrameType.READY
        items = stream(client, 1.5, lambda c, s: c.command(s, torque=15.0), until=fully_stopped)
        client.close()
        srv.join(3)
    cause = stop_cause(items)
    assert cause and ("speed limit" in cause or "range of motion" in cause)
    watch.check()
    assert watch.max_angle_deg <= 10.0 + 0.5 and watch.max_speed_deg_s <= 150.0 + 100.0
    angles = [math.degrees(i.angle_rad) for i in items if isinstance(i, proto.SensorFrame)]
    assert max(angles) < 10.0                               # the coast after the stop stays inside too


# -- row 4 and the 400-digit integer: rejected, and the server keeps serving ------------------------
@pytest.mark.parametrize("body, field", [
    ({"machine_pid": [[12, 1e-308, 12], [6, 0.6, 6]]}, "machine_pid[0].ki"),
    ({"link_timeout_s": 10 ** 400}, "link_timeout_s"),
    ({"angle_min_deg": -(10 ** 400)}, "angle_min_deg"),
    ({"torque_max_nm": 10 ** 400}, "torque_max_nm"),
    ({"human_pd": [[10 ** 400, 0.1]]}, "human_pd[0]"),
    ({"machine_pid": [[1e9, 0, 0]]}, "machine_pid[0]"),
])
def test_hostile_configure_values_are_rejected_and_the_server_keeps_serving(body, field, robot_server_cls):
    with robot_server_cls(options=RobotSimOptions(speed=1.0, sessions=2)) as srv:
        client, reply = configured(srv, **body)
        client.close()
        assert reply.type == proto.FrameType.REJECT and field in reply.body["reason"]
        client, reply = configured(srv)
        assert reply.type == proto.FrameType.READY
        assert any_sample(stream(client, 0.0, until=any_sample))
        client.close()
        srv.join(3)
    assert [s.outcome for s in srv.sessions] == ["rejected", "link_lost"]


def test_configure_at_exactly_the_mechanical_stops_is_accepted(robot_server_cls):
    """Found by the 10-minute fuzz run: -30 deg came back from radians as -29.999999999999996 deg,
    so a client asking for exactly the stop was refused."""
    assert RobotLimits.for_plant(PedalParams()).angle_min_deg == -30.0
    with robot_server_cls(options=RobotSimOptions(speed=1.0, sessions=1)) as srv:
        client, reply = configured(srv, angle_min_deg=-30.0, angle_max_deg=40.0)
        assert reply.type == proto.FrameType.READY, reply.body
        client.close()
        srv.join(3)


# -- heartbeats are no commands -------------------------------------------------------------------
def test_heartbeats_do_not_feed_the_command_watchdog(robot_server_cls):
    own = RobotLimits.for_plant(PedalParams(), max_ack_lag_s=5.0)   # the robot's own setting: only the watchdog is left
    with robot_server_cls(limits=own, options=RobotSimOptions(speed=1.0)) as srv:
        client, _ = configured(srv, max_ack_lag_s=5.0)
        t0 = time.monotonic()
        items = []
        try:
            while time.monotonic() - t0 < PATIENCE_S and not robot_stopped(items):
                client.link.send(proto.Heartbeat(time.monotonic()))
                items += client.link.receive(0.05)
        except proto.LinkClosed:
            pass
        client.close()
        srv.join(3)
    assert "command watchdog" in stop_cause(items)      # heartbeats went on all along: they did not feed it


# -- a latched stop needs the operator ------------------------------------------------------------
def test_protective_stop_stays_latched_until_operator_reset(robot_server_cls):
    with robot_server_cls(options=RobotSimOptions(speed=1.0, sessions=None)) as srv:
        client, _ = configured(srv)
        items = stream(client, 0.0, lambda c, s: c.command(s, machine_kp=99.0), until=fully_stopped)  # refused
        client.close()
        assert "differ from configured" in stop_cause(items)
        deadline = time.monotonic() + PATIENCE_S
        while srv.latched_stop is None and time.monotonic() < deadline:
            time.sleep(0.01)
        client = RawClient(srv.url)
        reply = client.hello()
        client.close()
        assert reply.type == proto.FrameType.REJECT and "protective stop latched" in reply.body["reason"]
        assert "differ from configured" in srv.operator_reset()
        client, reply = configured(srv)
        client.close()
        assert reply.type == proto.FrameType.READY


def test_operator_reset_of_robot_sim_is_sigusr1(tmp_path):
    with RobotSimProcess("--speed", "2", "--sessions", "3", stderr_path=tmp_path / "sim.err") as sim:
        srv = type("S", (), {"url": sim.url, "key": None})
        client, _ = configured(srv)
        stream(client, 0.0, lambda c, s: c.command(s, machine_index=7), until=fully_stopped)
        client.close()
        assert wait_for_text(tmp_path / "sim.err", "protective stop latched until an operator reset")
        client = RawClient(sim.url)
        assert "protective stop latched" in client.hello().body["reason"]
        client.close()
        os.kill(sim.proc.pid, signal.SIGUSR1)                      # the operator's reset button
        assert wait_for_text(tmp_path / "sim.err", "operator reset of the protective stop")
        client, reply = configured(srv)
        client.link.send(proto.JsonMessage(proto.FrameType.BYE, {"samples": 0}))
        client.close()
        assert reply.type == proto.FrameType.READY
    assert "operator reset of the protective stop" in (tmp_path / "sim.err").read_text()


# -- the robot's own limits file ------------------------------------------------------------------
def test_robot_limits_file_sets_hard_limits_that_configure_may_only_tighten(tmp_path, robot_server_cls):
    path = tmp_path / "robot.toml"
    path.write_text('schema = "dammrl.robot_limits/1"\nangle_min_deg = -12.0\nangle_max_deg = 15\n'
                    'speed_limit_deg_s = 80.0\nlink_timeout_s = 0.2\n')
    lim = RobotLimits.load(path, PedalParams())
    assert (lim.angle_min_deg, lim.angle_max_deg, lim.speed_limit_deg_s, lim.link_timeout_s) == (-12, 15, 80, 0.2)
    assert lim.torque_max_nm == 43.7 and lim.max_ack_lag_s == 0.5          # the rest: built-in, from the pedal
    with robot_server_cls(options=RobotSimOptions(speed=1.0, sessions=3), limits=lim) as srv:
        for body, ok in (({"angle_max_deg": 20.0}, False), ({"velocity_limit_deg_s": 120.0}, False),
                         ({"angle_max_deg": 10.0, "velocity_limit_deg_s": 60.0, "link_timeout_s": 0.1}, True)):
            client, reply = configured(srv, **body)
            client.close()
            assert (reply.type == proto.FrameType.READY) == ok, reply.body


@pytest.mark.parametrize("text, column", [("angle_max_deg = 45.0", "angle_max_deg"),
                                          ("torque_max_nm = 50", "torque_max_nm"),
                                          ("speed = 10", "speed"),
                                          (f"link_timeout_s = {10 ** 30}", "link_timeout_s"),
                                          ("link_timeout_s = nan", "link_timeout_s"),
                                          ("angle_min_deg = 5.0", "angle_min_deg")])
def test_bad_robot_limits_files_name_the_field(tmp_path, text, column):
    path = tmp_path / "robot.toml"
    path.write_text(text + "\n")
    with pytest.raises(InputError) as err:
        RobotLimits.load(path, PedalParams())
    assert err.value.column == column and str(path) in str(err.value)


def test_robot_limits_file_errors_are_clean():
    with pytest.raises(InputError, match="robot limits file not found"):
        RobotLimits.load("/nonexistent/robot.toml", PedalParams())
    with pytest.raises(ConfigError, match="must be a number"):
        RobotLimits.for_plant(PedalParams(), max_gain="big")


def test_configure_sets_the_servos_dp_max_and_tracking_constant():
    srv = RobotSimServer()
    cfg, _ = srv._parse_configure(proto.Configure.from_dict({**BANKS, "dp_max_n": 25.0,
                                                             "tracking_time_constant_s": 0.02}))
    assert (cfg.dp_max_n, cfg.tracking_time_constant_s) == (25.0, 0.02)
