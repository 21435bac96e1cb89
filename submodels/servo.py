"""The subject's side of one 1 kHz servo sample, written once: the parameter table and the per-sample steps.

Three loops run the signal chain sample by sample: the numpy simulator (arrays of episodes),
the compiled simulator (:mod:`rl.kernel`, scalars) and the simulated robot
(:mod:`workbench.robot.sim`, Python floats). They all take the subject's constants from
:func:`subject_constants` (one :class:`SubjectConstants` record, named fields) and advance the
pedal and the subject with :func:`pedal_step` and :func:`subject_step`; the sub-controllers are
:func:`submodels.controllers.pid_step`. Each step is elementwise: numpy ufuncs and arithmetic,
or comparisons on floats, so that it runs on arrays and on scalars alike.

Per sample, after the sub-controllers have set the motor torque::

    J theta'' + b theta' + k theta = tau_motor + r dp - F(theta, omega)   exact ZOH step, then the stops
    x_bf  <- Ad_h x_bf + Bd_h u_bf                                        biofeedback sub-model (dp = x_bf[0])
    h     <- a h + b w                                                    coloured force noise
    dp     = x_bf[0] + h

The reference the machine follows is :func:`reference_sine` (the exercise's ``A sin(2 pi f t)``).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple, Sequence

import numpy as np

from submodels.biofeedback import human_force_noise_step
from submodels.errors import ConfigError
from submodels.lti import zoh_step_2
from submodels.plant import friction_gravity_torque_nm, pedal_stops
from submodels.subject import SubjectModel


class SubjectConstants(NamedTuple):
    """A subject's constants at one servo sample time: floats (``delay`` an int), or one array per field over episodes.

    Attributes
    ----------
    p_a00, p_a01, p_a10, p_a11, p_b0, p_b1 : float
        The pedal's exact ZOH matrices ``Ad`` (2x2), ``Bd`` (2x1) (:meth:`submodels.plant.PedalParams.discrete`).
    h_a00, h_a01, h_a10, h_a11, h_b0, h_b1 : float
        The biofeedback sub-model's (:meth:`submodels.biofeedback.FOPDT.discrete`; output: its first state).
    hn_a, hn_b : float
        Pole and input gain of the coloured force noise per sample.
    lever : float
        Lever arm ``r`` [m].
    dp_max : float
        Normalisation of the human PD's input [N].
    tau_max : float
        Motor torque limit [N m].
    lo, hi : float
        Mechanical stops [rad].
    enc_sd, enc_q : float
        Encoder noise and quantum [rad].
    dp_sd : float
        White noise of the pressure difference ``front - back`` (two sensors: ``sqrt(2)`` times one) [N].
    coulomb, gravity, w_c : float
        Friction ``Fc`` [N m], gravity torque ``G`` [N m], smoothing velocity [rad/s].
    delay : int
        The subject's reaction delay [servo samples].
    drift_sd : float
        Standard deviation of one pressure sensor's drift rate [N/s].
    hn_sd : float
        Stationary standard deviation of the force noise [N].
    """

    p_a00: Any
    p_a01: Any
    p_a10: Any
    p_a11: Any
    p_b0: Any
    p_b1: Any
    h_a00: Any
    h_a01: Any
    h_a10: Any
    h_a11: Any
    h_b0: Any
    h_b1: Any
    hn_a: Any
    hn_b: Any
    lever: Any
    dp_max: Any
    tau_max: Any
    lo: Any
    hi: Any
    enc_sd: Any
    enc_q: Any
    dp_sd: Any
    coulomb: Any
    gravity: Any
    w_c: Any
    delay: Any
    drift_sd: Any
    hn_sd: Any


def subject_constants(subject: SubjectModel, dt_s: float) -> SubjectConstants:
    """The :class:`SubjectConstants` of ``subject`` at servo sample time ``dt_s`` [s] (Python floats).

    Raises
    ------
    ConfigError
        For a biofeedback sub-model that does not output its first state.
    """
    ad, bd = subject.plant.discrete(dt_s)
    had, hbd, c = subject.biofeedback.discrete(dt_s)
    if abs(c[0, 0] - 1.0) > 1e-12 or abs(c[0, 1]) > 1e-12:
        raise ConfigError("biofeedback models must output their first state", column="biofeedback")
    nz, plant = subject.noise, subject.plant
    hn_a = math.exp(-dt_s / nz.human_noise_time_constant_s)
    lo, hi = plant.angle_limits_rad
    return SubjectConstants(
        *(float(v) for v in (ad[0, 0], ad[0, 1], ad[1, 0], ad[1, 1], bd[0, 0], bd[1, 0])),
        *(float(v) for v in (had[0, 0], had[0, 1], had[1, 0], had[1, 1], hbd[0, 0], hbd[1, 0])),
        hn_a=hn_a, hn_b=nz.human_noise_n * math.sqrt(1.0 - hn_a * hn_a), lever=float(subject.lever_arm_m),
        dp_max=float(subject.max_pressure_difference_n), tau_max=float(plant.torque_limit_nm), lo=float(lo),
        hi=float(hi), enc_sd=float(nz.encoder_noise_rad), enc_q=float(nz.encoder_quantum_rad),
        dp_sd=math.sqrt(2.0) * nz.pressure_noise_n, coulomb=float(plant.coulomb_friction_nm),
        gravity=float(plant.gravity_torque_nm), w_c=float(plant.coulomb_smoothing_rad_s),
        delay=int(subject.biofeedback.delay_samples(dt_s)), drift_sd=float(nz.pressure_drift_n_per_s),
        hn_sd=float(nz.human_noise_n))


def stacked_constants(rows: Sequence[SubjectConstants]) -> SubjectConstants:
    """Several subjects' constants as one record of arrays (field ``k``: ``[row.k for row in rows]``)."""
    return SubjectConstants(*(np.array(column) for column in zip(*rows)))


