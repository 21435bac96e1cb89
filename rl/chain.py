"""The decision period of the signal chain, written once: the numpy simulator runs it, :mod:`rl.kernel` compiles it.

One decision period is ``agent_decimation`` servo samples (1 kHz) with the pedal-state estimator
(and the multiple-model one) updated every ``sensor_decimation`` of them. Per sample, for one
episode or all of them::

    u_bf       = v(t - L)                                   indicator, delayed (1 ms resolution)
    tau_hpd    = PD_j(dp_meas / dp_max)                     human PD bank, j from |v| [N m]
    tau_m      = PID_i(theta_ref - theta_meas)              machine PID bank [N m]
    tau_motor  = sat(tau_m + tau_hpd)                        motor limit
    pedal      : exact ZOH step under tau_motor + r dp, then the mechanical stops
    subject    : biofeedback sub-model and coloured force noise -> dp
    theta_meas = quantise(theta + encoder noise),  dp_meas = dp + pressure noise + drift

:func:`decision_period` is that loop. Every quantity is a field of a record
(:class:`PlantState`, :class:`PidLoops`, :class:`PeriodInputs`, :class:`PeriodSums`, the
subject's :class:`~submodels.servo.SubjectConstants`), each field an array over episodes,
indexed by ``e``: the numpy simulator passes ``e = slice(None)`` (all episodes at once, every
local an array), the compiled kernel an episode number (every local a scalar, the loop in
registers). The steps it composes are declared in :mod:`submodels` (``pid_step``,
``bumpless_offset``, ``saturate``, ``pedal_step``, ``subject_step``, the sensors, the delayed
indicator); the estimators' sensor-rate update is :func:`update_estimators`, which the kernel
replaces by its compiled counterpart (:func:`rl.kernel.estimators_update`).

To add a sub-model to the chain: declare its per-sample step elementwise in :mod:`submodels`
(numpy ufuncs and arithmetic, or comparisons on floats), give its state fields to
:class:`PlantState` (and its constants to :class:`~submodels.servo.SubjectConstants`), call the step
in :func:`decision_period`, and add the step to ``rl.kernel._DECLARATIONS`` after the declarations it
calls (compiled in that order; their source names the compiled cache).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from submodels.biofeedback import delayed_indicator, pressure_reading_n
from submodels.controllers import LoopConstants, LoopGains, bumpless_offset, pid_step, saturate
from submodels.plant import encoder_reading_rad
from submodels.servo import SubjectConstants, episode_constants, pedal_step, subject_step


class PlantState(NamedTuple):
    """The pedal's, the subject's and the sensors' state, each field an array over episodes."""

    theta: Any          #: true pedal angle [rad]
    omega: Any          #: true pedal velocity [rad/s]
    xb0: Any            #: biofeedback sub-model state (its output) [N]
    xb1: Any            #: its second state
    human_noise: Any    #: coloured force noise [N]
    dp_true: Any        #: true pressure difference [N]
    theta_meas: Any     #: encoder reading [rad]
    dp_meas: Any        #: measured pressure difference [N]
    drift: Any          #: drift rate of the measured difference [N/s]


class PidLoops(NamedTuple):
    """A controller bank's loops (:class:`submodels.controllers.ControllerBank`): active gains, state, output."""

    kp: Any
    ki: Any
    kd: Any
    aw: Any
    e_prev: Any
    deriv: Any
    integ: Any
    offset: Any
    output: Any


class Bank(NamedTuple):
    """One controller bank as the period takes it: its loops, its sub-controllers' gains, its constants and the
    sub-controller each loop switches to at the start of the period."""

    loops: PidLoops
    table: LoopGains
    const: LoopConstants
    index: Any


class PeriodInputs(NamedTuple):
    """What drives one decision period.

    Attributes
    ----------
    reference : ndarray
        The machine's reference at each servo sample [rad]: ``(steps, n)`` (numpy) or ``(steps,)`` (one episode).
    v_before, v_jump : ndarray
        Indicator reaching the subject at the start of the period, and its change within it (n,).
    delay_r : ndarray of int
        Sample of the period at which the change arrives (n,).
    noise : ndarray
        Standard-normal draws ``(steps, 3, n)``: encoder, pressure, force noise.
    step_count : ndarray of int
        Servo samples since the episode started (n,), advanced.
    dt_s : float
        Servo sample time [s].
    nonlinear : bool
        Whether the pedal has friction and gravity.
    """

    reference: Any
    v_before: Any
    v_jump: Any
    delay_r: Any
    noise: Any
    step_count: Any
    dt_s: float
    nonlinear: bool


class PeriodSums(NamedTuple):
    """Sums over the period's servo samples (``peak_motor`` the largest ``|tau_motor|``, ``hit`` 1 where a stop was
    reached), each field an array over episodes, zeroed by the caller."""

    sum_machine: Any
    sum_human: Any
    sum_motor: Any
    peak_motor: Any
    sq_track: Any
    sq_dp: Any
    hit: Any


class Chain(NamedTuple):
    """Everything :func:`decision_period` reads and advances."""

    state: PlantState
    subject: SubjectConstants
    machine: Bank
    human: Bank
    inputs: PeriodInputs
    sums: PeriodSums


def switch_bank(e, bank: Bank) -> None:
    """:meth:`ControllerBank.select` of loops ``e``: to sub-controllers ``bank.index[e]``, bumplessly."""
    loops, table, j = bank.loops, bank.table, bank.index[e]
    new = LoopGains(table.kp[j], table.ki[j], table.kd[j], table.aw[j])
    if bank.const.offset_decay > 0.0:
        loops.offset[e] = bumpless_offset(loops.offset[e], loops.e_prev[e], loops.integ[e], loops.deriv[e],
                                          LoopGains(loops.kp[e], loops.ki[e], loops.kd[e], loops.aw[e]), new)
    loops.kp[e], loops.ki[e], loops.kd[e], loops.aw[e] = new.kp, new.ki, new.kd, new.aw


