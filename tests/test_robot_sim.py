"""The simulated robot's physics: scalar servo equals the designed banks and the training simulator."""

import math

import numpy as np
import pytest

from rl.simulator import BatchedRehabSim, EnvConfig
from submodels import ControllerBank, PIDGains, SensorNoise, SubjectModel, load_setting
from submodels.biofeedback import FOPDT
from submodels.errors import ConfigError
from workbench.robot.server import Fault
from workbench.robot.sim import RobotPhysics, ScalarPidBank, ServoCommand, ServoConfig

QUIET = SensorNoise(encoder_noise_rad=0.0, pressure_noise_n=0.0, pressure_drift_n_per_s=0.0, human_noise_n=0.0)


@pytest.mark.parametrize("tracking_s", [0.1, 0.02])
def test_scalar_bank_equals_controller_bank_with_switching_and_saturation(tracking_s):
    gains = [PIDGains(24, 2.4, 24), PIDGains(12, 1.2, 12), PIDGains(5, 0.0, 0.1)]
    ref = ControllerBank(gains, 1e-3, output_limit=3.0, tracking_time_constant_s=tracking_s)
    mine = ScalarPidBank(gains, 1e-3, output_limit=3.0, tracking_time_constant_s=tracking_s)
    rng = np.random.default_rng(7)
    errors = 0.3 * rng.standard_normal(3000)
    index = np.repeat(rng.integers(0, 3, size=3000 // 37 + 1), 37)[:3000]
    out_ref, out_mine = [], []
    for e, i in zip(errors, index):
        ref.select(int(i))
        mine.select(int(i))
        out_ref.append(ref.step(np.array([e]))[0])
        out_mine.append(mine.step(float(e)))
    out_ref, out_mine = np.array(out_ref), np.array(out_mine)
    assert np.any(np.abs(out_ref) == 3.0), "the test must exercise saturation"
    np.testing.assert_allclose(out_mine, out_ref, rtol=0, atol=1e-12)


@pytest.mark.parametrize("setting", [3, 6])
def test_servo_loop_reproduces_training_simulator(setting):
    """Noise off, same decisions: the robot's pedal follows BatchedRehabSim's trajectory."""
    subject = SubjectModel(noise=QUIET)
    env = EnvConfig(human_min_hold_s=0.0)   # the robot shows what it is told; the hold is the runtime's decision layer
    s = load_setting(setting)
    sim = BatchedRehabSim(s, n_envs=1, seed=0, config=env, subjects=subject)
    sim.reset()
    cfg = ServoConfig(s.machine_pid, s.human_pd, env.derivative_time_constant_s, env.bumpless_time_constant_s,
                      env.human_torque_limit_nm, -subject.plant.torque_limit_nm, subject.plant.torque_limit_nm,
                      env.pressure_baseline_n)
    robot = RobotPhysics(subject, cfg, seed=0)
    rng = np.random.default_rng(setting)
    amp, w = math.radians(env.amplitude_deg), 2 * math.pi * env.frequency_hz
    moved = 0.0
    for decision in range(40):
        a_h = int(rng.integers(0, 5))
        a_m = int(rng.integers(0, len(s.machine_pid)))
        sim.step(np.array([a_h]), np.array([a_m]))
        for _ in range(env.agent_decimation):
            t = robot.time_s
            robot.step(ServoCommand(True, 0, a_h - 2, a_m, env.indicator_pd_index[a_h], t, amp * math.sin(w * t), 0.0))
        truth = sim.state_summary()
        assert robot.theta == pytest.approx(float(truth["angle_rad"][0]), abs=1e-9), f"decision {decision}"
        assert robot.omega == pytest.approx(float(truth["velocity_rad_s"][0]), abs=1e-7)
        assert robot.dp_true == pytest.approx(float(truth["pressure_difference_n"][0]), abs=1e-9)
        moved = max(moved, abs(robot.theta))
    assert moved > math.radians(5), "the comparison must cover real motion"


def _human_pd_run(subject: SubjectModel, cfg: ServoConfig, n: int = 3000) -> np.ndarray:
    """Pedal angle [rad] over ``n`` servo samples, the human PD (bank entry 0) on, the effort cue on and off
    every 0.5 s (so its output saturates and comes out of saturation again)."""
    robot = RobotPhysics(subject, cfg, seed=0)
    out = []
    for k in range(n):
        robot.step(ServoCommand(True, 0, 2 if (k // 500) % 2 == 0 else 0, 0, 0, robot.time_s, 0.0, 0.0))
        out.append(robot.theta)
    return np.array(out)


def test_servo_uses_the_configured_dp_max_and_tracking_constant():
    """CONFIGURE's dp_max_n replaces the subject's, its tracking constant the built-in 0.1 s."""
    s = load_setting(4)
    pd = (PIDGains(1.0, 3.0, 0.0),)                # an integral term, saturated at 0.5 N m: the anti-windup acts
    base = dict(machine_pid=s.machine_pid, human_pd=pd, human_torque_limit_nm=0.5)
    configured = _human_pd_run(SubjectModel(noise=QUIET), ServoConfig(**base, dp_max_n=25.0))
    as_subject = _human_pd_run(SubjectModel(noise=QUIET, max_pressure_difference_n=25.0), ServoConfig(**base))
    default = _human_pd_run(SubjectModel(noise=QUIET), ServoConfig(**base))
    np.testing.assert_array_equal(configured, as_subject)
    assert np.max(np.abs(configured - default)) > 1e-3      # 9e-3 rad here
    tracked = _human_pd_run(SubjectModel(noise=QUIET), ServoConfig(**base, tracking_time_constant_s=0.01))
    assert np.max(np.abs(tracked - default)) > 1e-3         # 6e-3 rad here


def test_subject_answers_the_displayed_indicator_after_its_reaction_delay():
    bio = FOPDT(gain_n=20.0, time_constant_s=0.09, delay_s=0.19)
    subject = SubjectModel(biofeedback=bio, noise=QUIET)
    s = load_setting(4)
    robot = RobotPhysics(subject, ServoConfig(s.machine_pid, s.human_pd), seed=0)
    cmd = ServoCommand(enable=True, mode=1, indicator=2, torque_nm=0.0)   # drive holds zero torque
    dp = []
    for _ in range(1200):
        robot.step(cmd)
        dp.append(robot.dp_true)
    dp = np.array(dp)
    delay = bio.delay_samples(1e-3)
    assert np.all(dp[:delay] == 0.0)                       # nothing before the reaction delay
    assert dp[delay + 1] > 0.0
    assert dp[-1] == pytest.approx(2 * 20.0 * (1 - math.exp(-(1200 - delay - 1) * 1e-3 / 0.09)), rel=1e-3)
    assert robot.front_n - robot.back_n == pytest.approx(dp[-1])        # noise-free load cells
    assert robot.theta > 0.0                               # pressing the toes plantarflexes the free pedal


def test_disabled_drive_applies_no_torque():
    s = load_setting(1)
    robot = RobotPhysics(SubjectModel(), ServoConfig(s.machine_pid, s.human_pd), seed=1)
    outs = [robot.step(ServoCommand(enable=False, indicator=2, ref_angle_rad=0.3)) for _ in range(200)]
    assert all(o == (0.0, 0.0, 0.0) for o in outs)


def test_patient_torque_caps_bound_the_motor():
    s = load_setting(1)
    cfg = ServoConfig(s.machine_pid, s.human_pd, torque_min_nm=-5.0, torque_max_nm=7.0)
    robot = RobotPhysics(SubjectModel(noise=QUIET), cfg, seed=0)
    motors = [robot.step(ServoCommand(True, 0, 0, 0, -1, 0.0, math.radians(30) * (1 if k < 300 else -1), 0.0))[0]
              for k in range(600)]
    assert max(motors) == 7.0 and min(motors) == -5.0
    assert robot.sat_flag


@pytest.mark.parametrize("spec, kind, at, arg", [("stall@2.5:1.5", "stall", 2.5, "1.5"), ("nan@3", "nan", 3.0, None),
                                                 ("nan@1:front_pressure_n", "nan", 1.0, "front_pressure_n")])
def test_fault_parse(spec, kind, at, arg):
    f = Fault.parse(spec)
    assert (f.kind, f.at_s, f.arg) == (kind, at, arg)


@pytest.mark.parametrize("spec, match", [("explode@1", "unknown fault"), ("stall", "KIND@TIME"),
                                         ("stall@x", "not a number"), ("nan@1:bogus", "field must be one of"),
                                         ("stall@1:-2", "must be > 0"), ("malformed@-1", ">= 0")])
def test_fault_parse_errors(spec, match):
    with pytest.raises(ConfigError, match=match):
        Fault.parse(spec)


# -- NaN-safe servo, reference bounds (issue 16) ------------------------------------------------------
def test_nan_reference_is_a_fault_not_a_motion():
    s = load_setting(1)
    robot = RobotPhysics(SubjectModel(noise=QUIET), ServoConfig(s.machine_pid, s.human_pd), seed=0)
    for _ in range(5):
        motor, _, _ = robot.step(ServoCommand(True, 0, 0, 0, -1, 0.0, math.nan, 0.0))
        assert math.isfinite(motor) and math.isfinite(robot.theta)
    assert robot.fault == "non-finite reference"


def test_nan_torque_is_a_fault_and_zero_torque():
    s = load_setting(1)
    robot = RobotPhysics(SubjectModel(noise=QUIET), ServoConfig(s.machine_pid, s.human_pd), seed=0)
    out = robot.step(ServoCommand(True, 1, torque_nm=math.nan))
    assert out == (0.0, 0.0, 0.0) and robot.fault.startswith("non-finite motor torque")
    assert math.isfinite(robot.theta_meas)


def test_a_reference_time_in_the_future_holds_its_sample():
    """No backward extrapolation: the 'ref_time_s 1000 s ahead' command cannot sweep the reference."""
    s = load_setting(1)
    cfg = ServoConfig(s.machine_pid, s.human_pd, angle_min_rad=-0.2, angle_max_rad=0.2)
    robot = RobotPhysics(SubjectModel(noise=QUIET), cfg, seed=0)
    assert robot._reference(ServoCommand(True, ref_time_s=1000.0, ref_angle_rad=0.05, ref_velocity_rad_s=0.1,
                                         ref_acceleration_rad_s2=1.0), 0.0) == 0.05


def test_reference_rate_limit_bounds_the_followed_reference():
    s = load_setting(1)
    rate = math.radians(60.0)
    cfg = ServoConfig(s.machine_pid, s.human_pd, reference_rate_limit_rad_s=rate)
    robot = RobotPhysics(SubjectModel(noise=QUIET), cfg, seed=0)
    refs = [robot._reference(ServoCommand(True, ref_angle_rad=math.radians(30.0)), k * 1e-3) for k in range(600)]
    steps = np.diff([robot.theta_meas] + refs)
    assert np.all(np.abs(steps) <= rate * 1e-3 + 1e-15)
    assert refs[-1] == pytest.approx(math.radians(30.0))             # reached after 0.5 s at 60 deg/s
    robot.disable()                                                  # re-enabling starts from the pedal again
    assert robot._reference(ServoCommand(True, ref_angle_rad=math.radians(30.0)), 0.6) == pytest.approx(
        robot.theta_meas + rate * 1e-3)