def reference_sine(time_s, amplitude, frequency_hz):
    """The exercise's reference ``A sin(2 pi f t)``, in the unit of ``amplitude``, elementwise."""
    return amplitude * np.sin(2.0 * np.pi * frequency_hz * time_s)


def reference_sine_rates(time_s, amplitude, frequency_hz):
    """The first two time derivatives of :func:`reference_sine`, ``(A w cos(w t), -A w^2 sin(w t))`` with
    ``w = 2 pi f`` (per second, per second squared); on a number in ``math``, else elementwise."""
    w = 2.0 * math.pi * frequency_hz
    if isinstance(time_s, (int, float)):
        return amplitude * w * math.cos(w * time_s), -amplitude * w ** 2 * math.sin(w * time_s)
    return amplitude * w * np.cos(w * time_s), -amplitude * w ** 2 * np.sin(w * time_s)


def pedal_step(angle_rad, velocity_rad_s, motor_nm, pressure_difference_n, p: SubjectConstants, nonlinear: bool):
    """One servo sample of the pedal under the motor torque and the subject's push, then the stops.

    Parameters
    ----------
    angle_rad, velocity_rad_s : float or ndarray
        Pedal state.
    motor_nm : float or ndarray
        Motor torque applied over the sample [N m].
    pressure_difference_n : float or ndarray
        The subject's true pressure difference ``dp`` (its torque is ``lever dp``) [N].
    p : SubjectConstants
    nonlinear : bool
        Whether friction and gravity (:func:`submodels.plant.friction_gravity_torque_nm`) act.

    Returns
    -------
    angle_rad, velocity_rad_s
        The state one sample later.
    hit : bool or ndarray of bool
        Where a mechanical stop was reached.
    """
    torque = motor_nm + p.lever * pressure_difference_n
    if nonlinear:
        torque = torque - friction_gravity_torque_nm(angle_rad, velocity_rad_s, p.coulomb, p.gravity, p.w_c)
    angle_rad, velocity_rad_s = zoh_step_2(angle_rad, velocity_rad_s, torque, p.p_a00, p.p_a01, p.p_a10, p.p_a11,
                                           p.p_b0, p.p_b1)
    return pedal_stops(angle_rad, velocity_rad_s, p.lo, p.hi)


def subject_step(x0, x1, force_noise_n, indicator, innovation, p: SubjectConstants):
    """One servo sample of the subject: the biofeedback sub-model driven by the (delayed) indicator, the force noise.

    Parameters
    ----------
    x0, x1 : float or ndarray
        Biofeedback sub-model state (``x0`` is its output) [N].
    force_noise_n : float or ndarray
        Coloured force noise ``h`` [N].
    indicator : float or ndarray
        Indicator reaching the subject now (after the reaction delay).
    innovation : float or ndarray
        Standard-normal draw of the force noise.
    p : SubjectConstants

    Returns
    -------
    x0, x1, force_noise_n, pressure_difference_n
        The state one sample later and the true pressure difference ``dp = x0 + h`` [N].
    """
    x0, x1 = zoh_step_2(x0, x1, indicator, p.h_a00, p.h_a01, p.h_a10, p.h_a11, p.h_b0, p.h_b1)
    force_noise_n = human_force_noise_step(force_noise_n, p.hn_a, p.hn_b, innovation)
    return x0, x1, force_noise_n, x0 + force_noise_n




def episode_constants(p: SubjectConstants, e) -> SubjectConstants:
    """Episode ``e``'s constants from a record of arrays (``e`` an int: floats; a slice: views of the arrays)."""
    return SubjectConstants(p.p_a00[e], p.p_a01[e], p.p_a10[e], p.p_a11[e], p.p_b0[e], p.p_b1[e], p.h_a00[e],
                            p.h_a01[e], p.h_a10[e], p.h_a11[e], p.h_b0[e], p.h_b1[e], p.hn_a[e], p.hn_b[e],
                            p.lever[e], p.dp_max[e], p.tau_max[e], p.lo[e], p.hi[e], p.enc_sd[e], p.enc_q[e],
                            p.dp_sd[e], p.coulomb[e], p.gravity[e], p.w_c[e], p.delay[e], p.drift_sd[e], p.hn_sd[e])


__all__ = ["SubjectConstants", "subject_constants", "stacked_constants", "episode_constants", "reference_sine",
           "reference_sine_rates", "pedal_step", "subject_step"]