def loop_state(loops: PidLoops, e):
    """``(gains, e_prev, deriv, integ, offset)`` of loops ``e``."""
    return (LoopGains(loops.kp[e], loops.ki[e], loops.kd[e], loops.aw[e]), loops.e_prev[e], loops.deriv[e],
            loops.integ[e], loops.offset[e])


def store_loop(loops: PidLoops, e, e_prev, deriv, integ, offset, output) -> None:
    """Write loops ``e``'s state back."""
    loops.e_prev[e], loops.deriv[e], loops.integ[e], loops.offset[e], loops.output[e] = (e_prev, deriv, integ,
                                                                                          offset, output)


def update_estimators(e, estimators, angle_meas_rad, motor_mean_nm, pressure_difference_n) -> None:
    """The estimators' sensor-rate update, numpy: ``estimators.update(angle, mean motor torque, dp)`` (the simulator's
    estimators of every episode; ``e`` is ``slice(None)``)."""
    estimators.update(angle_meas_rad, motor_mean_nm, pressure_difference_n)


def decision_period(e, chain: Chain, sensor_decimation: int, estimators) -> None:
    """One decision period of episodes ``e`` (an episode number, or ``slice(None)`` for all).

    Advances ``chain.state``, the banks' loops and ``chain.inputs.step_count`` in place, adds the
    period's sums to ``chain.sums`` and calls :func:`update_estimators` every ``sensor_decimation``
    samples with the mean motor torque since the last call.
    """
    switch_bank(e, chain.machine)
    switch_bank(e, chain.human)
    st, inp, sums = chain.state, chain.inputs, chain.sums
    p = episode_constants(chain.subject, e)
    mc, hc, tau_max, inv_dpmax = chain.machine.const, chain.human.const, p.tau_max, 1.0 / p.dp_max
    mg, m_ep, m_d, m_i, m_o = loop_state(chain.machine.loops, e)
    hg, h_ep, h_d, h_i, h_o = loop_state(chain.human.loops, e)
    theta, omega, xb0, xb1, hn = st.theta[e], st.omega[e], st.xb0[e], st.xb1[e], st.human_noise[e]
    dp_true, theta_meas, dp_meas, drift = st.dp_true[e], st.theta_meas[e], st.dp_meas[e], st.drift[e]
    v0, dv, delay, count = inp.v_before[e], inp.v_jump[e], inp.delay_r[e], inp.step_count[e]
    s_m, s_h, s_motor, peak = sums.sum_machine[e], sums.sum_human[e], sums.sum_motor[e], sums.peak_motor[e]
    sq_track, sq_dp, hit_any = sums.sq_track[e], sums.sq_dp[e], sums.hit[e]
    tau_m = tau_hpd = sensor_motor = 0.0
    for k in range(inp.noise.shape[0] // sensor_decimation):
        for j in range(k * sensor_decimation, (k + 1) * sensor_decimation):
            ref = inp.reference[j]
            h_in = dp_meas * inv_dpmax
            tau_hpd, h_d, h_i, h_o = pid_step(h_in, h_ep, h_d, h_i, h_o, hg, hc)
            h_ep = h_in
            err = ref - theta_meas
            tau_m, m_d, m_i, m_o = pid_step(err, m_ep, m_d, m_i, m_o, mg, mc)
            m_ep = err
            motor = saturate(tau_m + tau_hpd, tau_max)
            theta, omega, hit = pedal_step(theta, omega, motor, dp_true, p, inp.nonlinear)
            hit_any = np.maximum(hit_any, 1.0 * hit)
            u_bf = delayed_indicator(v0, dv, j, delay)
            xb0, xb1, hn, dp_true = subject_step(xb0, xb1, hn, u_bf, inp.noise[j, 2, e], p)
            count = count + 1
            theta_meas = encoder_reading_rad(theta, p.enc_sd, p.enc_q, inp.noise[j, 0, e])
            dp_meas = pressure_reading_n(dp_true, p.dp_sd, inp.noise[j, 1, e], drift, count * inp.dt_s)
            s_m, s_h, s_motor, sensor_motor = s_m + tau_m, s_h + tau_hpd, s_motor + motor, sensor_motor + motor
            peak = np.maximum(peak, np.abs(motor))
            e_deg = np.rad2deg(ref - theta_meas)
            sq_track, sq_dp = sq_track + e_deg * e_deg, sq_dp + dp_meas * dp_meas
        update_estimators(e, estimators, theta_meas, sensor_motor / sensor_decimation, dp_meas)
        sensor_motor = 0.0
    st.theta[e], st.omega[e], st.xb0[e], st.xb1[e], st.human_noise[e] = theta, omega, xb0, xb1, hn
    st.dp_true[e], st.theta_meas[e], st.dp_meas[e] = dp_true, theta_meas, dp_meas
    inp.step_count[e] = count
    store_loop(chain.machine.loops, e, m_ep, m_d, m_i, m_o, tau_m)
    store_loop(chain.human.loops, e, h_ep, h_d, h_i, h_o, tau_hpd)
    sums.sum_machine[e], sums.sum_human[e], sums.sum_motor[e], sums.peak_motor[e] = s_m, s_h, s_motor, peak
    sums.sq_track[e], sums.sq_dp[e], sums.hit[e] = sq_track, sq_dp, hit_any


__all__ = ["PlantState", "PidLoops", "Bank", "PeriodInputs", "PeriodSums", "Chain", "decision_period",
           "switch_bank", "update_estimators"]
