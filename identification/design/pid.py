"""Machine PID design on the identified pedal: the closed loop in CasADi and its IPOPT problem.

See :mod:`identification.design` for the formulation.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from identification.design.metrics import (
    ExerciseSpec,
)
from submodels.controllers import PIDGains
from submodels.errors import ConfigError
from submodels.plant import PedalParams


# ---------------------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DesignSpec:
    """What the bank must satisfy and how it spreads (SI units).

    Attributes
    ----------
    bank_size : int
        Number N of machine PID sub-controllers.
    phase_margin_min_deg : float
        Minimum phase margin of every machine loop [deg].
    overshoot_max_percent : float
        Maximum unit-step overshoot of every machine loop [%].
    gentle_torque_fraction : float
        Peak-torque budget of the gentlest member as a fraction of the exercise torque.
    stiff_torque_fraction : float or None
        Budget of the stiffest member as a fraction of the exercise torque (budgets spread
        geometrically from the gentle one); None: the stiffest member is bounded by the margins
        and the motor limit only, and the others spread geometrically from the gentle fraction
        up to the exercise torque.
    torque_budgets_nm : tuple of float or None
        Explicit budgets, gentle to stiff [N m]; overrides the two fractions and ``bank_size``.
    human_levels : tuple of int
        Indicator level ``|v|`` of each human PD, most intense first.
    human_torque_fractions : (float, float)
        Target effective human torque (steady PD drive) of the least and the most intense PD,
        as fractions of the exercise torque.
    human_torque_range_nm : (float, float) or None
        The same target range in N m (overrides the fractions).
    human_derivative_time_s : float
        ``T_d = Kd / Kp`` of the human PDs [s] (the paper's presets: 0.0067 s and 0.02 s).
    integral_time_max_s : float
        Upper bound on the integral time ``Ti = Kp / Ki`` [s], so every member keeps integral
        action against steady torques (gravity, the subject's push); 10 s is the paper's presets'.
    step_horizon_s : float
        Length of the unit-step response the overshoot constraint is imposed on [s].
    dense_constraint_s : float
        Impose the torque and overshoot constraints on every servo sample of the first
        ``dense_constraint_s`` (the fast transients) [s] ...
    constraint_stride : int
        ... and on every ``stride``-th sample after that.
    max_gains : (float, float, float)
        Upper bounds on ``(Kp, Ki, Kd)`` [N m/rad, N m/(rad s), N m s/rad].
    smooth_max_sharpness : float
        ``beta`` of the log-sum-exp that stands for the peak torque (relative to the budget) and
        the peak step response; the constraint is conservative by at most ``log(n) / beta`` of
        the bound (about 1 % at the default).
    """

    bank_size: int = 3
    phase_margin_min_deg: float = 45.0
    overshoot_max_percent: float = 10.0
    gentle_torque_fraction: float = 0.5
    stiff_torque_fraction: float | None = None
    torque_budgets_nm: tuple[float, ...] | None = None
    human_levels: tuple[int, ...] = (2, 1)
    human_torque_fractions: tuple[float, float] = (0.5, 1.5)
    human_torque_range_nm: tuple[float, float] | None = None
    human_derivative_time_s: float = 0.01
    integral_time_max_s: float = 10.0
    step_horizon_s: float = 4.0
    dense_constraint_s: float = 0.3
    constraint_stride: int = 10
    max_gains: tuple[float, float, float] = (3000.0, 20000.0, 200.0)
    smooth_max_sharpness: float = 1000.0

    def __post_init__(self) -> None:
        def num(name, v, lo=0.0, strict=True):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or \
                    (v <= lo if strict else v < lo):
                raise ConfigError(f"must be a finite number {'>' if strict else '>='} {lo:g}, got {v!r}",
                                  column=f"design.{name}")

        if isinstance(self.bank_size, bool) or not isinstance(self.bank_size, int) or self.bank_size < 1:
            raise ConfigError(f"must be an integer >= 1, got {self.bank_size!r}", column="design.bank_size")
        num("phase_margin_min_deg", self.phase_margin_min_deg)
        if self.phase_margin_min_deg >= 90:
            raise ConfigError("must be < 90 deg", column="design.phase_margin_min_deg")
        num("overshoot_max_percent", self.overshoot_max_percent, strict=False)
        num("gentle_torque_fraction", self.gentle_torque_fraction)
        if self.stiff_torque_fraction is not None:
            num("stiff_torque_fraction", self.stiff_torque_fraction)
            if self.stiff_torque_fraction < self.gentle_torque_fraction:
                raise ConfigError("must be >= gentle_torque_fraction", column="design.stiff_torque_fraction")
        if self.torque_budgets_nm is not None:
            if len(self.torque_budgets_nm) < 1:
                raise ConfigError("needs at least one budget", column="design.torque_budgets_nm")
            for i, b in enumerate(self.torque_budgets_nm):
                num(f"torque_budgets_nm[{i}]", b)
        if len(self.human_levels) < 1 or any(isinstance(v, bool) or not isinstance(v, int) or v < 1
                                             for v in self.human_levels):
            raise ConfigError("must be indicator levels >= 1, most intense first", column="design.human_levels")
        for name in ("human_torque_fractions", "human_torque_range_nm"):
            pair = getattr(self, name)
            if pair is None:
                continue
            if len(pair) != 2:
                raise ConfigError("must be (low, high)", column=f"design.{name}")
            for i, v in enumerate(pair):
                num(f"{name}[{i}]", v)
            if pair[0] > pair[1]:
                raise ConfigError("low must be <= high", column=f"design.{name}")
        num("human_derivative_time_s", self.human_derivative_time_s, strict=False)
        num("step_horizon_s", self.step_horizon_s)
        num("dense_constraint_s", self.dense_constraint_s)
        num("integral_time_max_s", self.integral_time_max_s)
        num("smooth_max_sharpness", self.smooth_max_sharpness)
        if isinstance(self.constraint_stride, bool) or not isinstance(self.constraint_stride, int) \
                or self.constraint_stride < 1:
            raise ConfigError("must be an integer >= 1", column="design.constraint_stride")
        for i, v in enumerate(self.max_gains):
            num(f"max_gains[{i}]", v)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        for k, v in d.items():
            if isinstance(v, tuple):
                d[k] = list(v)
        return d


# ---------------------------------------------------------------------------------------
# The closed loop in CasADi
# ---------------------------------------------------------------------------------------
def _closed_loop_step(plant: PedalParams, spec: ExerciseSpec) -> ca.Function:
    """One servo sample of pedal + discrete PID (ControllerBank's equations), symbolic in the gains.

    Inputs ``x = [theta, omega, d, z, e_prev]``, ``r`` (reference), ``p = [Kp, Ki, Kd]``;
    outputs ``x_next`` and ``y = [e, u]``.
    """
    ad, bd = plant.discrete(spec.dt_s)
    tf, dt = spec.derivative_time_constant_s, spec.dt_s
    a_f, c_f = tf / (tf + dt), 1.0 / (tf + dt)
    x = ca.SX.sym("x", 5)
    r = ca.SX.sym("r")
    p = ca.SX.sym("p", 3)
    theta, omega, d, z, e_prev = (x[i] for i in range(5))
    e = r - theta                                         # e = r - theta
    d_new = a_f * d + c_f * (e - e_prev)                  # d = a d + c (e - e_prev)
    u = p[0] * e + p[1] * z + p[2] * d_new                # u = Kp e + Ki z + Kd d
    theta_n = ad[0, 0] * theta + ad[0, 1] * omega + bd[0, 0] * u
    omega_n = ad[1, 0] * theta + ad[1, 1] * omega + bd[1, 0] * u
    x_next = ca.vertcat(theta_n, omega_n, d_new, z + dt * e, e)
    return ca.Function("pid_pedal_step", [x, r, p], [x_next, ca.vertcat(e, u)], ["x", "r", "p"], ["x_next", "y"])


def _closed_loop_matrices(plant: PedalParams, spec: ExerciseSpec) -> ca.Function:
    """``(A, B, C, D)`` of the closed loop ``x+ = A x + B r``, ``[e, u] = C x + D r`` in the gains ``p``.

    Exact Jacobians of :func:`_closed_loop_step` (the loop is linear in ``x`` and ``r``).
    """
    step = _closed_loop_step(plant, spec)
    x = ca.SX.sym("x", 5)
    r = ca.SX.sym("r")
    p = ca.SX.sym("p", 3)
    xn, y = step(x, r, p)
    return ca.Function("closed_loop", [p], [ca.jacobian(xn, x), ca.jacobian(xn, r), ca.jacobian(y, x),
                                            ca.jacobian(y, r)], ["p"], ["A", "B", "C", "D"])


def _matpow(a, n: int):
    """``a^n`` by repeated squaring (CasADi or numpy matrices)."""
    result, base = None, a
    while n:
        if n & 1:
            result = base if result is None else result @ base
        n >>= 1
        if n:
            base = base @ base
    return result if result is not None else ca.MX.eye(a.shape[0])


def _complex_solve(a_re, a_im, b_re, b_im):
    """Solve ``(a_re + j a_im) x = b_re + j b_im`` in real block form."""
    m = ca.vertcat(ca.horzcat(a_re, -a_im), ca.horzcat(a_im, a_re))
    x = ca.solve(m, ca.vertcat(b_re, b_im))
    n = a_re.shape[0]
    return x[:n], x[n:]


def _sampled_free_response(a, z0, samples: np.ndarray):
    """``C``-less free response ``A^k z0`` at the sorted sample indices ``samples`` (columns)."""
    cols = []
    k_prev = 0
    z = z0
    # group equal gaps so that each gap's power is formed once
    powers: dict[int, Any] = {}
    for k in samples:
        gap = int(k) - k_prev
        if gap:
            if gap not in powers:
                powers[gap] = _matpow(a, gap)
            z = powers[gap] @ z
        cols.append(z)
        k_prev = int(k)
    return ca.horzcat(*cols)


def closed_loop_expressions(plant: PedalParams, spec: ExerciseSpec, p, torque_samples: np.ndarray,
                            step_samples: np.ndarray) -> dict[str, Any]:
    """Exact trajectory ISE, torque samples and unit-step samples of the closed loop, symbolic in ``p``.

    With ``r_k = A sin(W k dt) = A Im(w^k)``, ``w = e^{j W dt}``, the state is the phasor response plus
    a free transient, ``x_k = Im(X w^k) + A^k h`` with ``X = (w I - A)^-1 B A``, ``h = -Im(X)`` (start at
    rest). Hence, with ``E = C_e X + D_e A``::

        sum_k e_k^2 = N |E|^2 / 2 - Re(E^2 sum_k w^2k) / 2            phasor part
                      + 2 Im(E C_e (I - w A)^-1 (I - w^N A^N) h)       cross term
                      + h' (W - A'^N W A^N) h,   W = A' W A + C_e' C_e  transient (Lyapunov)

    which is the ISE of the simulated loop to rounding (tested). Torque and step samples use
    ``A^k`` at the requested indices only.

    Returns
    -------
    dict with ``ise`` [rad^2 s], ``torque`` (samples [N m]), ``torque_amplitude`` (steady [N m]),
    ``step_angle`` (unit-step samples).
    """
    a, b, c, d = _closed_loop_matrices(plant, spec)(p)
    n = spec.n_samples
    om = spec.omega_rad_s * spec.dt_s
    amp = spec.amplitude_rad
    w = complex(math.cos(om), math.sin(om))
    eye = ca.MX.eye(5)
    x_re, x_im = _complex_solve(w.real * eye - a, w.imag * eye, b * amp, ca.MX.zeros(5, 1))
    c_e, d_e, c_u, d_u = c[0, :], d[0], c[1, :], d[1]
    e_re, e_im = c_e @ x_re + d_e * amp, c_e @ x_im                    # E = Ce X + De A
    u_re, u_im = c_u @ x_re + d_u * amp, c_u @ x_im                    # U = Cu X + Du A
    h = -x_im                                                          # x_0 = 0
    g2 = (1 - w ** (2 * n)) / (1 - w ** 2)                             # sum_k w^2k
    s1 = n * (e_re ** 2 + e_im ** 2) / 2 - ((e_re ** 2 - e_im ** 2) * g2.real - 2 * e_re * e_im * g2.imag) / 2
    a_n = _matpow(a, n)
    w_n = w ** n
    q = a_n @ h
    m_re, m_im = _complex_solve(eye - w.real * a, -w.imag * a, h - w_n.real * q, -w_n.imag * q)
    cm_re, cm_im = c_e @ m_re, c_e @ m_im
    s2 = e_re * cm_im + e_im * cm_re                                   # Im(E c)
    lyap = ca.MX.eye(25) - ca.kron(a.T, a.T)
    w_mat = ca.reshape(ca.solve(lyap, ca.vec(c_e.T @ c_e)), 5, 5)      # W = A' W A + Ce' Ce
    s3 = h.T @ (w_mat - a_n.T @ w_mat @ a_n) @ h
    ise = spec.dt_s * (s1 + 2 * s2 + s3)
    # torque samples u_k = Im(U w^k) + Cu A^k h
    ks = np.asarray(torque_samples, dtype=np.int64)
    phase = np.exp(1j * om * ks)
    free = c_u @ _sampled_free_response(a, h, ks)
    torque = free.T + (u_re * phase.imag + u_im * phase.real)          # Im(U w^k)
    # unit step: x_k = x_ss + A^k (0 - x_ss), theta = 1 - e
    x_ss = ca.solve(eye - a, b)
    e_ss = c_e @ x_ss + d_e
    ks_st = np.asarray(step_samples, dtype=np.int64)
    e_step = e_ss + c_e @ _sampled_free_response(a, -x_ss, ks_st)
    return {"ise": ise, "torque": torque, "torque_amplitude": ca.sqrt(u_re ** 2 + u_im ** 2),
            "step_angle": (1.0 - e_step).T}


def _cmul(a, b):
    return (a[0] * b[0] - a[1] * b[1], a[0] * b[1] + a[1] * b[0])


def _cdiv(a, b):
    den = b[0] ** 2 + b[1] ** 2
    return ((a[0] * b[0] + a[1] * b[1]) / den, (a[1] * b[0] - a[0] * b[1]) / den)


def _loop_response(plant: PedalParams, spec: ExerciseSpec, p, theta, lib=ca):
    """``(Re, Im)`` of ``L(e^{j theta}) = C(z) P(z)`` (theta = w dt) for CasADi or numpy (``lib=np``)."""
    ad, bd = plant.discrete(spec.dt_s)
    tf, dt = spec.derivative_time_constant_s, spec.dt_s
    a_f, c_f = tf / (tf + dt), 1.0 / (tf + dt)
    zr, zi = lib.cos(theta), lib.sin(theta)
    # P(z) = [1 0] (zI - Ad)^-1 Bd = ((z - a11) b0 + a01 b1) / ((z - a00)(z - a11) - a01 a10)
    num = ((zr - ad[1, 1]) * bd[0, 0] + ad[0, 1] * bd[1, 0], zi * bd[0, 0])
    den = _cmul((zr - ad[0, 0], zi), (zr - ad[1, 1], zi))
    den = (den[0] - ad[0, 1] * ad[1, 0], den[1])
    pz = _cdiv(num, den)
    # C(z) = Kp + Ki dt / (z - 1) + Kd c (z - 1) / (z - a)
    integ = _cdiv((p[1] * dt, 0 * zr), (zr - 1, zi))
    deriv = _cdiv((p[2] * c_f * (zr - 1), p[2] * c_f * zi), (zr - a_f, zi))
    cz = (p[0] + integ[0] + deriv[0], integ[1] + deriv[1])
    return _cmul(cz, pz)


@dataclass
class _Solution:
    gains: PIDGains
    crossover_rad_s: float
    ise_rad2_s: float
    success: bool
    status: str
    sensitivity_form: bool


def _smooth_max(x, beta: float):
    """Log-sum-exp ``(1/beta) log sum exp(beta x)``: an upper bound on ``max x``, tight to ``log(n)/beta``."""
    m = ca.mmax(x)
    return m + ca.log(ca.sum1(ca.exp(beta * (x - m)))) / beta


def _constraint_samples(n: int, dense: int, stride: int) -> np.ndarray:
    """Every sample of the first ``dense``, then every ``stride``-th (transients are fast, sines slow)."""
    return np.unique(np.concatenate([np.arange(min(dense, n)), np.arange(0, n, stride), [n - 1]]))


def initial_guess(plant: PedalParams, spec: ExerciseSpec, design: DesignSpec, torque_budget_nm: float,
                  n_best: int | None = None) -> PIDGains | list[PIDGains]:
    """Coarse frequency-domain search for a starting point of :func:`optimise_pid`.

    On a log grid of ``(Kp, Kd)`` with the least integral action allowed (``Ki = Kp / Ti_max``),
    the steady-state tracking error and torque follow from ``S(e^{j W dt})`` and ``C S`` at the
    exercise frequency ``W``, the phase margin from the highest gain crossover on a frequency grid.
    Returns the grid point of least steady error with 5 deg of margin to spare and 10 % of
    torque budget to spare (or the lowest-torque point when none qualifies); with ``n_best``,
    the ``n_best`` best such points.
    """
    kp = np.geomspace(0.2, design.max_gains[0], 60)[:, None]
    kd = np.geomspace(1e-3, design.max_gains[2], 60)[None, :]
    ki = kp / design.integral_time_max_s
    kp, kd = np.broadcast_arrays(kp, kd)
    ki = np.broadcast_to(ki, kp.shape)
    th_w = spec.omega_rad_s * spec.dt_s
    lr, li = _loop_response(plant, spec, (kp, ki, kd), th_w, lib=np)
    l_w = lr + 1j * li
    s_w = 1.0 / (1.0 + l_w)
    err = np.abs(s_w)
    pr, pi = _loop_response(plant, spec, (1.0, 0.0, 0.0), th_w, lib=np)
    c_w = l_w / (pr + 1j * pi)
    torque = spec.amplitude_rad * np.abs(c_w * s_w)
    grid = np.geomspace(spec.omega_rad_s * spec.dt_s / 10, 0.999 * math.pi, 300)
    gr, gi = _loop_response(plant, spec, (kp[..., None], ki[..., None], kd[..., None]), grid, lib=np)
    mag = np.hypot(gr, gi)
    above = mag >= 1.0
    # highest crossover: last grid index with |L| >= 1
    last = np.where(above.any(axis=-1), above.shape[-1] - 1 - np.argmax(above[..., ::-1], axis=-1), -1)
    idx = np.clip(last, 0, grid.size - 1)
    ang = np.angle(np.take_along_axis(gr + 1j * gi, idx[..., None], axis=-1)[..., 0], deg=True)
    pm = 180.0 - np.abs(ang)
    pm = np.where(last >= 0, pm, 180.0)
    # closed-loop stability at the grid point (Nyquist would need the full curve; use poles of T)
    ok = (pm >= design.phase_margin_min_deg + 5.0) & (torque <= 0.9 * min(torque_budget_nm, plant.torque_limit_nm))
    score = np.where(ok, err, np.inf).ravel()
    if not ok.any():
        score = torque.ravel()
    order = np.argsort(score, kind="stable")[: (n_best or 1)]
    picks = [np.unravel_index(j, err.shape) for j in order]
    if n_best:
        return [PIDGains(kp=float(kp[i]), ki=float(ki[i]), kd=float(kd[i])) for i in picks]
    i = picks[0]
    return PIDGains(kp=float(kp[i]), ki=float(ki[i]), kd=float(kd[i]))


class PIDDesignProblem:
    """The ISE problem of one machine bank member, built once and solved for any torque budget.

    Parameters
    ----------
    plant : PedalParams
    spec : ExerciseSpec
    design : DesignSpec
    sensitivity_form : bool
        Impose ``|1 + L| >= 2 sin(PM_min / 2)`` on a frequency grid instead of the crossover form.
    solver_options : dict, optional
        Extra CasADi/IPOPT options.
    """

    def __init__(self, plant: PedalParams, spec: ExerciseSpec, design: DesignSpec, *,
                 sensitivity_form: bool = False, solver_options: dict[str, Any] | None = None):
        self.plant, self.spec, self.design = plant, spec, design
        self.sensitivity_form = bool(sensitivity_form)
        # decision variables: log gains (positive, scaled) and, in the crossover form, log(w_c dt)
        v = ca.MX.sym("v", 3)
        p = ca.exp(v)
        budget = ca.MX.sym("torque_budget_nm")                       # NLP parameter
        n_st = int(round(design.step_horizon_s / spec.dt_s))
        dense = int(round(design.dense_constraint_s / spec.dt_s))
        k_tr = _constraint_samples(spec.n_samples, dense, design.constraint_stride)
        k_st = _constraint_samples(n_st, dense, design.constraint_stride)
        ex = closed_loop_expressions(plant, spec, p, k_tr, k_st)
        #: exact (ISE [rad^2 s], peak sampled torque [N m], peak unit step) at log gains v
        self.evaluate = ca.Function("evaluate", [v], [ex["ise"], ca.mmax(ca.fabs(ex["torque"])),
                                                      ca.mmax(ex["step_angle"])])
        beta = design.smooth_max_sharpness
        g, lbg, ubg = [], [], []
        # peak torque and peak step response as smooth maxima: max <= LSE <= max + log(n) / beta
        u_rel = ex["torque"] / budget
        g.append(_smooth_max(ca.vertcat(u_rel, -u_rel), beta))     # max |u| / budget <= 1
        lbg.append(-np.inf)
        ubg.append(1.0)
        g.append(_smooth_max(ex["step_angle"], beta))              # max theta_step <= 1 + OS
        lbg.append(-np.inf)
        ubg.append(1 + design.overshoot_max_percent / 100.0)
        g.append(v[0] - v[1])                                      # Ti = Kp / Ki <= Ti_max
        lbg.append(-np.inf)
        ubg.append(math.log(design.integral_time_max_s))
        pm = math.radians(design.phase_margin_min_deg)
        if self.sensitivity_form:
            for th in np.geomspace(spec.omega_rad_s * spec.dt_s / 10, 0.999 * math.pi, 300):
                re, im = _loop_response(plant, spec, p, th)
                g.append((1 + re) ** 2 + im ** 2)                  # |1 + L|^2 >= (2 sin(PM/2))^2
                lbg.append((2 * math.sin(pm / 2)) ** 2)
                ubg.append(np.inf)
            variables = v
        else:
            lw = ca.MX.sym("log_theta_c")
            th_c = ca.exp(lw)
            re, im = _loop_response(plant, spec, p, th_c)
            g.append(re ** 2 + im ** 2)                            # |L(w_c)| = 1
            lbg.append(1.0)
            ubg.append(1.0)
            g.append(re)                                           # Re L(w_c) >= -cos(PM_min)
            lbg.append(-math.cos(pm))
            ubg.append(np.inf)
            # w_c is the highest crossover: |L| <= 1 from w_c up to the Nyquist frequency
            for s in np.geomspace(1e-3, 1.0, 80):
                re_i, im_i = _loop_response(plant, spec, p, th_c + (0.999 * math.pi - th_c) * s)
                g.append(re_i ** 2 + im_i ** 2)
                lbg.append(-np.inf)
                ubg.append(1.0)
            variables = ca.vertcat(v, lw)
        # objective: log of the ISE relative to doing nothing (theta = 0: A^2 T / 2)
        self.ise0 = 0.5 * spec.amplitude_rad ** 2 * spec.duration_s
        nlp = {"x": variables, "p": budget, "f": ca.log(ex["ise"] / self.ise0), "g": ca.vertcat(*g)}
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.max_iter": 200, "ipopt.tol": 1e-8,
                "ipopt.acceptable_tol": 1e-6, "ipopt.acceptable_iter": 5,
                "ipopt.hessian_approximation": "limited-memory", "ipopt.sb": "yes"}
        opts.update(solver_options or {})
        self.solver = ca.nlpsol("pid_bank_member", "ipopt", nlp, opts)
        self.lbg, self.ubg = np.array(lbg, dtype=float), np.array(ubg, dtype=float)
        self.lbx = [math.log(1e-2), math.log(1e-3), math.log(1e-4)]
        self.ubx = [math.log(m) for m in design.max_gains]
        if not self.sensitivity_form:
            self.lbx.append(math.log(1e-5))
            self.ubx.append(math.log(0.999 * math.pi))

    def starting_point(self, budget_nm: float, n_candidates: int = 24) -> PIDGains:
        """Best of the :func:`initial_guess` candidates under the exact ISE, torque and step metrics."""
        cands = initial_guess(self.plant, self.spec, self.design, budget_nm, n_best=n_candidates)
        best, best_key = cands[0], None
        os_max = 1 + self.design.overshoot_max_percent / 100.0
        for c in cands:
            ise, tau, peak = (float(x) for x in self.evaluate(np.log([c.kp, c.ki, max(c.kd, 1e-4)])))
            feasible = tau <= 0.97 * budget_nm and peak <= os_max - 0.01 and math.isfinite(ise)
            key = (not feasible, ise if feasible else tau)
            if best_key is None or key < best_key:
                best, best_key = c, key
        return best

    def solve(self, torque_budget_nm: float, initial: PIDGains | None = None) -> _Solution:
        """Minimum-ISE gains with peak trajectory torque at most ``torque_budget_nm`` (and the motor limit)."""
        plant, spec, design = self.plant, self.spec, self.design
        budget = min(float(torque_budget_nm), plant.torque_limit_nm)
        if initial is None:
            initial = self.starting_point(budget)
        x_init = [math.log(max(initial.kp, 1e-2)),
                  math.log(max(initial.ki, initial.kp / design.integral_time_max_s, 1e-3)),
                  math.log(max(initial.kd, 1e-4))]
        if not self.sensitivity_form:
            x_init.append(math.log(_highest_crossover(plant, spec, initial) * spec.dt_s))
        x_init = np.clip(x_init, self.lbx, self.ubx)
        res = self.solver(x0=x_init, p=budget, lbx=self.lbx, ubx=self.ubx, lbg=self.lbg, ubg=self.ubg)
        stats = self.solver.stats()
        xo = np.asarray(res["x"]).ravel()
        kp, ki, kd = np.exp(xo[:3])
        return _Solution(PIDGains(kp=float(kp), ki=float(ki), kd=float(kd)),
                         float(np.exp(xo[3]) / spec.dt_s) if not self.sensitivity_form else math.nan,
                         float(np.exp(float(res["f"]))) * self.ise0, bool(stats["success"]),
                         str(stats["return_status"]), self.sensitivity_form)


def optimise_pid(plant: PedalParams, spec: ExerciseSpec, design: DesignSpec, torque_budget_nm: float,
                 initial: PIDGains | None = None, *, sensitivity_form: bool = False,
                 solver_options: dict[str, Any] | None = None) -> _Solution:
    """Solve one bank member's ISE problem (builds a :class:`PIDDesignProblem`; see module doc)."""
    return PIDDesignProblem(plant, spec, design, sensitivity_form=sensitivity_form,
                            solver_options=solver_options).solve(torque_budget_nm, initial)


def _highest_crossover(plant: PedalParams, spec: ExerciseSpec, gains: PIDGains) -> float:
    """Highest gain crossover of ``gains`` on the pedal [rad/s] (the exercise frequency if none)."""
    grid = np.geomspace(spec.omega_rad_s * spec.dt_s / 100, 0.999 * math.pi, 4000)
    re, im = _loop_response(plant, spec, (gains.kp, gains.ki, gains.kd), grid, lib=np)
    above = np.nonzero(np.hypot(re, im) >= 1.0)[0]
    return float(grid[above[-1]] / spec.dt_s) if above.size else spec.omega_rad_s
