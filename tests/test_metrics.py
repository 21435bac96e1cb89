"""Controller metrics (identification.design.metrics) against closed-form results and python-control."""

from __future__ import annotations

import math

import control as ct
import numpy as np
import pytest

from identification.design import closed_loop_expressions
from identification.design.metrics import (ExerciseSpec, bandwidth_rad_s, exercise_torque_nm, human_pd_metrics,
                                    loop_margins, machine_loop, machine_pid_metrics, pedal_tf, step_metrics)
from submodels.controllers import ControllerBank, PIDGains
from submodels.plant import PedalParams
from submodels.subject import SensorNoise, SubjectModel


# ---------------------------------------------------------------------------------------
# Margins on loops whose margins are known in closed form
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("gain, delay", [(20.0, 3), (50.0, 0), (8.0, 10)])
def test_margins_of_discrete_integrator_with_delay(gain, delay):
    """L(z) = K dt / (z - 1) z^-d: |L| = K dt / (2 sin(th/2)), angle L = -pi/2 - th (d + 1/2), th = w dt."""
    dt = 1e-3
    loop = ct.tf([gain * dt], [1.0, -1.0], dt) * ct.tf([1.0], [1.0] + [0.0] * delay, dt)
    th_c = 2 * math.asin(gain * dt / 2)                                 # |L| = 1
    pm = 90.0 - math.degrees(th_c * (delay + 0.5))
    th_180 = math.pi / (2 * delay + 1)                                   # angle L = -pi
    gm = 2 * math.sin(th_180 / 2) / (gain * dt)
    m = loop_margins(loop)
    assert m.phase_margin_deg == pytest.approx(pm, abs=1e-6)
    assert m.gain_crossover_rad_s == pytest.approx(th_c / dt, rel=1e-8)
    assert m.gain_margin_db == pytest.approx(20 * math.log10(gm), abs=1e-6)
    assert m.phase_crossover_rad_s == pytest.approx(th_180 / dt, rel=1e-8)
    gm_ct, pm_ct, _, wpc_ct, wgc_ct, _ = ct.stability_margins(loop)
    assert pm_ct == pytest.approx(pm, abs=1e-6)
    assert wgc_ct == pytest.approx(m.gain_crossover_rad_s, rel=1e-7)
    if delay:
        assert 20 * math.log10(gm_ct) == pytest.approx(20 * math.log10(gm), abs=1e-6)
    else:
        # without delay the phase reaches -180 deg only at the Nyquist frequency, where
        # python-control 0.10 does not look: it reports no gain margin (inf)
        assert math.isinf(gm_ct)


def test_margins_of_continuous_third_order_loop():
    """L(s) = K / (s (s+1)(s+2)): phase -180 at w = sqrt 2, GM = 6 / K; crossover from the cubic."""
    k = 2.0
    loop = ct.tf([k], [1.0, 3.0, 2.0, 0.0])
    roots = np.roots([1.0, 5.0, 4.0, -k ** 2])                           # w^2 (w^2+1)(w^2+4) = K^2
    wc = math.sqrt(float(np.real(roots[np.isreal(roots) & (np.real(roots) > 0)][0])))
    pm = 180.0 - 90.0 - math.degrees(math.atan(wc) + math.atan(wc / 2))
    m = loop_margins(loop)
    assert m.phase_crossover_rad_s == pytest.approx(math.sqrt(2.0), rel=1e-8)
    assert m.gain_margin_db == pytest.approx(20 * math.log10(6.0 / k), abs=1e-7)
    assert m.phase_margin_deg == pytest.approx(pm, abs=1e-6)
    gm_ct, pm_ct, *_ = ct.stability_margins(loop)
    assert m.phase_margin_deg == pytest.approx(pm_ct, abs=1e-6)
    assert 20 * math.log10(gm_ct) == pytest.approx(m.gain_margin_db, abs=1e-6)


def test_pedal_loop_margins_agree_with_python_control():
    plant = PedalParams()
    for g in (PIDGains(24, 2.4, 24), PIDGains(12, 1.2, 12), PIDGains(70, 3000, 7)):
        loop, _ = machine_loop(g, plant, ExerciseSpec())
        m = loop_margins(loop)
        gm_ct, pm_ct, sm_ct, *_ = ct.stability_margins(loop)
        assert m.phase_margin_deg == pytest.approx(pm_ct, abs=1e-4)
        assert m.gain_margin_db == pytest.approx(20 * math.log10(gm_ct), abs=1e-4)
        assert m.stability_margin == pytest.approx(sm_ct, rel=1e-3)


# ---------------------------------------------------------------------------------------
# Bandwidth and step metrics
# ---------------------------------------------------------------------------------------
def test_bandwidth_of_first_order_systems():
    a = 7.0
    assert bandwidth_rad_s(ct.tf([a], [1.0, a])) == pytest.approx(a, rel=1e-8)
    # python-control's own (continuous-only) bandwidth is 0.24 % low on this system
    assert bandwidth_rad_s(ct.tf([a], [1.0, a])) == pytest.approx(ct.bandwidth(ct.tf([a], [1.0, a])), rel=5e-3)
    dt, p = 0.01, 0.8                                                    # T(z) = (1 - p) / (z - p)
    th = math.acos((1 + p * p - 2 * (1 - p) ** 2) / (2 * p))             # |T|^2 = 1/2
    assert bandwidth_rad_s(ct.tf([1 - p], [1.0, -p], dt)) == pytest.approx(th / dt, rel=1e-8)


