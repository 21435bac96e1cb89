"""Pedal-plant identification: torque -> pedal angle, ``J theta'' + b theta' + k theta = tau``.

The model is :data:`submodels.plant.PEDAL_SS` (never retyped here), discretised exactly (ZOH) on
the recording's sample grid with :func:`identification.lsq.zoh_symbolic`. Per experiment ``e``
(one plant segment)::

    tau[k]   = motor_torque[k] + r dp_meas[k] + tau0_e + tau1_e (k - start_e) / n_e   (r: lever arm)
    x[k+1]   = Ad x[k] + Bd tau[k],   x[start_e] = x0_e        (initial state estimated)
    angle[k] = theta[k] + noise

``tau0_e`` is a torque bias (pressure-sensor offsets through the lever arm, an uncompensated
gravity or resting torque) and ``tau1_e`` its linear drift over the segment (pressure-sensor
drift through the lever arm); ``x0_e = (theta0, omega0)`` the initial state. The subject's torque
is included by default because the relaxed foot still pushes (force variability); pass
``subject_torque=False`` to fit from the motor torque alone.

Initial guess: an equation-error ARX(2, 2) least-squares fit, converted to ``J, b, k`` through
its continuous poles and static gain (falls back to the default pedal if that fails), then
IPOPT refines all parameters on the output error (simulation error).

Optional terms (``PlantEstimator(terms=("coulomb", "gravity"))``, for pedals whose drive does not
compensate them): the friction and gravity torque of :data:`submodels.plant.PEDAL_NONLINEAR_TORQUE`,
``Fc tanh(omega / w_c) + G cos(theta)``, is subtracted from the input. The model is then no longer
linear, so each sample is integrated in ``m`` sub-steps of :data:`NONLINEAR_STEP_S` (exact ZOH of
the linear part, the nonlinear torque held over each sub-step: the scheme of
:meth:`submodels.plant.PedalParams.simulate`); with ``Fc = G = 0`` this equals the exact ZOH over
the sample. ``w_c`` is fixed (``coulomb_smoothing_rad_s``). A constant gravity torque is not
separable from the torque bias ``tau0_e``: ``G`` is identified only through the variation of
``cos(theta)`` over the excursion, which its standard deviation shows.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Any, Sequence

import casadi as ca
import numpy as np
import scipy.signal

from identification.biofeedback_fit import _slots_for, tf2
from identification.lsq import (
    CHUNK,
    GaussNewtonSolver,
    bucket_length,
    cached_solver,
    chunked_scan,
    scan_backend,
    sensitivity_step,
    zoh_symbolic,
)
from identification.recording import Segment, check_segment
from identification.statistics import (
    aic,
    ar1_plus_white,
    fit_percent,
    ljung_box,
    std_from_normal_equations,
)
from submodels.errors import InputError
from submodels.io import jsonable
from submodels.plant import PEDAL_NONLINEAR_TORQUE, PEDAL_SS, PedalParams, friction_gravity_torque_nm

#: Physical parameters, their decision-variable scales and bounds.
PARAMS = ("inertia_kg_m2", "damping_nm_s_per_rad", "stiffness_nm_per_rad")
_SCALES = (0.01, 1.0, 10.0)
_LOWER = (1e-3, 0.0, 0.0)
_UPPER = (1.0, 50.0, 500.0)
_X0_SCALES = (0.01, 0.1)  # theta0 [rad], omega0 [rad/s]
_BIAS_SCALE_NM = 0.1
_BIAS_DRIFT_SCALE_NM = 0.1
_C = np.array([1.0, 0.0])  # the encoder measures the angle
#: Optional nonlinear torque terms: name -> (PedalParams field, scale, lower, upper bound [N m]).
TERMS = {"coulomb": ("coulomb_friction_nm", 1.0, 0.0, 50.0),
         "gravity": ("gravity_torque_nm", 1.0, -50.0, 50.0)}
#: Integration sub-step of the fit with friction or gravity [s] (the M1's 1 kHz servo rate).
NONLINEAR_STEP_S = 1e-3
#: Cut-off of the zero-phase low-pass applied to the measured subject torque [Hz]. The relaxed
#: subject's force variability is slow (correlation time about 0.2 s), the pressure-sensor noise
#: white: unfiltered, that noise enters the *input* (errors in variables) and biases J.
SUBJECT_TORQUE_CUTOFF_HZ = 5.0


def lowpass_zero_phase(x: np.ndarray, dt_s: float, cutoff_hz: float) -> np.ndarray:
    """Second-order Butterworth low-pass run forwards and backwards (no phase lag)."""
    b, a = scipy.signal.butter(2, cutoff_hz * 2 * dt_s)
    return scipy.signal.filtfilt(b, a, x)


@dataclass(frozen=True)
class PlantExperiment:
    """One plant segment prepared for fitting (arrays cover the whole recording).

    Attributes
    ----------
    torque_nm : ndarray
        Input torque held over each interval [N m] (motor, plus the subject's ``r dp`` by default).
    angle_rad : ndarray
        Measured pedal angle [rad].
    start, split, stop : int
        Segment ``[start, stop)``; estimation ``[start, split)``, validation ``[split, stop)``.
    dt_s : float
    source : dict
    """

    torque_nm: np.ndarray
    angle_rad: np.ndarray
    start: int
    split: int
    stop: int
    dt_s: float
    source: dict

    @classmethod
    def from_segment(cls, seg: Segment, validation_fraction: float, *, subject_torque: bool = True,
                     lever_arm_m: float | None = None) -> "PlantExperiment":
        rec = seg.recording
        tau = rec.motor_torque_nm.copy()
        if subject_torque:
            r = lever_arm_m if lever_arm_m is not None else float(rec.calibration.get("lever_arm_m", 0.1))
            dp = lowpass_zero_phase(rec.pressure_difference_n, rec.dt_s, SUBJECT_TORQUE_CUTOFF_HZ)
            # The subject's torque varies continuously; its mean over [t_k, t_k+1) (what a ZOH model
            # needs) is about the mid-point value (dp[k] + dp[k+1]) / 2.
            dp_mid = np.concatenate([0.5 * (dp[:-1] + dp[1:]), dp[-1:]])
            tau = tau + r * dp_mid
        return cls(torque_nm=tau, angle_rad=rec.angle_rad, start=seg.start, split=seg.split(validation_fraction),
                   stop=seg.stop, dt_s=rec.dt_s, source=seg.describe())

    def normalised_time(self, hi: int | None = None) -> np.ndarray:
        """``(k - start) / (stop - start)`` for ``k`` in ``start..hi-1`` (bias-drift regressor)."""
        hi = self.stop if hi is None else hi
        return (np.arange(self.start, hi) - self.start) / (self.stop - self.start)


_COEFF: dict[str, ca.Function] = {}


def coefficient_function() -> ca.Function:
    """CasADi ``(theta = [J, b, k], dt) -> (Ad, Bd)``, the fit's own exact ZOH, evaluated numerically."""
    fn = _COEFF.get("plant")
    if fn is None:
        theta = ca.SX.sym("theta", 3)
        dt = ca.SX.sym("dt")
        a, b = PEDAL_SS(_pedal_p(theta))
        ad, bd = zoh_symbolic(a, b, dt)
        fn = _COEFF["plant"] = ca.Function("plant_coeffs", [theta, dt], [ad, bd], ["theta", "dt"], ["Ad", "Bd"])
    return fn


def _pedal_p(theta):
    """PEDAL_SS parameter vector [J, b, k, Fc, G, w_c] of the linear plant."""
    return ca.vertcat(theta[0], theta[1], theta[2], 0, 0, 1)


@dataclass(frozen=True)
class NonlinearTerms:
    """Friction and gravity of a fitted plant and how the fit integrates them (SI units).

    Attributes
    ----------
    coulomb_friction_nm, gravity_torque_nm : float
        ``Fc`` and ``G`` of ``Fc tanh(omega / w_c) + G cos(theta)`` [N m].
    coulomb_smoothing_rad_s : float
        ``w_c`` [rad/s].
    substeps : int
        Sub-steps per sample (exact ZOH of the linear part over each, the torque held).
    """

    coulomb_friction_nm: float
    gravity_torque_nm: float
    coulomb_smoothing_rad_s: float
    substeps: int


def simulate_experiment(theta: Sequence[float], x0: Sequence[float], bias_nm: float, exp: PlantExperiment,
                        backend: str = "casadi", bias_drift_nm: float = 0.0,
                        nonlinear: NonlinearTerms | None = None) -> np.ndarray:
    """Angle [rad] over ``[start, stop)`` from ``x0`` at ``start`` (exact ZOH of the torque).

    ``backend="scipy"`` discretises with :meth:`submodels.plant.PedalParams.discrete` (scipy ``expm``)
    instead of the fit's CasADi expression; the scipy baseline uses it. With ``nonlinear``, the
    friction and gravity torque is integrated as in the fit (see the module docstring).
    """
    n = exp.stop - exp.start
    u = exp.torque_nm[exp.start:exp.stop] + bias_nm + bias_drift_nm * exp.normalised_time()
    h = exp.dt_s / nonlinear.substeps if nonlinear is not None else exp.dt_s
    if backend == "casadi":
        ad, bd = (np.asarray(m) for m in coefficient_function()(np.asarray(theta, float), h))
    else:
        ad, bd = PedalParams(*theta).discrete(h)
    if nonlinear is not None:
        (a00, a01), (a10, a11) = ad
        b0, b1 = bd[:, 0]
        fc, grav, wc = nonlinear.coulomb_friction_nm, nonlinear.gravity_torque_nm, nonlinear.coulomb_smoothing_rad_s
        th, om = float(x0[0]), float(x0[1])
        out = np.empty(n)
        for i, ui in enumerate(u.tolist()):
            out[i] = th
            for _ in range(nonlinear.substeps):
                tq = ui - friction_gravity_torque_nm(th, om, fc, grav, wc)
                th, om = a00 * th + a01 * om + b0 * tq, a10 * th + a11 * om + b1 * tq
        return out
    y = scipy.signal.lfilter(*tf2(ad, bd[:, 0], _C), u)
    num, den = tf2(ad, np.asarray(x0, float), _C)
    impulse = np.zeros(n + 1)
    impulse[0] = 1.0
    y_free = scipy.signal.lfilter(num, den, impulse)[1:]  # C Ad^k x0
    return y + y_free


_STEP: dict[tuple[int, int], ca.Function] = {}


def _step_function(slots: int, substeps: int = 0) -> ca.Function:
    """One sample of the output-error residual; every parameter enters through ``q``::

        q  = [vec(Ad); Bd; theta0 (slots); omega0 (slots); tau0 (slots); tau1 (slots)]
        in = [tau, reset, mask, angle_meas / rscale, 1 / rscale, onehot (slots), tn]
        x  <- reset ? x0_e : x;   r = mask (theta / rscale - angle_meas / rscale)
        x  <- Ad x + Bd (tau + tau0_e + tau1_e tn)

    With ``substeps = m > 0`` (friction and gravity), ``q`` ends with ``[Fc, G, w_c]``, ``Ad`` and
    ``Bd`` are the ZOH over ``dt / m``, and the last line runs ``m`` times as
    ``x <- Ad x + Bd (u - PEDAL_NONLINEAR_TORQUE(x))``.
    """
    key = (slots, substeps)
    if key not in _STEP:
        nq = 6 + 4 * slots + (3 if substeps else 0)
        x = ca.SX.sym("x", 2)
        inp = ca.SX.sym("in", 6 + slots)
        q = ca.SX.sym("q", nq)
        ad = ca.reshape(q[:4], 2, 2)
        bd = q[4:6]
        th0, om0, b0, b1 = (q[6 + i * slots: 6 + (i + 1) * slots] for i in range(4))
        oh = inp[5:5 + slots]
        tn = inp[5 + slots]
        x0 = ca.vertcat(ca.dot(th0, oh), ca.dot(om0, oh))
        xr = (1 - inp[1]) * x + inp[1] * x0
        r = inp[2] * (xr[0] * inp[4] - inp[3])
        u = inp[0] + ca.dot(b0, oh) + tn * ca.dot(b1, oh)
        if substeps:
            fc, grav, wc = q[nq - 3], q[nq - 2], q[nq - 1]
            p_nl = ca.vertcat(1, 0, 0, fc, grav, wc)  # PEDAL_ODE's p; J, b, k unused by the torque
            x_next = xr
            for _ in range(substeps):
                x_next = ad @ x_next + bd * (u - PEDAL_NONLINEAR_TORQUE(x_next, p_nl))
            name = f"plant_nl_step{slots}_m{substeps}"
        else:
            x_next = ad @ xr + bd * u
            name = f"plant_step{slots}"
        _STEP[key] = ca.Function(name, [x, inp, q], [x_next, r])
    return _STEP[key]


#: Samples per scan chunk with friction or gravity (each sample is ``m`` sub-steps; a shorter
#: chunk keeps the virtual machine's unrolled graph small).
_NONLINEAR_CHUNK = 100


def _build_solver(n: int, slots: int, substeps: int = 0) -> GaussNewtonSolver:
    """Residual and its Jacobian (forward sensitivities) for ``n`` samples and ``slots`` experiments.

    ``substeps > 0``: with Coulomb friction and gravity (decision variables ``Fc``, ``G`` after the
    nuisance ones; data ``[inputs; dt; w_c]``).
    """
    step = _step_function(slots, substeps)
    n_lin = 3 + 4 * slots
    n_w = n_lin + (len(TERMS) if substeps else 0)
    w = ca.MX.sym("w", n_w)
    inputs = ca.MX.sym("inputs", 6 + slots, n)
    dt = ca.MX.sym("dt")
    theta = w[:3] * ca.DM(_SCALES)
    ad, bd = coefficient_function()(theta, dt / substeps if substeps else dt)
    scales = [_X0_SCALES[0]] * slots + [_X0_SCALES[1]] * slots + [_BIAS_SCALE_NM] * slots + [_BIAS_DRIFT_SCALE_NM] * slots
    q = ca.vertcat(ca.vec(ad), bd, w[3:n_lin] * ca.DM(scales))
    data = [ca.vec(inputs), dt]
    chunk = CHUNK
    if substeps:
        wc = ca.MX.sym("wc")
        q = ca.vertcat(q, w[n_lin:] * ca.DM([t[1] for t in TERMS.values()]), wc)
        data.append(wc)
        chunk = _NONLINEAR_CHUNK
    dq = ca.densify(ca.jacobian(q, w))
    sens = sensitivity_step(step, n_w)
    out = chunked_scan(sens, ca.MX.zeros(2 * (1 + n_w), 1), inputs, [q, dq], chunk=chunk).T
    r_cheap = chunked_scan(step, ca.MX.zeros(2, 1), inputs, [q], chunk=chunk).T
    return GaussNewtonSolver(w, ca.vertcat(*data), out[:, 0], jac=out[:, 1:], r_cheap=r_cheap,
                             name=f"plant_{n}_{slots}" + (f"_nl{substeps}" if substeps else ""),
                             evaluation=scan_backend(sens, chunk))


def arx_initial_guess(exps: Sequence[PlantExperiment]) -> tuple[np.ndarray, list[np.ndarray], np.ndarray]:
    """Equation-error ARX(2,2) fit -> ``(J, b, k)``, initial states and torque biases (starting point).

    ``theta[k] = a1 theta[k-1] + a2 theta[k-2] + b1 tau[k-1] + b2 tau[k-2] + c_e``; the continuous poles
    ``s = ln(z) / dt`` give ``k / J = s1 s2`` and ``b / J = -(s1 + s2)``, the static gain
    ``(b1 + b2) / (1 - a1 - a2) = 1 / k``; the bias is ``c_e / (b1 + b2)``.
    """
    rows, ys = [], []
    n_e = len(exps)
    for j, e in enumerate(exps):
        th = e.angle_rad[e.start:e.split]
        tau = e.torque_nm[e.start:e.split]
        m = th.size
        reg = np.zeros((m - 2, 4 + n_e))
        reg[:, 0] = th[1:-1]
        reg[:, 1] = th[:-2]
        reg[:, 2] = tau[1:-1]
        reg[:, 3] = tau[:-2]
        reg[:, 4 + j] = 1.0
        rows.append(reg)
        ys.append(th[2:])
    coef, *_ = np.linalg.lstsq(np.vstack(rows), np.concatenate(ys), rcond=None)
    a1, a2, b1, b2 = coef[:4]
    dt = exps[0].dt_s
    fallback = np.array([PedalParams().inertia_kg_m2, PedalParams().damping_nm_s_per_rad,
                         PedalParams().stiffness_nm_per_rad])
    theta = fallback
    try:
        z = np.roots([1.0, -a1, -a2]).astype(complex)
        s = np.log(z) / dt
        prod, ssum = float(np.real(s[0] * s[1])), float(np.real(s[0] + s[1]))
        gain = (b1 + b2) / (1 - a1 - a2)
        if gain > 0 and prod > 0 and ssum < 0 and np.all(np.abs(z) < 1):
            k = 1.0 / gain
            jj = k / prod
            cand = np.array([jj, -ssum * jj, k])
            if np.all(cand > np.array(_LOWER)) and np.all(cand < np.array(_UPPER)):
                theta = cand
    except (FloatingPointError, ValueError, ZeroDivisionError):  # pragma: no cover - defensive
        pass
    bsum = b1 + b2 if abs(b1 + b2) > 1e-12 else 1.0
    biases = coef[4:] / bsum
    x0s = []
    for e in exps:
        th = e.angle_rad[e.start:e.start + 3]
        x0s.append(np.array([th[0], (th[2] - th[0]) / (2 * dt)]))
    return theta, x0s, biases


@dataclass
class PlantFit:
    """A fitted pedal plant (serialisable with :meth:`to_dict`); fields as in :class:`BiofeedbackFit`.

    ``nuisance`` holds per experiment the initial state (``angle0_rad``, ``velocity0_rad_s``),
    the torque bias ``torque_bias_nm`` and its drift ``torque_bias_drift_nm_per_s``.
    """

    params: dict[str, float]
    std: dict[str, float]
    fit_percent: float
    fit_percent_estimation: float
    aic: float
    whiteness: dict[str, Any]
    nuisance: list[dict[str, float]]
    noise: dict[str, float]
    n_estimation: int
    n_validation: int
    n_params: int
    subject_torque: bool
    solver: dict[str, Any]
    experiments: list[dict[str, Any]]

    def pedal(self, base: PedalParams | None = None) -> PedalParams:
        """The identified plant as :class:`PedalParams` (stops and limits from ``base``)."""
        return dataclasses.replace(base or PedalParams(), **self.params)

    def to_dict(self) -> dict[str, Any]:
        return jsonable(dataclasses.asdict(self))


class PlantEstimator:
    """Fit ``J, b, k`` (and per-experiment initial state and torque bias) to plant segments, jointly.

    Parameters
    ----------
    validation_fraction : float
        Held-out tail of each experiment.
    subject_torque : bool
        Add the measured subject torque ``r (front - back)`` to the motor torque (default True).
    lever_arm_m : float, optional
        Overrides the recordings' calibration (default: sidecar ``calibration.lever_arm_m`` or 0.1 m).
    terms : sequence of {"coulomb", "gravity"}
        Nonlinear torque terms to fit as well (default none: the compensated pedal of the M1).
    coulomb_smoothing_rad_s : float
        ``w_c`` of the Coulomb term (fixed, not fitted) [rad/s].
    nonlinear_step_s : float
        Integration sub-step with friction or gravity [s]; the sample is split into
        ``round(dt / nonlinear_step_s)`` sub-steps.

    Attributes
    ----------
    fit_ : PlantFit
    params_, param_std_ : dict
    pedal_ : PedalParams
    """

    def __init__(self, *, validation_fraction: float = 0.3, subject_torque: bool = True,
                 lever_arm_m: float | None = None, terms: Sequence[str] = (),
                 coulomb_smoothing_rad_s: float = PedalParams().coulomb_smoothing_rad_s,
                 nonlinear_step_s: float = NONLINEAR_STEP_S):
        if not 0.05 <= validation_fraction <= 0.6:
            raise InputError(f"validation_fraction must be in [0.05, 0.6], got {validation_fraction!r}",
                             column="validation_fraction")
        for t in terms:
            if t not in TERMS:
                raise InputError(f"unknown plant term {t!r} (expected some of {sorted(TERMS)})", column="terms")
        if not (math.isfinite(coulomb_smoothing_rad_s) and coulomb_smoothing_rad_s > 0):
            raise InputError(f"coulomb_smoothing_rad_s must be positive, got {coulomb_smoothing_rad_s!r}",
                             column="coulomb_smoothing_rad_s")
        if not (math.isfinite(nonlinear_step_s) and nonlinear_step_s > 0):
            raise InputError(f"nonlinear_step_s must be positive, got {nonlinear_step_s!r}", column="nonlinear_step_s")
        self.validation_fraction = validation_fraction
        self.subject_torque = subject_torque
        self.lever_arm_m = lever_arm_m
        self.terms = tuple(t for t in TERMS if t in terms)  # canonical order
        self.coulomb_smoothing_rad_s = float(coulomb_smoothing_rad_s)
        self.nonlinear_step_s = float(nonlinear_step_s)

    def _experiments(self, segments) -> list[PlantExperiment]:
        if not segments:
            raise InputError("no plant segment to fit (the recordings have no torque-excitation part)",
                             column="motor_torque_nm")
        out = []
        for s in segments:
            if isinstance(s, PlantExperiment):
                out.append(s)
                continue
            if s.kind != "plant":
                raise InputError(f"expected a plant segment, got {s.kind!r}", path=s.recording.path)
            check_segment(s, validation_fraction=self.validation_fraction)
            out.append(PlantExperiment.from_segment(s, self.validation_fraction, subject_torque=self.subject_torque,
                                                    lever_arm_m=self.lever_arm_m))
        return out

    def fit(self, segments: Sequence[Segment] | Sequence[PlantExperiment]) -> "PlantEstimator":
        t_start = time.perf_counter()
        exps = self._experiments(segments)
        slots = _slots_for(len(exps))
        p, n, substeps = self._solver_data(exps, slots)
        solver = cached_solver(("plant", n, slots, substeps), lambda: _build_solver(n, slots, substeps))
        term_vars = list(TERMS.items()) if substeps else []  # decision variables after the nuisance ones
        w0, lb, ub = self._start_and_bounds(exps, slots, term_vars)
        t_init = time.perf_counter() - t_start
        p = solver.data(p)
        w, stats = solver.solve(w0, p, lb, ub)
        w = np.clip(w, lb, ub)  # IPOPT may end a hair outside a bound (its bound relaxation)
        _, _, jtj = solver.gauss_newton_terms(w, p)
        r = solver.residual_vector(w, p)
        n_e = len(exps)
        term_idx = [3 + 4 * slots + i for i, (name, _) in enumerate(term_vars) if name in self.terms]
        free = np.array(list(range(3)) + [3 + i for i in range(n_e)] + [3 + slots + i for i in range(n_e)]
                        + [3 + 2 * slots + i for i in range(n_e)] + [3 + 3 * slots + i for i in range(n_e)]
                        + term_idx)
        std_w, _ = std_from_normal_equations(jtj[np.ix_(free, free)], float(r @ r), int(sum(e.split - e.start for e in exps)))
        theta, params, std = self._parameters(w, std_w, n_e, slots, substeps)
        res, est_y, est_hat, val_y, val_hat, nuisance, per_exp = self._replay(exps, w, theta, slots)
        dt = exps[0].dt_s
        self.fit_ = PlantFit(
            params=params, std=std,
            fit_percent=fit_percent(np.concatenate(val_y), np.concatenate(val_hat)),
            fit_percent_estimation=fit_percent(np.concatenate(est_y), np.concatenate(est_hat)),
            aic=aic(float(res @ res), res.size, len(free)), whiteness=ljung_box(res), nuisance=nuisance,
            noise=ar1_plus_white(res, dt), n_estimation=int(res.size), n_validation=int(sum(v.size for v in val_y)),
            n_params=int(len(free)), subject_torque=self.subject_torque,
            solver={"method": "casadi-ipopt-gauss-newton", "status": stats.return_status, "success": stats.success,
                    "iterations": stats.iterations, "init_s": t_init, "wall_s": time.perf_counter() - t_start,
                    "build_s": solver.build_s, "evaluation": solver.evaluation,
                    "terms": list(self.terms), "substeps": substeps},
            experiments=per_exp)
        self.params_ = params
        self.param_std_ = std
        self.nuisance_ = nuisance
        self.pedal_ = self.fit_.pedal()
        self.fit_percent_ = self.fit_.fit_percent
        return self

    def _solver_data(self, exps: Sequence[PlantExperiment], slots: int) -> tuple[np.ndarray, int, int]:
        """The solver's parameter vector (inputs of every experiment laid end to end, the sample
        time, the friction smoothing), its padded length and the nonlinear sub-steps (0: linear)."""
        n_used = sum(e.split - e.start for e in exps)
        n = bucket_length(n_used)
        inputs = np.zeros((6 + slots, n))
        r0 = 0
        ys = []
        for e in exps:
            ys.append(e.angle_rad[e.start:e.split])
        rscale = float(np.std(np.concatenate(ys))) or 1.0
        for j, e in enumerate(exps):
            m = e.split - e.start
            sl = slice(r0, r0 + m)
            inputs[0, sl] = e.torque_nm[e.start:e.split]
            inputs[1, r0] = 1.0
            inputs[2, sl] = 1.0
            inputs[3, sl] = e.angle_rad[e.start:e.split] / rscale
            inputs[5 + j, sl] = 1.0
            inputs[5 + slots, sl] = e.normalised_time(e.split)
            r0 += m
        inputs[4, :] = 1.0 / rscale
        if r0 < n:
            inputs[1, r0] = 1.0  # padding: reset to the (zero) state of no slot, masked out
        dt = exps[0].dt_s
        substeps = max(1, int(round(dt / self.nonlinear_step_s))) if self.terms else 0
        p = np.concatenate([inputs.ravel(order="F"), [dt]] + ([[self.coulomb_smoothing_rad_s]] if substeps else []))
        return p, n, substeps

    def _start_and_bounds(self, exps: Sequence[PlantExperiment], slots: int, term_vars: list
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Scaled start point (ARX guess) and bounds of the decision variables."""
        theta0, x00, bias0 = arx_initial_guess(exps)
        n_e = len(exps)
        pad = [0.0] * (slots - n_e)
        w0 = np.array([t / s for t, s in zip(theta0, _SCALES)]
                      + [x[0] / _X0_SCALES[0] for x in x00] + pad
                      + [x[1] / _X0_SCALES[1] for x in x00] + pad
                      + [b / _BIAS_SCALE_NM for b in bias0] + pad + [0.0] * slots + [0.0] * len(term_vars))
        # terms not asked for are fixed at zero (bounds), as the unused experiment slots are
        lb = np.array([lo / s for lo, s in zip(_LOWER, _SCALES)] + ([-np.inf] * n_e + pad) * 4
                      + [lo / sc if name in self.terms else 0.0 for name, (_, sc, lo, _) in term_vars])
        ub = np.array([hi / s for hi, s in zip(_UPPER, _SCALES)] + ([np.inf] * n_e + pad) * 4
                      + [hi / sc if name in self.terms else 0.0 for name, (_, sc, _, hi) in term_vars])
        return w0, lb, ub

    def _parameters(self, w: np.ndarray, std_w: np.ndarray, n_e: int, slots: int, substeps: int
                    ) -> tuple[np.ndarray, dict[str, float], dict[str, float]]:
        """Physical parameters and their standard deviations from the scaled solution; sets
        :attr:`nonlinear_`."""
        n_lin = 3 + 4 * slots
        theta = w[:3] * np.array(_SCALES)
        params = {name: float(v) for name, v in zip(PARAMS, theta)}
        std = {name: float(std_w[i] * _SCALES[i]) for i, name in enumerate(PARAMS)}
        self.nonlinear_ = None
        if substeps:
            values = {field: float(w[n_lin + i] * sc) for i, (field, sc, _, _) in enumerate(TERMS.values())}
            self.nonlinear_ = NonlinearTerms(values["coulomb_friction_nm"], values["gravity_torque_nm"],
                                             self.coulomb_smoothing_rad_s, substeps)
            for k, name in enumerate(self.terms):
                field, sc, _, _ = TERMS[name]
                params[field] = values[field]
                std[field] = float(std_w[3 + 4 * n_e + k] * sc)
            if "coulomb" in self.terms:
                params["coulomb_smoothing_rad_s"] = self.coulomb_smoothing_rad_s
        return theta, params, std

    def _replay(self, exps: Sequence[PlantExperiment], w: np.ndarray, theta: np.ndarray, slots: int):
        """Every experiment simulated with the fit: estimation residuals, measured and simulated
        angles of both parts, the nuisance parameters and a record per experiment."""
        est_res, est_y, est_hat, val_y, val_hat, nuisance, per_exp = [], [], [], [], [], [], []
        dt = exps[0].dt_s
        for j, e in enumerate(exps):
            x0 = (w[3 + j] * _X0_SCALES[0], w[3 + slots + j] * _X0_SCALES[1])
            bias = w[3 + 2 * slots + j] * _BIAS_SCALE_NM
            bias_drift = w[3 + 3 * slots + j] * _BIAS_DRIFT_SCALE_NM
            y_hat = simulate_experiment(theta, x0, bias, e, bias_drift_nm=bias_drift, nonlinear=self.nonlinear_)
            y = e.angle_rad[e.start:e.stop]
            m = e.split - e.start
            est_res.append(y[:m] - y_hat[:m]); est_y.append(y[:m]); est_hat.append(y_hat[:m])
            val_y.append(y[m:]); val_hat.append(y_hat[m:])
            nuisance.append({"angle0_rad": float(x0[0]), "velocity0_rad_s": float(x0[1]),
                             "torque_bias_nm": float(bias),
                             "torque_bias_drift_nm_per_s": float(bias_drift / ((e.stop - e.start) * dt))})
            per_exp.append(dict(e.source, fit_percent=fit_percent(y[m:], y_hat[m:]),
                                estimation_lines=[e.start + 2, e.split + 1], validation_lines=[e.split + 2, e.stop + 1]))
        return np.concatenate(est_res), est_y, est_hat, val_y, val_hat, nuisance, per_exp

    def predict(self, exp: PlantExperiment, experiment: int) -> np.ndarray:
        """Simulated angle [rad] over ``exp`` with the fitted model and experiment ``experiment``'s
        initial state, torque bias and drift (as in the fit)."""
        nu = self.nuisance_[experiment]
        theta = [self.params_[k] for k in PARAMS]
        drift = nu["torque_bias_drift_nm_per_s"] * (exp.stop - exp.start) * exp.dt_s
        return simulate_experiment(theta, (nu["angle0_rad"], nu["velocity0_rad_s"]), nu["torque_bias_nm"], exp,
                                   bias_drift_nm=drift, nonlinear=self.nonlinear_)
