"""Physics of the simulated robot: the pedal, its servo loop and a synthetic subject, one sample at a time.

This is the robot side of the link (the stand-in for the pedal hardware and the paper's
Simulink servo model). Per 1 kHz servo sample it runs the same chain, in the same order, as
the training simulator :class:`rl.simulator.BatchedRehabSim` (see its module docstring)::

    theta_ref  = command's reference, second-order hold from its time stamp, clamped to the ROM
    u_bf       = displayed indicator, delayed by the subject's reaction time (1 ms resolution)
    tau_hpd    = PD_j(dp_meas / dp_max)               human PD bank (rest = zero-gain slot), dp_max from CONFIGURE
    tau_m      = PID_i(theta_ref - theta_meas)        machine PID bank
    tau_motor  = sat(tau_m + tau_hpd)                 motor limit, then the patient's torque caps
    J theta'' + b theta' + k theta = tau_motor + r dp  exact ZOH step, mechanical stops
    dp         = G_h(u_bf) + coloured force noise    biofeedback sub-model [N]
    front, back = baseline + max(+-dp, 0) + noise + drift   two load cells [N]
    theta_meas = quantise(theta + encoder noise)

The servo sample is the training simulator's chain run on Python floats (batch size 1): the
subject's constants are :func:`submodels.servo.subject_constants`, the pedal and the subject
advance by :func:`submodels.servo.pedal_step` and :func:`submodels.servo.subject_step`, and the
sub-controllers are :class:`ScalarPidBank`, one loop of
:class:`submodels.controllers.ControllerBank` on floats through the same
:func:`~submodels.controllers.pid_step` and :func:`~submodels.controllers.bumpless_offset`
(every declaration compares floats instead of calling numpy ufuncs, which is what lets the
simulated robot run far faster than real time in pure Python). What only a robot has is here:
the command's modes and its reference hold, the patient's torque caps, the two load cells, the
faults. ``tests/test_robot_sim.py`` checks that the bank equals ``ControllerBank`` to 1e-12 and
that this whole servo loop reproduces ``BatchedRehabSim`` when noise is off.

Enabling the drive is bumpless (the loops are primed with the present error, so a session
that starts with the pedal off the reference has no derivative kick); in training the loops
start at rest on the reference, where the two coincide.

The pressure split into front and back sensors differs from the simulator's single
``dp_meas = dp + sqrt(2) sigma n`` only in form: ``front - back`` has the same distribution.
"""

from __future__ import annotations

import random
from dataclasses import dataclass
from typing import Sequence

from submodels.controllers import (
    TRACKING_TIME_CONSTANT_S,
    LoopGains,
    PIDGains,
    anti_windup_gain,
    bumpless_offset,
    loop_constants,
    pid_step,
    saturate,
)
from submodels.servo import pedal_step, subject_constants, subject_step
from submodels.subject import SubjectModel


