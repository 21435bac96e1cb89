"""The same fits with scipy ``least_squares``: the peer the CasADi fits are checked and timed against.

Same models, same residuals (the biofeedback residual prewhitened with the noise model estimated
from the grid start, then re-estimated once; the plant's output error), same starting points (the shared grid / ARX initial guesses); only the solver and the
discretisation differ: the model is discretised with :func:`submodels.lti.zoh_discretize`
(scipy ``expm``) through the sub-models' numeric ``state_space()``, simulated with
:func:`scipy.signal.lfilter`, and differentiated by finite differences (``least_squares``
default ``2-point``). The delay is one continuous variable here (the simulation splits it into
whole and fractional samples itself), bounded to one sample bin at a time like the CasADi fit,
because the FOPDT response has a kink in the delay at whole samples.

Used by ``tests/test_identification_baseline.py`` (both must agree) and
``benchmarks/bench_identify.py`` (both are timed on the same data).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import scipy.optimize
import scipy.signal

from identification.biofeedback_fit import (
    STRUCTURES,
    BiofeedbackExperiment,
    _noise_model_changed,
    initial_guess,
    simulate_experiment,
    whitening_filter,
)
from identification.plant_fit import PARAMS as PLANT_PARAMS
from identification.plant_fit import PlantExperiment, arx_initial_guess
from identification.plant_fit import simulate_experiment as simulate_plant
from identification.statistics import ar1_plus_white, fit_percent


@dataclass
class BaselineFit:
    """Result of a scipy fit: physical parameters, validation fit and solver statistics."""

    structure: str
    params: dict[str, float]
    fit_percent: float
    nfev: int
    wall_s: float
    noise_ab: tuple[float, float] = (0.0, 0.0)
    extra: dict[str, Any] | None = None


def _whiten(e: np.ndarray, noise_ab: tuple[float, float]) -> np.ndarray:
    a, b = noise_ab
    if a == 0.0 and b == 0.0:
        return e
    return scipy.signal.lfilter([1.0, -a], [1.0, -b], e)


class _BiofeedbackProblem:
    """The output-error least-squares problem of one structure over the experiments, in scaled
    variables ``z = [theta, delay, offsets, drifts] / scale``, solved one delay bin at a time."""

    def __init__(self, spec, exps: Sequence[BiofeedbackExperiment], max_delay_s: float, tol: float):
        self.spec, self.exps, self.tol = spec, exps, tol
        self.n_t, self.n_e = len(spec.params), len(exps)
        self.scale = np.array(list(spec.scales) + [0.01] + [10.0] * (2 * self.n_e))
        self.lower = np.array(list(spec.lower) + [0.0] + [-np.inf] * (2 * self.n_e)) / self.scale
        self.upper = np.array(list(spec.upper) + [max_delay_s + 0.2] + [np.inf] * (2 * self.n_e)) / self.scale
        self.dt = exps[0].dt_s
        self.nfev = 0

    def unpack(self, z):
        q = z * self.scale
        n_t, n_e = self.n_t, self.n_e
        return q[:n_t], q[n_t], q[n_t + 1:n_t + 1 + n_e], q[n_t + 1 + n_e:]

    def oe_parts(self, z):
        theta, delay, offs, drs = self.unpack(z)
        out = []
        for e, c0, c1 in zip(self.exps, offs, drs):
            y_hat = simulate_experiment(self.spec, theta, delay, e, hi=e.split, backend="scipy") \
                + c0 + c1 * e.normalised_time(e.start, e.split)
            out.append(e.dp_n[e.start:e.split] - y_hat)
        return out

    def residual(self, z, ab):
        return np.concatenate([_whiten(p, ab) for p in self.oe_parts(z)])

    def solve_in_bin(self, z0, d, ab):
        """least_squares with the delay bounded to [d dt, (d + 1) dt]: the FOPDT response has a kink
        in the delay at whole samples, which stalls a finite-difference solver started across it."""
        n_t, dt, scale, tol = self.n_t, self.dt, self.scale, self.tol
        lo, hi = self.lower.copy(), self.upper.copy()
        lo[n_t], hi[n_t] = d * dt / scale[n_t], (d + 1) * dt / scale[n_t]
        z0 = z0.copy()
        z0[n_t] = min(max(z0[n_t], lo[n_t] + 1e-9), hi[n_t] - 1e-9)
        sol = scipy.optimize.least_squares(self.residual, np.clip(z0, lo + 1e-12, hi - 1e-12), bounds=(lo, hi),
                                           args=(ab,), x_scale="jac", ftol=tol, xtol=tol, gtol=tol)
        self.nfev += sol.nfev
        return sol

    def solve(self, z0, d_center, ab, two_bins):
        n_t, dt, scale = self.n_t, self.dt, self.scale
        results = {}
        for d in ((d_center - 1, d_center) if two_bins and d_center > 0 else (d_center,)):
            results[d] = self.solve_in_bin(z0, d, ab)
        best_d = min(results, key=lambda d: results[d].cost)
        for _ in range(6):  # walk outward while the optimum sits on an outer bin edge
            frac = results[best_d].x[n_t] * scale[n_t] / dt - best_d
            nd = best_d + 1 if frac > 1 - 1e-6 else best_d - 1 if (frac < 1e-6 and best_d > 0) else None
            if nd is None or nd in results:
                break
            results[nd] = self.solve_in_bin(results[best_d].x, nd, ab)
            if results[nd].cost >= results[best_d].cost:
                break
            best_d = nd
        return results[best_d], best_d


def fit_biofeedback(structure: str, exps: Sequence[BiofeedbackExperiment], *, max_delay_s: float = 0.6,
                    prewhiten: bool = True, noise_ab: tuple[float, float] | None = None,
                    tol: float = 1e-10) -> BaselineFit:
    """Fit one biofeedback structure with ``least_squares``, prewhitened as the CasADi fit.

    ``noise_ab`` fixes the whitening filter (skipping pass 1's estimate), so a test can give both
    solvers the same filter.
    """
    t0 = time.perf_counter()
    spec = STRUCTURES[structure]
    theta0, delay0, off0, dr0, _ = initial_guess(spec, exps, max_delay_s)
    prob = _BiofeedbackProblem(spec, exps, max_delay_s, tol)
    scale, dt = prob.scale, prob.dt
    d0 = int(np.floor(delay0 / dt))  # the bin of the grid's sub-sample delay estimate, as the CasADi fit
    z = np.concatenate([theta0, [(d0 + min(max(delay0 / dt - d0, 0.05), 0.95)) * dt], off0, dr0]) / scale
    if noise_ab is not None:
        ab = tuple(noise_ab)
    elif prewhiten:  # as the CasADi fit: noise model from the grid start's output-error residual
        z_grid = np.concatenate([theta0, [round(delay0 / dt) * dt], off0, dr0]) / scale
        ab = whitening_filter(ar1_plus_white(np.concatenate(prob.oe_parts(z_grid)), dt), dt)
    else:
        ab = (0.0, 0.0)
    sol, d = prob.solve(z, d0, ab, two_bins=False)
    z = sol.x
    if prewhiten and noise_ab is None:  # re-estimate the noise model once from the fitted model
        new_ab = whitening_filter(ar1_plus_white(np.concatenate(prob.oe_parts(z)), dt), dt)
        if _noise_model_changed(ab, new_ab):
            ab = new_ab
            sol, d = prob.solve(z, d, ab, two_bins=False)
            z = sol.x
    theta, delay, offs, drs = prob.unpack(z)
    params = {n: float(v) for n, v in zip(spec.params, theta)}
    params["delay_s"] = float(delay)
    ys, yh = [], []
    for e, c0, c1 in zip(exps, offs, drs):
        y_hat = simulate_experiment(spec, theta, delay, e, backend="scipy") + c0 + c1 * e.normalised_time(e.start, e.stop)
        ys.append(e.dp_n[e.split:e.stop])
        yh.append(y_hat[e.split - e.start:])
    return BaselineFit(structure, params, fit_percent(np.concatenate(ys), np.concatenate(yh)), int(prob.nfev),
                       time.perf_counter() - t0, noise_ab=tuple(ab),
                       extra={"offsets_n": [float(o) for o in offs],
                              "drifts_n_per_s": [float(d / e.duration_s) for d, e in zip(drs, exps)],
                              "cost": float(sol.cost)})


def fit_plant(exps: Sequence[PlantExperiment], *, tol: float = 1e-10) -> BaselineFit:
    """Fit ``J, b, k`` with per-experiment initial state, torque bias and bias drift (as the CasADi fit)."""
    t0 = time.perf_counter()
    theta0, x00, bias0 = arx_initial_guess(exps)
    n_e = len(exps)
    scale = np.array([0.01, 1.0, 10.0] + [0.01] * n_e + [0.1] * n_e + [0.1] * n_e + [0.1] * n_e)
    lower = np.array([1e-3, 0.0, 0.0] + [-np.inf] * (4 * n_e)) / scale
    upper = np.array([1.0, 50.0, 500.0] + [np.inf] * (4 * n_e)) / scale

    def unpack(z):
        q = z * scale
        return q[:3], q[3:3 + n_e], q[3 + n_e:3 + 2 * n_e], q[3 + 2 * n_e:3 + 3 * n_e], q[3 + 3 * n_e:]

    def residual(z):
        theta, th0, om0, bias, drift = unpack(z)
        out = []
        for j, e in enumerate(exps):
            y = simulate_plant(theta, (th0[j], om0[j]), bias[j], e, backend="scipy", bias_drift_nm=drift[j])
            out.append(e.angle_rad[e.start:e.split] - y[:e.split - e.start])
        return np.concatenate(out)

    z = np.concatenate([theta0, [x[0] for x in x00], [x[1] for x in x00], bias0, np.zeros(n_e)]) / scale
    z = np.clip(z, lower + 1e-12, upper - 1e-12)
    sol = scipy.optimize.least_squares(residual, z, bounds=(lower, upper), x_scale="jac", ftol=tol, xtol=tol, gtol=tol)
    theta, th0, om0, bias, drift = unpack(sol.x)
    ys, yh = [], []
    for j, e in enumerate(exps):
        y = simulate_plant(theta, (th0[j], om0[j]), bias[j], e, backend="scipy", bias_drift_nm=drift[j])
        ys.append(e.angle_rad[e.split:e.stop])
        yh.append(y[e.split - e.start:])
    return BaselineFit("plant", {n: float(v) for n, v in zip(PLANT_PARAMS, theta)},
                       fit_percent(np.concatenate(ys), np.concatenate(yh)), int(sol.nfev), time.perf_counter() - t0,
                       extra={"cost": float(sol.cost)})
