"""Pedal-state Kalman filter, RTS smoother, MMAE bank (submodels.estimation) and ``workbench filter``.

Peers: filterpy's ``KalmanFilter``, ``rts_smoother`` and ``MMAEFilterBank``; scipy's DARE solver
and numerical quadrature; a batch weighted least-squares solution; closed-form ZOH results.
Simulated data: the shared sub-models at 1 kHz, sensors at 100 Hz (:func:`simulate_session`).
"""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest
import scipy.integrate
import scipy.linalg
from filterpy.kalman import MMAEFilterBank, rts_smoother

from submodels.estimation.observers import ESTIMATORS, FiniteDifferenceEstimator, make_estimator
from submodels.biofeedback import FOPDT, SOPDT
from submodels.controllers import ControllerBank, PIDGains
from submodels.plant import apply_stops
from submodels.estimation import (BatchedKalmanFilter, BatchedMMAE, FilterConfig, GainSchedule, KalmanEstimator,
                                  PedalFilterModel, biofeedback_filter_model, delayed_zoh,
                                  discretize_process_noise, filter_log, fit_human_torque_intensity,
                                  model_probabilities, rts_smooth)
from submodels.settings import load_setting
from submodels.subject import SensorNoise, SubjectModel
from submodels.errors import ConfigError, InputError
from workbench import exit_codes

DT = 0.01


# ---------------------------------------------------------------------------------------
# A session of the whole chain, simulated with the shared sub-models
# ---------------------------------------------------------------------------------------
def simulate_session(subject: SubjectModel, seconds: float, seed: int, n: int = 1, setting: int = 1,
                     change_probability: float = 0.5, indicator: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """1 kHz plant and sub-controllers, 100 Hz sensor log (same chain and order as rl.simulator).

    Returns arrays of shape (T, n) at the sensor samples: encoder angle, mean motor torque over
    the interval ending at the sample, measured pressure difference, indicator shown over the
    interval starting at the sample, the torque held from the sample on (mean of the next
    interval, for a recording), and the true angle, velocity and direct human torque.
    """
    rng = np.random.default_rng(seed)
    dt = 1e-3
    dec = 10
    steps = int(round(seconds / dt))
    st = load_setting(setting)
    plant, bio, nz = subject.plant, subject.biofeedback, subject.noise
    ad, bd = plant.discrete(dt)
    bad, bbd, _ = bio.discrete(dt)
    delay = bio.delay_samples(dt)
    machine = ControllerBank(st.machine_pid, dt, output_limit=plant.torque_limit_nm)
    machine.reset(n, 0)
    human = ControllerBank(tuple(st.human_pd) + (PIDGains(0.0),), dt, output_limit=30.0)
    pd_for = np.array([0, 1, len(st.human_pd), 1, 0])
    human.reset(n, len(st.human_pd))
    if indicator is None:
        n_dec = steps // 100 + 1
        v_dec = np.zeros((n_dec, n))
        for k in range(1, n_dec):
            change = rng.random(n) < change_probability
            v_dec[k] = np.where(change, rng.integers(-2, 3, n), v_dec[k - 1])
        v = np.repeat(v_dec, 100, axis=0)[:steps]
    else:
        v = np.repeat(np.asarray(indicator, dtype=float)[:, None], n, axis=1)[:steps]
    v_del = np.concatenate([np.zeros((delay, n)), v])[:steps]
    q = nz.encoder_quantum_rad
    a_h = math.exp(-dt / nz.human_noise_time_constant_s)
    hn = nz.human_noise_n * rng.standard_normal(n)
    drift = nz.pressure_drift_n_per_s * math.sqrt(2.0) * rng.standard_normal(n)
    theta, omega = np.zeros(n), np.zeros(n)
    xb0, xb1 = np.zeros(n), np.zeros(n)
    dp_true = hn.copy()
    theta_meas = np.round(theta / q) * q
    dp_meas = dp_true + math.sqrt(2.0) * nz.pressure_noise_n * rng.standard_normal(n)
    w = 2 * math.pi * 0.2
    amp = math.radians(15.0)
    out = {k: [] for k in ("angle_meas", "torque_mean", "dp_meas", "indicator", "angle", "velocity",
                           "human_torque", "ref")}
    motor_log = np.empty((steps, n))

    def log(k_servo):
        out["angle_meas"].append(theta_meas.copy())
        out["dp_meas"].append(dp_meas.copy())
        out["angle"].append(theta.copy())
        out["velocity"].append(omega.copy())
        out["human_torque"].append(subject.lever_arm_m * dp_true)
        out["indicator"].append(v[min(k_servo, steps - 1)].copy())
        out["ref"].append(amp * math.sin(w * k_servo * dt) * np.ones(n))

    log(0)
    acc = np.zeros(n)
    for j in range(steps):
        t = j * dt
        human.select(pd_for[(v[j] + 2).astype(int)])
        tau_hpd = human.step(dp_meas / subject.max_pressure_difference_n)
        tau_m = machine.step(amp * math.sin(w * t) - theta_meas)
        motor = np.clip(tau_m + tau_hpd, -plant.torque_limit_nm, plant.torque_limit_nm)
        motor_log[j] = motor
        torque = motor + subject.lever_arm_m * dp_true
        theta, omega = (ad[0, 0] * theta + ad[0, 1] * omega + bd[0, 0] * torque,
                        ad[1, 0] * theta + ad[1, 1] * omega + bd[1, 0] * torque)
        theta, omega, _ = apply_stops(theta, omega, *plant.angle_limits_rad)
        xb0, xb1 = (bad[0, 0] * xb0 + bad[0, 1] * xb1 + bbd[0, 0] * v_del[j],
                    bad[1, 0] * xb0 + bad[1, 1] * xb1 + bbd[1, 0] * v_del[j])
        hn = a_h * hn + nz.human_noise_n * math.sqrt(1 - a_h * a_h) * rng.standard_normal(n)
        dp_true = xb0 + hn
        theta_meas = np.round((theta + nz.encoder_noise_rad * rng.standard_normal(n)) / q) * q
        dp_meas = dp_true + math.sqrt(2.0) * nz.pressure_noise_n * rng.standard_normal(n) + drift * (j + 1) * dt
        acc += motor
        if (j + 1) % dec == 0:
            out["torque_mean"].append(acc / dec)
            acc = np.zeros(n)
            log(j + 1)
    res = {k: np.array(val) for k, val in out.items() if k != "torque_mean"}
    res["torque_mean"] = np.concatenate([np.zeros((1, n)), np.array(out["torque_mean"])])
    held = motor_log.reshape(-1, dec, n).mean(axis=1)                 # mean over [t_k, t_k+1)
    res["torque_held"] = np.concatenate([held, held[-1:]])
    return res


def rmse(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(e))))