class ScalarPidBank:
    """One loop of :class:`submodels.controllers.ControllerBank`, in scalar Python floats.

    Same parameters and semantics (filtered derivative, back-calculation anti-windup, shared
    integrator, bumpless switching through a decaying offset); see that class for the equations.

    Parameters
    ----------
    gains : sequence of PIDGains
    dt_s : float
        Sample time [s].
    derivative_time_constant_s, output_limit, bumpless_time_constant_s, tracking_time_constant_s
        As for ``ControllerBank``.
    """

    def __init__(self, gains: Sequence[PIDGains], dt_s: float, *, derivative_time_constant_s: float = 0.01,
                 output_limit: float | None = None, bumpless_time_constant_s: float = 0.05,
                 tracking_time_constant_s: float = TRACKING_TIME_CONSTANT_S):
        if not gains:
            raise ValueError("a controller bank needs at least one sub-controller")
        self.gains = tuple(gains)
        self.dt_s = float(dt_s)
        self.constants = loop_constants(dt_s, derivative_time_constant_s, output_limit, bumpless_time_constant_s)
        self.filter_pole, self.filter_gain = self.constants.filter_pole, self.constants.filter_gain
        self.output_limit = None if output_limit is None else float(output_limit)
        self.offset_decay = self.constants.offset_decay
        self._gains = tuple(LoopGains(g.kp, g.ki, g.kd, anti_windup_gain(g.ki, tracking_time_constant_s))
                            for g in self.gains)
        self.reset(0)

    def reset(self, index: int = 0) -> None:
        """Zero the state and put the loop on sub-controller ``index``."""
        self.e_prev = self.deriv = self.integ = self.offset = self.output = 0.0
        self._set(index)

    def _set(self, index: int) -> None:
        if not 0 <= index < len(self.gains):
            raise IndexError(f"sub-controller index {index} outside 0..{len(self.gains) - 1}")
        self.active = index
        self.kp, self.ki, self.kd, self.aw = self._active = self._gains[index]

    def prime(self, error: float) -> None:
        """Bumpless enable: zero the state and take ``error`` as the previous error (no derivative kick)."""
        self.deriv = self.integ = self.offset = self.output = 0.0
        self.e_prev = float(error)

    def select(self, index: int) -> None:
        """Switch to sub-controller ``index`` bumplessly."""
        if index == self.active:
            return
        if self.offset_decay > 0.0:
            self.offset = bumpless_offset(self.offset, self.e_prev, self.integ, self.deriv, self._active,
                                          self._gains[index])
        self._set(index)

    def step(self, error: float) -> float:
        """Advance one sample; returns the (saturated) output (:func:`submodels.controllers.pid_step`)."""
        u, self.deriv, self.integ, self.offset = pid_step(error, self.e_prev, self.deriv, self.integ, self.offset,
                                                          self._active, self.constants)
        self.e_prev = error
        self.output = u
        return u


@dataclass
class ServoCommand:
    """The command in force on the robot, as the servo loop uses it (validated by the server)."""

    enable: bool = False
    mode: int = 0
    indicator: int = 0
    machine_index: int = 0
    human_index: int = -1
    ref_time_s: float = 0.0
    ref_angle_rad: float = 0.0
    ref_velocity_rad_s: float = 0.0
    ref_acceleration_rad_s2: float = 0.0
    torque_nm: float = 0.0


@dataclass(frozen=True)
class ServoConfig:
    """Sub-controller banks and limits the robot is configured with (from the CONFIGURE frame).

    Attributes
    ----------
    machine_pid, human_pd : tuple of PIDGains
    derivative_time_constant_s, bumpless_time_constant_s : float
        As in :class:`rl.simulator.EnvConfig` [s].
    human_torque_limit_nm : float
        Saturation of the human PD drive [N m].
    torque_min_nm, torque_max_nm : float
        The patient's torque caps applied to the motor command [N m].
    pressure_baseline_n : float
        Resting load on each pressure sensor [N].
    angle_min_rad, angle_max_rad : float or None
        The patient's range of motion; the reference is clamped into it (None: the mechanical stops).
    reference_rate_limit_rad_s : float or None
        Slew-rate limit of the reference the servo follows [rad/s]; on enabling, the reference
        starts from the measured angle (None: no limit, the reference is followed as commanded).
    dp_max_n : float or None
        Pressure-difference normaliser of the human PD, which runs on ``dp / dp_max_n`` [N]
        (CONFIGURE's ``dp_max_n``; None: the subject's ``max_pressure_difference_n``).
    tracking_time_constant_s : float
        Back-calculation anti-windup tracking time constant of both banks [s] (CONFIGURE's).
    """

    machine_pid: tuple[PIDGains, ...]
    human_pd: tuple[PIDGains, ...]
    derivative_time_constant_s: float = 0.01
    bumpless_time_constant_s: float = 0.05
    human_torque_limit_nm: float = 30.0
    torque_min_nm: float = -20.0
    torque_max_nm: float = 30.0
    pressure_baseline_n: float = 20.0
    angle_min_rad: float | None = None
    angle_max_rad: float | None = None
    reference_rate_limit_rad_s: float | None = None
    dp_max_n: float | None = None
    tracking_time_constant_s: float = TRACKING_TIME_CONSTANT_S