def test_step_overshoot_of_second_order_system():
    zeta, wn = 0.3, 5.0
    sys = ct.tf([wn ** 2], [1.0, 2 * zeta * wn, wn ** 2])
    st = step_metrics(sys)
    assert st["overshoot_percent"] == pytest.approx(100 * math.exp(-zeta * math.pi / math.sqrt(1 - zeta ** 2)),
                                                    rel=1e-3)
    info = ct.step_info(sys, timepts=np.linspace(0.0, 20.0, 200_001))
    assert st["settling_time_s"] == pytest.approx(info["SettlingTime"], rel=2e-3)
    assert st["rise_time_s"] == pytest.approx(info["RiseTime"], rel=2e-3)


# ---------------------------------------------------------------------------------------
# Machine PID metrics: simulation, transfer functions and the closed form agree
# ---------------------------------------------------------------------------------------
def test_machine_metrics_simulation_matches_transfer_function_and_closed_form():
    import casadi as ca

    plant, spec = PedalParams(), ExerciseSpec()
    gains = [PIDGains(24, 2.4, 24), PIDGains(42.0, 4.2, 10.5), PIDGains(70.0, 3100.0, 7.3)]
    mets = machine_pid_metrics(gains, plant, spec)
    p = ca.MX.sym("p", 3)
    ex = closed_loop_expressions(plant, spec, p, np.arange(0, spec.n_samples, 7), np.arange(100))
    f = ca.Function("f", [p], [ex["ise"], ca.mmax(ca.fabs(ex["torque"]))])
    for g, m in zip(gains, mets):
        ise, peak = (float(v) for v in f([g.kp, g.ki, g.kd]))
        assert ise == pytest.approx(m.tracking_ise_rad2_s, rel=1e-9)                 # exact ISE
        assert peak <= m.peak_torque_nm * (1 + 1e-9)                                  # every 7th sample
        assert peak == pytest.approx(m.peak_torque_nm, rel=2e-3)
        assert m.sim_overshoot_percent == pytest.approx(m.overshoot_percent, abs=1e-6)
        assert m.stable
    # the paper's stiff preset misses the 45 deg / 10 % specification (33 % overshoot)
    assert mets[0].overshoot_percent > 30 and mets[0].min_phase_margin_deg < 45
    assert not mets[0].meets(phase_margin_min_deg=45, overshoot_max_percent=10, torque_limit_nm=43.7)["overshoot"]


def test_exercise_torque_is_the_plant_inverse_at_the_exercise_frequency():
    plant, spec = PedalParams(), ExerciseSpec()
    w = spec.omega_rad_s
    # continuous |k - J w^2 + j b w| A, the discrete ZOH value differs by O(w dt)
    cont = spec.amplitude_rad * abs(complex(plant.stiffness_nm_per_rad - plant.inertia_kg_m2 * w ** 2,
                                            plant.damping_nm_s_per_rad * w))
    assert exercise_torque_nm(plant, spec) == pytest.approx(cont, rel=2e-3)
    p = pedal_tf(plant, spec.dt_s)
    assert abs(complex(np.asarray(p(1.0)).reshape(()))) == pytest.approx(1 / plant.stiffness_nm_per_rad, rel=1e-9)


# ---------------------------------------------------------------------------------------
# Human PD metrics with the biofeedback model in the path
# ---------------------------------------------------------------------------------------
def test_human_pd_static_torques_and_white_noise_gain():
    subject = SubjectModel(noise=SensorNoise(human_noise_n=0.0, pressure_noise_n=0.5))
    g = PIDGains(kp=12.0, kd=0.1)
    m = human_pd_metrics(g, subject, 2)
    k, dp_max, r = subject.biofeedback.gain_n, subject.max_pressure_difference_n, subject.lever_arm_m
    assert m.drive_torque_nm == pytest.approx(12.0 * k * 2 / dp_max, rel=1e-12)
    assert m.static_torque_nm == pytest.approx((12.0 / dp_max + r) * k * 2, rel=1e-6)
    # white pressure noise through the discrete PD: h0 = (Kp + Kd c), h_k = Kd c (a - 1) a^(k-1)
    dt, tf = 1e-3, 0.01
    a, c = tf / (tf + dt), 1 / (tf + dt)
    h2 = ((g.kp + g.kd * c) ** 2 + (g.kd * c * (a - 1)) ** 2 / (1 - a * a)) / dp_max ** 2
    assert m.noise_torque_std_nm == pytest.approx(math.sqrt(2) * 0.5 * math.sqrt(h2), rel=1e-9)
    # the step response of the path is the biofeedback response (FOPDT: no overshoot) delayed
    assert m.overshoot_percent == pytest.approx(0.0, abs=1e-6)
    assert m.rise_time_s == pytest.approx(subject.biofeedback.time_constant_s * math.log(9), rel=0.05)


def test_human_path_simulated_with_the_bank_reaches_the_static_torque():
    subject = SubjectModel()
    g = PIDGains(kp=8.0, kd=0.08)
    m = human_pd_metrics(g, subject, 1)
    bank = ControllerBank([g], 1e-3)
    bank.reset(1)
    dp = subject.biofeedback.simulate(np.ones(3000), 1e-3)
    tau = np.array([bank.step(np.array([x / subject.max_pressure_difference_n]))[0] for x in dp])
    assert tau[-1] == pytest.approx(m.drive_torque_nm, rel=1e-3)
    assert tau[-1] + subject.lever_arm_m * dp[-1] == pytest.approx(m.static_torque_nm, rel=1e-3)