@pytest.fixture(scope="module")
def subject() -> SubjectModel:
    return SubjectModel()


@pytest.fixture(scope="module")
def session(subject):
    return simulate_session(subject, 20.0, seed=3, n=3, setting=3)        # gentle human PDs: off the stops


# ---------------------------------------------------------------------------------------
# The model is built from the plant, never typed
# ---------------------------------------------------------------------------------------
def test_model_matrices_come_from_the_plant_and_noise_levels(subject):
    m = PedalFilterModel.from_subject(subject, DT)
    ad, bd = subject.plant.discrete(DT)
    # the human torque enters like the motor torque: same ZOH column; it is a random walk
    np.testing.assert_allclose(m.F[:2, :2], ad, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(m.F[:2, 2], bd[:, 0], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(m.F[2], [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(m.B[:, 0], [bd[0, 0], bd[1, 0], 0.0], rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(m.H, [[1, 0, 0], [0, 0, 1]])
    nz = subject.noise
    q = 2 * math.pi / 16384
    assert m.R[0, 0] == pytest.approx(2e-4 ** 2 + q ** 2 / 12, rel=1e-12)           # noise + quantisation
    assert m.R[1, 1] == pytest.approx(0.1 ** 2 * 2 * 0.5 ** 2, rel=1e-12)           # r^2 (2 sigma_p^2)
    assert m.P0[2, 2] == pytest.approx((0.1 * nz.human_noise_n) ** 2)


def test_process_noise_is_the_exact_integral():
    a = np.array([[0.0, 1.0, 0.0], [-200.0, -40.0, 20.0], [0.0, 0.0, 0.0]])
    qc = np.diag([0.0, 0.0, 10.0])
    dt = 0.01
    qd = discretize_process_noise(a, qc, dt)
    ref, _ = scipy.integrate.quad_vec(lambda s: scipy.linalg.expm(a * s) @ qc @ scipy.linalg.expm(a * s).T,
                                      0.0, dt, epsabs=1e-16, epsrel=1e-12)
    np.testing.assert_allclose(qd, ref, rtol=1e-8, atol=1e-16)
    assert qd[2, 2] == pytest.approx(10.0 * dt, rel=1e-12)                           # random walk: q dt


def test_fractional_delay_zoh_matches_fine_simulation():
    """x[k+1] = Ad x + G0 u[k-d] + G1 u[k-d-1] equals the 1 ms simulation of the delayed ODE."""
    bio = SOPDT(gain_n=15.0, natural_frequency_rad_s=9.0, damping_ratio=0.6, delay_s=0.193)
    a, b, c = bio.state_space()
    ad, d, g0, g1 = delayed_zoh(a, b, 0.01, bio.delay_s)
    assert d == 19
    rng = np.random.default_rng(0)
    u = rng.integers(-2, 3, 300).astype(float)                       # held over 10 ms intervals
    x = np.zeros(2)
    coarse = [0.0]
    for k in range(u.size):
        x = ad @ x + g0[:, 0] * (u[k - d] if k >= d else 0.0) + g1[:, 0] * (u[k - d - 1] if k >= d + 1 else 0.0)
        coarse.append(x[0])
    fine = bio.simulate(np.repeat(u, 10), 1e-3)                      # 1 ms ZOH, 193-sample delay
    np.testing.assert_allclose(np.array(coarse[:-1]), fine[::10], atol=1e-9)


# ---------------------------------------------------------------------------------------
# Batched filter == filterpy
# ---------------------------------------------------------------------------------------
def _filterpy_run(model, x0, us, zs):
    kf = model.filterpy(x0)
    xs, stds, lls = [], [], []
    for u, z in zip(us, zs):
        kf.predict(u=np.array([[u]]))
        kf.update(z.reshape(-1, 1))
        xs.append(kf.x[:, 0].copy())
        stds.append(np.sqrt(np.diag(kf.P)))
        lls.append(kf.log_likelihood)
    return np.array(xs), np.array(stds), np.array(lls)


@pytest.mark.parametrize("config", [FilterConfig(), FilterConfig(use_pressure=False),
                                    FilterConfig(pressure_bias=True, human_torque_intensity_nm2_per_s=3.0)],
                         ids=["fused", "encoder-only", "pressure-bias"])
def test_batched_filter_agrees_with_filterpy(subject, session, config):
    model = PedalFilterModel.from_subject(subject, DT, config)
    est = KalmanEstimator(subject, DT, config)
    n_t, n = session["angle_meas"].shape
    lo, hi = subject.plant.angle_limits_rad
    assert lo + 0.1 < session["angle"].min() and session["angle"].max() < hi - 0.1   # stops not reached
    est.reset(n)
    est.reset_envs(np.ones(n, bool), session["angle_meas"][0])
    # episode 1 restarts at sample 700 (a partial reset must leave the others untouched)
    restart = 700
    out = np.empty((n_t - 1, n, 3))
    stds = np.empty((n_t - 1, n, model.dim_x))
    lls = np.empty((n_t - 1, n))
    for k in range(1, n_t):
        if k == restart:
            mask = np.array([False, True, False])
            est.reset_envs(mask, session["angle_meas"][k - 1])
        a, v, h = est.update(session["angle_meas"][k], session["torque_mean"][k], session["dp_meas"][k])
        out[k - 1] = np.stack([a, v, h], axis=1)
        stds[k - 1] = est.std()
        lls[k - 1] = est.filter.log_likelihood
    worst = 0.0
    for e in range(n):
        start = restart if e == 1 else 1
        x0 = model.initial_state(session["angle_meas"][start - 1, e:e + 1])[0]
        zs = model.measurement(session["angle_meas"][start:, e], session["dp_meas"][start:, e])
        xs, sd, ll = _filterpy_run(model, x0, session["torque_mean"][start:, e], zs)
        worst = max(worst, float(np.max(np.abs(out[start - 1:, e] - xs[:, :3]))))
        np.testing.assert_allclose(stds[start - 1:, e], sd, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(lls[start - 1:, e], ll, rtol=1e-9, atol=1e-9)
    assert worst <= 1e-9, worst


def test_steady_gain_equals_dare_solution(subject):
    model = PedalFilterModel.from_subject(subject, DT)
    sched = GainSchedule(model)
    sched.extend(10_000)
    assert sched.steady_age is not None and sched.steady_age < 1000
    p = scipy.linalg.solve_discrete_are(model.F.T, model.H.T, model.Q, model.R)     # prior covariance
    k = p @ model.H.T @ np.linalg.inv(model.H @ p @ model.H.T + model.R)
    np.testing.assert_allclose(sched.K[-1], k, rtol=1e-7, atol=1e-12)


def test_shared_schedule_grown_in_steps_equals_one_grown_at_once(subject):
    """Filters of one model share one table; rows appended in many small extensions equal a table grown at once
    (the MMAE filters' pressure-bias states never reach a steady gain, so their tables keep growing)."""
    from submodels.estimation.mmae import biofeedback_filter_model

    model = biofeedback_filter_model(subject.biofeedback, subject.noise, DT, 40, True)
    a, b = BatchedKalmanFilter(model), BatchedKalmanFilter(model)
    assert a.schedule is b.schedule
    longer = biofeedback_filter_model(subject.biofeedback, subject.noise, DT, 41, True)   # another B only
    assert BatchedKalmanFilter(longer).schedule is a.schedule
    no_bias = biofeedback_filter_model(subject.biofeedback, subject.noise, DT, 40, False)
    assert BatchedKalmanFilter(no_bias).schedule is not a.schedule
    stepped = GainSchedule(model)
    for age in range(1, 700, 7):
        stepped.extend(age)
    at_once = GainSchedule(model)
    at_once.extend(len(stepped.K) - 1)
    assert stepped.steady_age is None and len(stepped.K) == len(at_once.K) > 700
    for name in ("P_prior", "P_post", "S", "K", "S_inv", "log_det_2pi_S"):
        np.testing.assert_array_equal(getattr(stepped, name), getattr(at_once, name), err_msg=name)
    s = at_once.S[1:, 0, 0]
    np.testing.assert_allclose(at_once.S_inv[1:, 0, 0], 1.0 / s, rtol=1e-14)
    np.testing.assert_allclose(at_once.log_det_2pi_S[1:], np.log(2 * np.pi * s), rtol=1e-14)
    assert np.isnan(at_once.S_inv[0]).all() and np.isnan(at_once.log_det_2pi_S[0])



def test_make_estimator_builds_kalman_and_resets_per_episode(subject):
    assert "kalman" in ESTIMATORS
    est = make_estimator("kalman", subject, DT, 4)
    assert isinstance(est, KalmanEstimator)
    est.reset_envs(np.ones(4, bool), np.zeros(4))
    for _ in range(50):
        est.update(np.full(4, 0.01), np.full(4, 1.0), np.full(4, 3.0))
    before = est.filter.x.copy()
    est.reset_envs(np.array([False, False, True, False]), np.full(4, 0.2))
    np.testing.assert_array_equal(est.filter.x[[0, 1, 3]], before[[0, 1, 3]])
    np.testing.assert_allclose(est.filter.x[2], [0.2, 0.0, 0.0])
    assert est.filter.age.tolist() == [50, 50, 0, 50]


# ---------------------------------------------------------------------------------------
# Better than the raw signals on simulated data
# ---------------------------------------------------------------------------------------
def test_filter_beats_finite_difference_and_raw_pressure(subject, session):
    n_t, n = session["angle_meas"].shape
    kf = KalmanEstimator(subject, DT)
    fd = FiniteDifferenceEstimator(DT, subject.lever_arm_m)
    kf.reset(n)
    fd.reset(n)
    kf.reset_envs(np.ones(n, bool), session["angle_meas"][0])
    fd.reset_envs(np.ones(n, bool), session["angle_meas"][0])
    res = {"kf": [], "fd": []}
    for k in range(1, n_t):
        args = (session["angle_meas"][k], session["torque_mean"][k], session["dp_meas"][k])
        res["kf"].append(np.stack(kf.update(*args)))
        res["fd"].append(np.stack(fd.update(*args)))
    kf_x, fd_x = np.array(res["kf"]), np.array(res["fd"])
    skip = 20                                                          # 0.2 s of start-up
    vel, tau = session["velocity"][1:][skip:], session["human_torque"][1:][skip:]
    vel_kf, vel_fd = rmse(kf_x[skip:, 1] - vel), rmse(fd_x[skip:, 1] - vel)
    tau_kf, tau_raw = rmse(kf_x[skip:, 2] - tau), rmse(fd_x[skip:, 2] - tau)
    assert vel_kf < 0.5 * vel_fd, (vel_kf, vel_fd)
    assert tau_kf < tau_raw, (tau_kf, tau_raw)
    # the angle estimate is no worse than the encoder
    assert rmse(kf_x[skip:, 0] - session["angle"][1:][skip:]) <= rmse(fd_x[skip:, 0] - session["angle"][1:][skip:])


def test_stop_projection_keeps_the_estimate_on_the_pedal(subject):
    """Held at a stop by a sustained push, the linear model alone runs through the stop."""
    v = np.concatenate([np.zeros(100), np.full(1200, 2.0), np.zeros(700)])            # per 10 ms
    sim = simulate_session(subject, 20.0, seed=9, n=1, setting=1, indicator=np.repeat(v, 10))
    hi = subject.plant.angle_limits_rad[1]
    assert np.mean(sim["angle"] >= hi - 1e-9) > 0.05                                # about 1 s at the stop
    out = {}
    for stops in (True, False):
        est = KalmanEstimator(subject, DT, FilterConfig(apply_stops=stops))
        est.reset_envs(np.ones(1, bool), sim["angle_meas"][0])
        x = np.array([np.stack(est.update(sim["angle_meas"][k], sim["torque_mean"][k], sim["dp_meas"][k]))
                      for k in range(1, sim["angle"].shape[0])])[:, :, 0]
        out[stops] = (rmse(x[:, 0] - sim["angle"][1:, 0]), rmse(x[:, 1] - sim["velocity"][1:, 0]))
        if stops:
            assert np.all(x[:, 0] <= hi + 5 * math.sqrt(PedalFilterModel.from_subject(subject, DT).R[0, 0]))
    assert out[True][0] < 0.5 * out[False][0] and out[True][1] < 0.5 * out[False][1], out


def test_smoother_improves_on_filter(subject, session):
    model = PedalFilterModel.from_subject(subject, DT)
    tr = filter_log(model, session["angle_meas"][:, 0], session["torque_mean"][:, 0], session["dp_meas"][:, 0])
    sm = tr.smooth()
    vel = session["velocity"][:, 0]
    tau = session["human_torque"][:, 0]
    assert rmse(sm.x[20:, 1] - vel[20:]) < rmse(tr.x_post[20:, 1] - vel[20:])
    assert rmse(sm.x[20:, 2] - tau[20:]) < rmse(tr.x_post[20:, 2] - tau[20:])
    assert np.all(sm.std() <= tr.std() + 1e-12)
    np.testing.assert_allclose(sm.x[-1], tr.x_post[-1])


# ---------------------------------------------------------------------------------------
# RTS smoother
# ---------------------------------------------------------------------------------------
def test_rts_matches_filterpy_without_input(subject, session):
    model = PedalFilterModel.from_subject(subject, DT)
    n_t = 400
    zero = np.zeros(n_t)
    tr = filter_log(model, session["angle_meas"][:n_t, 0], zero, session["dp_meas"][:n_t, 0])
    xs, ps = rts_smooth(model.F, tr.x_prior, tr.P_prior, tr.x_post, tr.P_post)
    fx, fp, _, _ = rts_smoother(tr.x_post.copy(), tr.P_post.copy(), [model.F] * n_t, [model.Q] * n_t)
    np.testing.assert_allclose(xs, fx, rtol=1e-9, atol=1e-11)
    np.testing.assert_allclose(ps, fp, rtol=1e-7, atol=1e-15)


def test_rts_with_inputs_is_the_batch_least_squares_estimate(subject):
    """With inputs (which filterpy's smoother ignores), RTS equals the MAP of the whole log."""
    cfg = FilterConfig(human_torque_intensity_nm2_per_s=50.0)
    model = PedalFilterModel.from_subject(subject, DT, cfg)
    rng = np.random.default_rng(5)
    n_t = 25
    u = rng.normal(0.0, 2.0, n_t)
    z = np.column_stack([np.cumsum(rng.normal(0, 1e-3, n_t)), rng.normal(0.0, 0.3, n_t) / 0.1])
    tr = filter_log(model, z[:, 0], u, z[:, 1])
    xs, _ = rts_smooth(model.F, tr.x_prior, tr.P_prior, tr.x_post, tr.P_post)
    nx = model.dim_x
    x0 = model.initial_state(z[:1, 0])[0]
    rows, rhs = [], []

    def block(mat_inv_sqrt, cols, target):
        r = np.zeros((mat_inv_sqrt.shape[0], n_t * nx))
        for j, m in cols:
            r[:, j * nx:(j + 1) * nx] = mat_inv_sqrt @ m
        rows.append(r)
        rhs.append(mat_inv_sqrt @ target)

    w0 = np.linalg.inv(np.linalg.cholesky(model.P0))
    wq = np.linalg.inv(np.linalg.cholesky(model.Q))
    wr = np.linalg.inv(np.linalg.cholesky(model.R))
    block(w0, [(0, np.eye(nx))], x0)                                   # prior on x_0
    for k in range(1, n_t):
        block(wq, [(k, np.eye(nx)), (k - 1, -model.F)], model.B[:, 0] * u[k])   # x_k - F x_k-1 - B u_k
        zk = model.measurement(z[k:k + 1, 0], z[k:k + 1, 1])[0]
        block(wr, [(k, model.H)], zk)                                  # z_k - H x_k
    sol, *_ = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)
    np.testing.assert_allclose(xs, sol.reshape(n_t, nx), rtol=1e-6, atol=1e-8)


def test_intensity_recovered_by_maximum_likelihood(subject):
    """Data generated by the filter's own model: the ML random-walk intensity recovers the truth."""
    q_true = 4.0
    model = PedalFilterModel.from_subject(subject, DT, FilterConfig(human_torque_intensity_nm2_per_s=q_true))
    rng = np.random.default_rng(11)
    n_t = 3000
    chol_q = np.linalg.cholesky(model.Q)
    x = np.zeros(3)
    u = 2.0 * np.sin(np.arange(n_t) * 0.05)
    angle, dp = np.zeros(n_t), np.zeros(n_t)
    for k in range(n_t):
        if k:
            x = model.F @ x + model.B[:, 0] * u[k] + chol_q @ rng.standard_normal(3)
        zk = model.H @ x + np.sqrt(np.diag(model.R)) * rng.standard_normal(2)
        angle[k], dp[k] = zk[0], zk[1] / subject.lever_arm_m
    q_hat = fit_human_torque_intensity(subject, DT, angle, u, dp, FilterConfig(apply_stops=False))
    assert q_hat == pytest.approx(q_true, rel=0.25)


# ---------------------------------------------------------------------------------------
# Multiple-model estimation
# ---------------------------------------------------------------------------------------
BANK = (FOPDT(gain_n=8.0, time_constant_s=0.12, delay_s=0.25),
        FOPDT(gain_n=20.0, time_constant_s=0.09, delay_s=0.19),
        SOPDT(gain_n=30.0, natural_frequency_rad_s=12.0, damping_ratio=0.8, delay_s=0.15))


def _bio_session(model, seconds, seed, noise=SensorNoise()):
    rng = np.random.default_rng(seed)
    n = int(seconds / DT)
    v = np.repeat(rng.integers(-2, 3, n // 50 + 1), 50)[:n].astype(float)
    dp = model.simulate(np.repeat(v, 10), 1e-3)[::10]
    a_h = math.exp(-DT / noise.human_noise_time_constant_s)
    h = np.zeros(n)
    for k in range(1, n):
        h[k] = a_h * h[k - 1] + noise.human_noise_n * math.sqrt(1 - a_h ** 2) * rng.standard_normal()
    return v, dp + h + math.sqrt(2) * noise.pressure_noise_n * rng.standard_normal(n)


def test_mmae_agrees_with_filterpy_bank():
    noise = SensorNoise()
    v, dp = _bio_session(BANK[1], 6.0, seed=1)
    mm = BatchedMMAE(BANK, noise, DT, floor=0.0)
    mm.reset(1)
    fms = [biofeedback_filter_model(b, noise, DT, mm.window) for b in BANK]
    filters = [fm.filterpy(np.zeros(fm.dim_x)) for fm in fms]
    bank = MMAEFilterBank(filters, np.full(3, 1 / 3), dim_x=fms[0].dim_x)
    window = np.zeros((mm.window, 1))
    worst = 0.0
    for k in range(1, v.size):
        ours = mm.update(v[k - 1:k], dp[k:k + 1])[0]
        window[1:] = window[:-1].copy()
        window[0, 0] = v[k - 1]
        bank.predict(window)
        bank.update(np.array([[dp[k]]]))
        worst = max(worst, float(np.max(np.abs(ours - bank.p))))
        for f, ref in zip(mm.filters, filters):
            np.testing.assert_allclose(f.x[0], ref.x[:, 0], rtol=1e-9, atol=1e-9)
    assert worst <= 1e-9


def test_mmae_finds_the_true_model_and_the_floor_lets_it_switch():
    noise = SensorNoise()
    v1, dp1 = _bio_session(BANK[0], 15.0, seed=2)
    v2, dp2 = _bio_session(BANK[2], 15.0, seed=3)
    # identification: each half alone picks its model
    p1 = model_probabilities(BANK, v1, dp1, DT, noise)
    assert p1.probabilities[-1, 0] > 0.95 and np.all(p1.most_probable[-300:] == 0)
    # a switch of the subject's response mid-session: with the floor the new model takes over
    v = np.concatenate([v1, v2])
    dp = np.concatenate([dp1, dp2])
    with_floor = model_probabilities(BANK, v, dp, DT, noise, floor=1e-3)
    assert with_floor.probabilities.min() >= 1e-3 - 1e-12
    after = with_floor.most_probable[v1.size:]
    first = int(np.argmax(after == 2))
    assert after[first:].tolist().count(2) > 0.95 * after[first:].size
    no_floor = model_probabilities(BANK, v, dp, DT, noise, floor=0.0)
    first_nf = int(np.argmax(no_floor.most_probable[v1.size:] == 2))
    assert first <= first_nf
    np.testing.assert_allclose(with_floor.probabilities.sum(axis=1), 1.0, atol=1e-12)


def test_mmae_online_is_batched_per_episode():
    noise = SensorNoise()
    v, dp = _bio_session(BANK[1], 3.0, seed=4)
    mm = BatchedMMAE(BANK, noise, DT)
    mm.reset(2)
    for k in range(1, v.size):
        mm.update(np.array([v[k - 1], 0.0]), np.array([dp[k], 0.0]))
    ref = model_probabilities(BANK, v, dp, DT, noise)
    np.testing.assert_allclose(mm.probabilities[0], ref.probabilities[-1], rtol=1e-12)
    mm.reset_envs(np.array([True, False]))
    np.testing.assert_allclose(mm.probabilities[0], 1 / 3)


# ---------------------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------------------
def test_bad_configuration_names_the_field():
    with pytest.raises(ConfigError, match="human_torque_intensity_nm2_per_s"):
        FilterConfig(human_torque_intensity_nm2_per_s=-1.0)
    with pytest.raises(ConfigError, match="pressure_bias"):
        FilterConfig(use_pressure=False, pressure_bias=True)
    with pytest.raises(ConfigError, match="unknown filter option"):
        FilterConfig.from_dict({"q": 1})
    with pytest.raises(ConfigError, match="floor"):
        BatchedMMAE(BANK, SensorNoise(), DT, floor=0.5)
    with pytest.raises(InputError, match="equal-length"):
        filter_log(PedalFilterModel.from_subject(SubjectModel(), DT), np.zeros(5), np.zeros(4), np.zeros(5))


# ---------------------------------------------------------------------------------------
# workbench filter
# ---------------------------------------------------------------------------------------
def _write_recording(path, sim, e=0):
    n_t = sim["angle_meas"].shape[0]
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["time_s", "ref_angle_deg", "pedal_angle_deg", "motor_torque_nm", "front_pressure_n",
                    "back_pressure_n", "vr_indicator"])
        for k in range(n_t):
            dp = sim["dp_meas"][k, e]
            w.writerow([f"{k * DT:.2f}", f"{math.degrees(sim['ref'][k, e]):.6f}",
                        repr(math.degrees(float(sim["angle_meas"][k, e]))), repr(float(sim["torque_held"][k, e])),
                        repr(float(20.0 + dp / 2)), repr(float(20.0 - dp / 2)), int(sim["indicator"][k, e])])


def test_workbench_filter_writes_estimates(tmp_path, subject, session):
    from workbench.cli import main

    rec = tmp_path / "rec.csv"
    _write_recording(rec, session)
    model = tmp_path / "model.json"
    subject.save(model)
    out = tmp_path / "est.csv"
    assert main(["filter", str(rec), "--model", str(model), "--out", str(out)]) == 0
    data = np.genfromtxt(out, delimiter=",", names=True)
    assert data.dtype.names == ("time_s", "angle_deg", "velocity_deg_s", "human_torque_nm", "angle_std_deg",
                                "velocity_std_deg_s", "human_torque_std_nm")
    # equal to the filter on the same signals (angle, torque held from the previous sample, dp)
    tr = filter_log(PedalFilterModel.from_subject(subject, DT), np.radians(np.degrees(session["angle_meas"][:, 0])),
                    np.concatenate([[0.0], session["torque_held"][:-1, 0]]), session["dp_meas"][:, 0])
    np.testing.assert_allclose(data["velocity_deg_s"], np.degrees(tr.x_post[:, 1]), rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(data["human_torque_std_nm"], tr.std()[:, 2], rtol=1e-6)
    assert rmse(np.radians(data["velocity_deg_s"][20:]) - session["velocity"][20:, 0]) < 0.05
    smooth = tmp_path / "smooth.csv"
    assert main(["filter", str(rec), "--model", str(model), "--out", str(smooth), "--smooth"]) == 0
    sm = np.genfromtxt(smooth, delimiter=",", names=True)
    assert rmse(np.radians(sm["velocity_deg_s"][20:]) - session["velocity"][20:, 0]) < \
        rmse(np.radians(data["velocity_deg_s"][20:]) - session["velocity"][20:, 0])


def test_workbench_filter_bad_input_writes_nothing(tmp_path, subject, capsys):
    from workbench.cli import main

    rec = tmp_path / "rec.csv"
    rec.write_text("time_s,pedal_angle_deg,motor_torque_nm,front_pressure_n,back_pressure_n\n"
                   "0.00,0,0,20,20\n0.01,abc,0,20,20\n")
    model = tmp_path / "model.json"
    subject.save(model)
    out = tmp_path / "est.csv"
    assert main(["filter", str(rec), "--model", str(model), "--out", str(out)]) == exit_codes.BAD_INPUT
    err = capsys.readouterr().err
    assert "rec.csv" in err and "line 3" in err and "pedal_angle_deg" in err
    assert not out.exists()
    assert main(["filter", str(rec), "--model", str(tmp_path / "none.json"), "--out", str(out)]) == exit_codes.BAD_INPUT
    assert "none.json" in capsys.readouterr().err