class RobotPhysics:
    """Pedal, servo loop and synthetic subject, advanced one servo sample at a time.

    Parameters
    ----------
    subject : SubjectModel
        Plant, biofeedback model, noise levels, ``dp_max`` and lever arm of the simulated subject.
    config : ServoConfig
    dt_s : float, default 1e-3
        Servo sample time [s].
    seed : int, default 0
        Seed of the noise generator.

    Attributes
    ----------
    theta, omega : float
        True pedal angle [rad] and velocity [rad/s].
    theta_meas : float
        Encoder reading [rad].
    front_n, back_n : float
        Pressure sensor readings [N].
    dp_true : float
        The subject's true pressure difference [N].
    step_count : int
        Servo samples since the start.
    fault : str or None
        Set when a servo value was not finite (the motor then applied 0 N m); the server stops on it.
    """

    def __init__(self, subject: SubjectModel, config: ServoConfig, *, dt_s: float = 1e-3, seed: int = 0):
        self.subject = subject
        self.config = config
        self.dt_s = float(dt_s)
        plant = subject.plant
        #: the subject's constants at the servo rate, as the training simulator takes them
        self.constants = p = subject_constants(subject, self.dt_s)
        self.delay = p.delay
        self.lo, self.hi = p.lo, p.hi
        self.ref_lo = self.lo if config.angle_min_rad is None else max(self.lo, config.angle_min_rad)
        self.ref_hi = self.hi if config.angle_max_rad is None else min(self.hi, config.angle_max_rad)
        self.max_hold_s = 0.5     # longest extrapolation of one command's reference [s robot]
        rate = config.reference_rate_limit_rad_s
        self.ref_step = None if rate is None else rate * self.dt_s   # largest reference change per sample [rad]
        self.tau_max = p.tau_max
        self.nonlinear = not plant.is_linear
        self.enc_q, self.enc_sd = p.enc_q, p.enc_sd
        self.p_sd = subject.noise.pressure_noise_n      # each load cell's
        self.lever = p.lever
        self.inv_dp_max = 1.0 / (p.dp_max if config.dp_max_n is None else config.dp_max_n)
        self.rng = random.Random(seed)
        kw = dict(derivative_time_constant_s=config.derivative_time_constant_s,
                  bumpless_time_constant_s=config.bumpless_time_constant_s,
                  tracking_time_constant_s=config.tracking_time_constant_s)
        self.machine = ScalarPidBank(config.machine_pid, self.dt_s, output_limit=self.tau_max, **kw)
        self.rest_index = len(config.human_pd)
        self.human = ScalarPidBank(tuple(config.human_pd) + (PIDGains(0.0, 0.0, 0.0),), self.dt_s,
                                   output_limit=config.human_torque_limit_nm, **kw)
        self.reset()

    def reset(self) -> None:
        """Start at rest on the reference, noise processes drawn from their stationary laws."""
        g = self.rng.gauss
        nz = self.subject.noise
        self.theta = self.omega = 0.0
        self.xb0 = self.xb1 = 0.0
        self.human_noise = nz.human_noise_n * g(0.0, 1.0)
        self.drift_front = nz.pressure_drift_n_per_s * g(0.0, 1.0)
        self.drift_back = nz.pressure_drift_n_per_s * g(0.0, 1.0)
        self.dp_true = self.human_noise
        self.step_count = 0
        self._vhist = [0] * (self.delay + 1)   # displayed indicator, newest at _vpos
        self._vpos = 0
        self.machine.reset(0)
        self.human.reset(self.rest_index)
        self.sat_flag = False
        self.stop_flag = False
        self._servo_on = False
        self._ref_prev: float | None = None    # reference of the previous servo sample (rate limiting)
        self.fault: str | None = None
        self._measure()

    @property
    def time_s(self) -> float:
        return self.step_count * self.dt_s

    def _measure(self) -> None:
        g = self.rng.gauss
        q = self.enc_q
        self.theta_meas = round((self.theta + self.enc_sd * g(0.0, 1.0)) / q) * q
        t = self.step_count * self.dt_s
        base = self.config.pressure_baseline_n
        dp = self.dp_true
        self.front_n = base + (dp if dp > 0 else 0.0) + self.p_sd * g(0.0, 1.0) + self.drift_front * t
        self.back_n = base + (-dp if dp < 0 else 0.0) + self.p_sd * g(0.0, 1.0) + self.drift_back * t

    @property
    def dp_meas(self) -> float:
        """Measured pressure difference ``front - back`` [N]."""
        return self.front_n - self.back_n

    def disable(self) -> None:
        """Drive off: hold the sub-controllers reset; re-enabling primes them (bumpless enable)."""
        self.machine.reset(self.machine.active)
        self.human.reset(self.rest_index)
        self._servo_on = False
        self._ref_prev = None

    def _reference(self, cmd: ServoCommand, t: float) -> float:
        """The reference at ``t``: the command's hold (never backwards in time), clamped and rate-limited (NaN-safe)."""
        dt = t - cmd.ref_time_s
        if dt > self.max_hold_s:      # a stale command: hold rather than extrapolate further
            dt = self.max_hold_s
        elif not dt >= 0.0:           # a reference time in the future: hold its sample
            dt = 0.0
        ref = cmd.ref_angle_rad + dt * (cmd.ref_velocity_rad_s + 0.5 * dt * cmd.ref_acceleration_rad_s2)
        if not self.ref_lo <= ref <= self.ref_hi:
            if ref != ref:
                self.fault = "non-finite reference"
                ref = self.theta_meas if self._ref_prev is None else self._ref_prev
            else:
                ref = self.ref_lo if ref < self.ref_lo else self.ref_hi
        step = self.ref_step
        if step is not None:
            prev = self.theta_meas if self._ref_prev is None else self._ref_prev
            if ref > prev + step:
                ref = prev + step
            elif ref < prev - step:
                ref = prev - step
        self._ref_prev = ref
        return ref

    def step(self, cmd: ServoCommand) -> tuple[float, float, float]:
        """One servo sample under ``cmd``; returns ``(motor_nm, machine_nm, human_pd_nm)`` applied."""
        cfg = self.config
        t = self.step_count * self.dt_s
        # subject sees the indicator now; responds to the one shown ``delay`` samples ago
        n = len(self._vhist)
        self._vpos = (self._vpos + 1) % n
        self._vhist[self._vpos] = cmd.indicator if cmd.enable else 0
        u_bf = float(self._vhist[(self._vpos + 1) % n]) if n > 1 else float(self._vhist[self._vpos])
        if cmd.enable and cmd.mode == 0:
            self.human.select(cmd.human_index if cmd.human_index >= 0 else self.rest_index)
            self.machine.select(cmd.machine_index)
            x_h = self.dp_meas * self.inv_dp_max
            err = self._reference(cmd, t) - self.theta_meas
            if not self._servo_on:
                # bumpless enable: the loops start from the present error, without a derivative kick
                self.human.prime(x_h)
                self.machine.prime(err)
                self._servo_on = True
            tau_hpd = self.human.step(x_h)
            tau_m = self.machine.step(err)
            raw = tau_m + tau_hpd
            motor = saturate(raw, self.tau_max)
        elif cmd.enable:
            tau_hpd = tau_m = 0.0
            raw = motor = cmd.torque_nm
            self._servo_on = False
            self._ref_prev = None
        else:
            tau_hpd = tau_m = 0.0
            raw = motor = 0.0
            self._servo_on = False
            self._ref_prev = None
        if not cfg.torque_min_nm <= motor <= cfg.torque_max_nm:      # NaN-safe: a NaN torque becomes 0 and a fault
            if motor != motor:
                motor = tau_m = tau_hpd = 0.0
                self.fault = "non-finite motor torque (sub-controller output)"
            else:
                motor = cfg.torque_min_nm if motor < cfg.torque_min_nm else cfg.torque_max_nm
        if motor != raw:
            self.sat_flag = True
        p = self.constants
        self.theta, self.omega, hit = pedal_step(self.theta, self.omega, motor, self.dp_true, p, self.nonlinear)
        if hit:
            self.stop_flag = True
        self.xb0, self.xb1, self.human_noise, self.dp_true = subject_step(self.xb0, self.xb1, self.human_noise, u_bf,
                                                                          self.rng.gauss(0.0, 1.0), p)
        self.step_count += 1
        self._measure()
        return motor, tau_m, tau_hpd


__all__ = ["ScalarPidBank", "ServoCommand", "ServoConfig", "RobotPhysics"]
