"""Biofeedback identification: indicator ``v`` -> pressure difference ``dp = front - back`` [N].

Structures: FOPDT ``K e^{-Ls} / (tau s + 1)`` and SOPDT ``K wn^2 e^{-Ls} / (s^2 + 2 zeta wn s + wn^2)``,
taken from :mod:`submodels.biofeedback` (``FOPDT_SS``, ``SOPDT_SS``), never retyped here.

Measurement model, per experiment ``e`` (one biofeedback segment of one recording)::

    dp_meas[k] = C x[k] + c0_e + c1_e (t_k - t_start_e) / T_e + noise
    x[k+1]     = Ad x[k] + B1 v[k-d-1] + B2 v[k-d]           (exact, fractional delay)

``v[k]`` is the indicator shown on ``[t_k, t_{k+1})`` (zero before the file starts), the state is at
rest at the segment start, ``c0_e`` (offset [N]) and ``c1_e`` (drift over the segment [N]) are the
pressure-sensor nuisance parameters, one pair per experiment, because the sensors are re-zeroed
per session.

Delay estimation (continuous, ``L = (d + frac) dt``): a grid over integer delays ``d`` and the
lag parameters (linear least squares for gain and nuisance at each point, vectorised numpy)
gives the start; IPOPT then refines all parameters with ``frac`` in [0, 1] inside bin ``d``
using the exact fractional-delay ZOH of :func:`identification.lsq.fractional_delay_zoh`. If the
optimum sits on a bin edge, ``d`` moves one bin and IPOPT restarts warm (the objective is
continuous across bins), so the delay is found to a fraction of a sample.

The last ``validation_fraction`` of every experiment is held out: parameters come from the
estimation part only; the fit % is computed by simulating through to the validation part.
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

from identification.lsq import (
    GaussNewtonSolver,
    bucket_length,
    cached_solver,
    chunked_scan,
    fractional_delay_zoh,
    scan_backend,
    sensitivity_step,
)
from identification.recording import Segment, check_segment
from identification.statistics import (
    aic,
    ar1_plus_white,
    fit_percent,
    ljung_box,
    std_from_normal_equations,
)
from submodels.biofeedback import FOPDT, FOPDT_SS, SOPDT, SOPDT_SS, BiofeedbackModel
from submodels.errors import InputError
from submodels.io import jsonable
from submodels.lti import zoh_discretize


@dataclass(frozen=True)
class StructureSpec:
    """How one biofeedback structure is parametrised for the fit.

    Attributes
    ----------
    name : str
        ``"fopdt"`` or ``"sopdt"``.
    model_cls : type
        :class:`~submodels.biofeedback.FOPDT` or :class:`~submodels.biofeedback.SOPDT`.
    state_space : casadi.Function
        The sub-model's ``*_SS(p) -> (A, B, C)``.
    params : tuple of str
        Lag parameters in the order of ``state_space``'s ``p`` (the delay is separate).
    scales : tuple of float
        Decision variable = parameter / scale (keeps the variables about 0.1-100).
    lower, upper : tuple of float
        Bounds [parameter units].
    complexity : int
        Order used by the parsimony rule of :func:`select_structure`.
    """

    name: str
    model_cls: type
    state_space: ca.Function
    params: tuple[str, ...]
    scales: tuple[float, ...]
    lower: tuple[float, ...]
    upper: tuple[float, ...]
    complexity: int


STRUCTURES: dict[str, StructureSpec] = {
    "fopdt": StructureSpec("fopdt", FOPDT, FOPDT_SS, ("gain_n", "time_constant_s"), (10.0, 0.1),
                           (-500.0, 0.005), (500.0, 5.0), 1),
    "sopdt": StructureSpec("sopdt", SOPDT, SOPDT_SS, ("gain_n", "natural_frequency_rad_s", "damping_ratio"),
                           (10.0, 10.0, 1.0), (-500.0, 0.5, 0.05), (500.0, 200.0, 10.0), 2),
}
_OFFSET_SCALE_N = 10.0
_DRIFT_SCALE_N = 10.0
_NUISANCE_BOUND_N = np.inf


# ---------------------------------------------------------------------------------------
# Data preparation
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BiofeedbackExperiment:
    """One biofeedback segment prepared for fitting (arrays cover the whole recording).

    Attributes
    ----------
    indicator : ndarray
        The recording's indicator (whole file; the delay reaches back before the segment).
    dp_n : ndarray
        The recording's measured pressure difference [N].
    start, split, stop : int
        Segment ``[start, stop)``; estimation ``[start, split)``, validation ``[split, stop)``.
    dt_s : float
    source : dict
        Where it came from (file, lines) for reports.
    """

    indicator: np.ndarray
    dp_n: np.ndarray
    start: int
    split: int
    stop: int
    dt_s: float
    source: dict

    @classmethod
    def from_segment(cls, seg: Segment, validation_fraction: float) -> "BiofeedbackExperiment":
        rec = seg.recording
        return cls(indicator=rec.indicator.astype(float), dp_n=rec.pressure_difference_n, start=seg.start,
                   split=seg.split(validation_fraction), stop=seg.stop, dt_s=rec.dt_s, source=seg.describe())

    @property
    def duration_s(self) -> float:
        return (self.stop - self.start) * self.dt_s

    def normalised_time(self, lo: int, hi: int) -> np.ndarray:
        """``(t_k - t_start) / T`` for samples ``lo..hi-1`` (drift regressor)."""
        return (np.arange(lo, hi) - self.start) / (self.stop - self.start)

    def delayed(self, d: int, lo: int, hi: int) -> np.ndarray:
        """``v[k - d]`` for ``k`` in ``lo..hi-1`` (zero before the file starts)."""
        idx = np.arange(lo, hi) - d
        out = np.zeros(hi - lo)
        ok = idx >= 0
        out[ok] = self.indicator[idx[ok]]
        return out


_COEFF_FUNCTIONS: dict[str, ca.Function] = {}


def coefficient_function(spec: StructureSpec) -> ca.Function:
    """CasADi ``(theta, frac, dt) -> (Ad, B1, B2, C)``: the fit's own discretisation, evaluated numerically."""
    fn = _COEFF_FUNCTIONS.get(spec.name)
    if fn is None:
        theta = ca.SX.sym("theta", len(spec.params))
        frac = ca.SX.sym("frac")
        dt = ca.SX.sym("dt")
        a, b, c = spec.state_space(theta)
        ad, b1, b2 = fractional_delay_zoh(a, b, dt, frac)
        fn = _COEFF_FUNCTIONS[spec.name] = ca.Function(f"{spec.name}_coeffs", [theta, frac, dt], [ad, b1, b2, c],
                                                       ["theta", "frac", "dt"], ["Ad", "B1", "B2", "C"])
    return fn


def discrete_coefficients(spec: StructureSpec, theta: Sequence[float], frac: float, dt_s: float,
                          backend: str = "casadi") -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(Ad, B1, B2, C)`` of the fractional-delay ZOH (see :func:`identification.lsq.fractional_delay_zoh`).

    ``backend="casadi"`` evaluates the fit's symbolic discretisation; ``backend="scipy"`` computes the
    same matrices independently from the sub-model's numeric ``state_space()`` with
    :func:`submodels.lti.zoh_discretize` (scipy ``expm``); the scipy baseline uses the latter.
    """
    if backend == "casadi":
        ad, b1, b2, c = coefficient_function(spec)(np.asarray(theta, float), frac, dt_s)
        return np.asarray(ad), np.asarray(b1).ravel(), np.asarray(b2).ravel(), np.asarray(c).ravel()
    model = spec.model_cls(**dict(zip(spec.params, theta)), delay_s=0.0)
    a, b, c = model.state_space()
    ad, _ = zoh_discretize(a, b, dt_s)
    ad2, g2 = zoh_discretize(a, b, (1 - frac) * dt_s)
    _, g1 = zoh_discretize(a, b, frac * dt_s)
    return ad, (ad2 @ g1)[:, 0], g2[:, 0], c[0]


def tf2(ad: np.ndarray, b: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Transfer function ``C (zI - Ad)^{-1} b`` of a 2-state system (closed form, no LAPACK call).

    ``(zI - A)^{-1} = adj(zI - A) / det(zI - A)`` with ``adj = [[z - a22, a12], [a21, z - a11]]``.
    Returns ``(num, den)`` in powers of ``z^-1`` for :func:`scipy.signal.lfilter`.
    """
    (a11, a12), (a21, a22) = ad
    b1, b2 = b
    c1, c2 = c
    den = np.array([1.0, -(a11 + a22), a11 * a22 - a12 * a21])
    num = np.array([0.0, c1 * b1 + c2 * b2, c1 * (a12 * b2 - a22 * b1) + c2 * (a21 * b1 - a11 * b2)])
    return num, den


def simulate_experiment(spec: StructureSpec, theta: Sequence[float], delay_s: float,
                        exp: BiofeedbackExperiment, lo: int | None = None, hi: int | None = None,
                        backend: str = "casadi") -> np.ndarray:
    """Noise-free ``dp`` (without nuisance) for samples ``lo..hi-1``, from rest at ``exp.start``.

    Exact for the piecewise-constant indicator, fractional delay included
    (``y = G1(z) v[k-d-1] + G2(z) v[k-d]``, evaluated with :func:`scipy.signal.lfilter`).
    """
    lo = exp.start if lo is None else lo
    hi = exp.stop if hi is None else hi
    d = int(math.floor(delay_s / exp.dt_s + 1e-9))
    frac = min(max(delay_s / exp.dt_s - d, 0.0), 1.0)
    ad, b1, b2, c = discrete_coefficients(spec, theta, frac, exp.dt_s, backend)
    u1 = exp.delayed(d + 1, exp.start, hi)
    u2 = exp.delayed(d, exp.start, hi)
    y = scipy.signal.lfilter(*tf2(ad, b1, c), u1) + scipy.signal.lfilter(*tf2(ad, b2, c), u2)
    return y[lo - exp.start:]


# ---------------------------------------------------------------------------------------
# CasADi problem
# ---------------------------------------------------------------------------------------
_N_DATA_COLS = 6  # u1, u2, y, mask, reset, tn


_STEPS: dict[str, tuple[ca.Function, ca.Function]] = {}


def _step_functions(spec: StructureSpec) -> tuple[ca.Function, ca.Function]:
    """``(coefficients, step)`` of the fit, built once per structure.

    ``coefficients(theta, frac, dt) -> q = [vec(Ad); B1; B2]``; ``step(z, in, q)`` advances the
    model state and the whitening filter by one sample and returns the whitened model residual::

        z = [x (2); eps[k-1]; e[k-1]],  in = [v[k-d-1], v[k-d], reset, mask, dp_meas / rscale, a, b, 1 / rscale]
        e[k]   = mask (C (1 - reset) x / rscale - dp_meas / rscale)
        eps[k] = b eps[k-1] + e[k] - a e[k-1]     (restarted at each experiment)
        x      = Ad (1 - reset) x + B1 v[k-d-1] + B2 v[k-d]

    The nuisance terms (offset, drift) are linear in their parameters: their whitened regressors
    are computed from the data beforehand (:func:`_whitened_regressors`) and added outside.
    """
    if spec.name not in _STEPS:
        theta = ca.SX.sym("theta", len(spec.params))
        frac = ca.SX.sym("frac")
        dt = ca.SX.sym("dt")
        a, b, c = spec.state_space(theta)
        ad, b1, b2 = fractional_delay_zoh(a, b, dt, frac)
        # sparsify: entries that are identically zero (the FOPDT's unused second state) become
        # structural zeros, so the step below skips them.
        coeffs = ca.Function(f"{spec.name}_q", [theta, frac, dt], [ca.sparsify(ca.vertcat(ca.vec(ad), b1, b2))])
        z = ca.SX.sym("z", 4)
        inp = ca.SX.sym("in", 8)
        q = ca.SX.sym("q", coeffs.sparsity_out(0))
        keep = 1 - inp[2]
        xr = keep * z[:2]
        e = inp[3] * (c @ xr * inp[7] - inp[4])
        eps = inp[6] * keep * z[2] + e - inp[5] * keep * z[3]
        x_next = ca.reshape(q[:4], 2, 2) @ xr + q[4:6] * inp[0] + q[6:8] * inp[1]
        step = ca.Function(f"{spec.name}_step", [z, inp, q], [ca.vertcat(x_next, eps, e), eps])
        _STEPS[spec.name] = (coeffs, step)
    return _STEPS[spec.name]


def _whitened_regressors(base: np.ndarray, slots: int, rscale: float, noise_ab: tuple[float, float]) -> np.ndarray:
    """Offset and drift regressors ``mask [onehot, onehot * tn] / rscale`` through the whitening filter."""
    a, b = noise_ab
    mask, reset, tn = base[:, 3], base[:, 4], base[:, 5]
    onehot = base[:, _N_DATA_COLS:_N_DATA_COLS + slots]
    reg = np.hstack([onehot, onehot * tn[:, None]]) * (mask / rscale)[:, None]
    if a == 0.0 and b == 0.0:
        return reg
    out = np.empty_like(reg)
    starts = list(np.flatnonzero(reset)) + [reg.shape[0]]
    for s0, s1 in zip(starts[:-1], starts[1:]):
        out[s0:s1] = scipy.signal.lfilter([1.0, -a], [1.0, -b], reg[s0:s1], axis=0)
    return out


def _build_solver(spec: StructureSpec, n: int, slots: int) -> GaussNewtonSolver:
    """Least-squares problem for ``n`` samples (a multiple of the chunk length) and ``slots`` experiments.

    Data parameters: the per-sample step inputs (8 x n), the whitened nuisance regressors (n x 2 slots), dt.
    """
    coeffs, step = _step_functions(spec)
    n_theta = len(spec.params)
    n_model = n_theta + 1
    w = ca.MX.sym("w", n_model + 2 * slots)
    inputs = ca.MX.sym("inputs", 8, n)
    regressors = ca.MX.sym("regressors", n, 2 * slots)
    dt = ca.MX.sym("dt")
    w_model = w[:n_model]
    q = coeffs(w_model[:n_theta] * ca.DM(spec.scales), w_model[n_theta], dt)
    dq = ca.densify(ca.jacobian(q, w)[:, :n_model])
    sens = sensitivity_step(step, n_model)
    out = chunked_scan(sens, ca.MX.zeros(4 * (1 + n_model), 1), inputs, [q, dq]).T
    c = w[n_model:] * ca.DM([_OFFSET_SCALE_N] * slots + [_DRIFT_SCALE_N] * slots)
    r = out[:, 0] + regressors @ c
    r_cheap = chunked_scan(step, ca.MX.zeros(4, 1), inputs, [q]).T + regressors @ c
    jac = ca.horzcat(out[:, 1:], regressors * ca.repmat(ca.DM([_OFFSET_SCALE_N] * slots + [_DRIFT_SCALE_N] * slots).T, n, 1))
    p = ca.vertcat(ca.vec(inputs), ca.vec(regressors), dt)
    return GaussNewtonSolver(w, p, r, jac=jac, r_cheap=r_cheap, name=f"bio_{spec.name}_{n}_{slots}",
                             evaluation=scan_backend(sens))


def _slots_for(n_exp: int) -> int:
    return 1 << max(0, math.ceil(math.log2(max(n_exp, 1))))


@dataclass
class _Problem:
    spec: StructureSpec
    exps: list[BiofeedbackExperiment]
    n: int
    slots: int
    base: np.ndarray  # data matrix without the delayed inputs
    rows: list[tuple[int, int]]  # row range per experiment
    dt_s: float
    rscale: float

    @classmethod
    def make(cls, spec: StructureSpec, exps: list[BiofeedbackExperiment]) -> "_Problem":
        n_used = sum(e.split - e.start for e in exps)
        n = bucket_length(n_used)
        slots = _slots_for(len(exps))
        base = np.zeros((n, _N_DATA_COLS + slots))
        rows = []
        r0 = 0
        ys = []
        for j, e in enumerate(exps):
            m = e.split - e.start
            sl = slice(r0, r0 + m)
            base[sl, 2] = e.dp_n[e.start:e.split]
            base[sl, 3] = 1.0
            base[r0, 4] = 1.0
            base[sl, 5] = e.normalised_time(e.start, e.split)
            base[sl, _N_DATA_COLS + j] = 1.0
            rows.append((r0, r0 + m))
            ys.append(base[sl, 2])
            r0 += m
        if r0 < n:
            base[r0, 4] = 1.0  # padding starts from rest and is masked out
        rscale = float(np.std(np.concatenate(ys))) or 1.0
        return cls(spec, exps, n, slots, base, rows, exps[0].dt_s, rscale)

    def params_vector(self, d: int, noise_ab: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
        """NLP data for integer delay ``d`` and whitening filter ``noise_ab`` (see :func:`_build_solver`)."""
        u1 = np.zeros(self.n)
        u2 = np.zeros(self.n)
        for (r0, r1), e in zip(self.rows, self.exps):
            u1[r0:r1] = e.delayed(d + 1, e.start, e.split)
            u2[r0:r1] = e.delayed(d, e.start, e.split)
        base = self.base
        ones = np.ones(self.n)
        inputs = np.vstack([u1, u2, base[:, 4], base[:, 3], base[:, 2] / self.rscale, noise_ab[0] * ones,
                            noise_ab[1] * ones, ones / self.rscale])
        reg = _whitened_regressors(base, self.slots, self.rscale, noise_ab)
        return np.concatenate([inputs.ravel(order="F"), reg.ravel(order="F"), [self.dt_s]])

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        spec = self.spec
        nb = _NUISANCE_BOUND_N
        lb = [lo / s for lo, s in zip(spec.lower, spec.scales)] + [0.0]
        ub = [hi / s for hi, s in zip(spec.upper, spec.scales)] + [1.0]
        for scale in (_OFFSET_SCALE_N, _DRIFT_SCALE_N):
            for j in range(self.slots):
                used = j < len(self.exps)
                lb.append(-nb / scale if used else 0.0)
                ub.append(nb / scale if used else 0.0)
        return np.array(lb), np.array(ub)

    def pack(self, theta, frac, offsets, drifts) -> np.ndarray:
        spec = self.spec
        w = [t / s for t, s in zip(theta, spec.scales)] + [frac]
        pad = [0.0] * (self.slots - len(self.exps))
        w += [o / _OFFSET_SCALE_N for o in offsets] + pad + [dr / _DRIFT_SCALE_N for dr in drifts] + pad
        return np.array(w, float)

    def unpack(self, w: np.ndarray):
        k = len(self.spec.params)
        theta = w[:k] * np.array(self.spec.scales)
        frac = float(w[k])
        offsets = w[k + 1: k + 1 + len(self.exps)] * _OFFSET_SCALE_N
        drifts = w[k + 1 + self.slots: k + 1 + self.slots + len(self.exps)] * _DRIFT_SCALE_N
        return theta, frac, offsets, drifts

    def free_indices(self) -> np.ndarray:
        k = len(self.spec.params)
        e = len(self.exps)
        return np.array(list(range(k + 1)) + list(range(k + 1, k + 1 + e)) +
                        list(range(k + 1 + self.slots, k + 1 + self.slots + e)))


# ---------------------------------------------------------------------------------------
# Initial guess: grid over (delay, lag parameters), linear least squares for the rest.
# ---------------------------------------------------------------------------------------
def _lag_grid(spec: StructureSpec) -> list[tuple[float, ...]]:
    if spec.name == "fopdt":
        return [(tau,) for tau in np.geomspace(0.02, 1.0, 14)]
    return [(wn, z) for wn in np.geomspace(3.0, 60.0, 9) for z in (0.35, 0.5, 0.7, 0.95, 1.4, 2.5, 5.0)]


def initial_guess(spec: StructureSpec, exps: Sequence[BiofeedbackExperiment], max_delay_s: float,
                  lags: Sequence[tuple[float, ...]] | None = None
                  ) -> tuple[np.ndarray, float, np.ndarray, np.ndarray, float]:
    """Grid search: for every lag candidate and integer delay, gain and nuisance by linear least squares.

    For a candidate with unit gain the response ``h`` is computed once; the response delayed by
    ``d`` samples is ``h`` shifted by ``d`` (LTI), so all delays cost one matrix product. Gain,
    offsets and drifts enter linearly: after projecting out the nuisance regressors ``Z``
    (``P = I - Q Q'``, ``Q = orth(Z)``), ``SSE(d) = |P y|^2 - ((P r_d)' P y)^2 / |P r_d|^2``.

    ``lags`` replaces the default grid of lag parameters (e.g. by the current estimate, to find
    the best integer delay for it).

    Returns
    -------
    theta, delay_s, offsets_n, drifts_n, sse
    """
    dt = exps[0].dt_s
    d_max = int(round(max_delay_s / dt))
    blocks = []
    ys = []
    for j, e in enumerate(exps):
        m = e.split - e.start
        z = np.zeros((m, 2 * len(exps)))
        z[:, j] = 1.0
        z[:, len(exps) + j] = e.normalised_time(e.start, e.split)
        blocks.append(z)
        ys.append(e.dp_n[e.start:e.split])
    z = np.vstack(blocks)
    y = np.concatenate(ys)
    q, _ = np.linalg.qr(z)
    y_perp = y - q @ (q.T @ y)
    yy = float(y_perp @ y_perp)
    best = (np.inf, None, 0, 0.0, None)
    offsets = np.cumsum([0] + [e.split - e.start for e in exps])
    hpads = []
    for lag in (_lag_grid(spec) if lags is None else lags):
        theta = (1.0,) + tuple(lag)
        ad, b1, b2, c = discrete_coefficients(spec, theta, 0.0, dt)
        num, den = tf2(ad, b2, c)
        # The response delayed by d samples, r_d[k] = hpad[k + d_max - d], enters only through
        # correlations with y_perp and the nuisance basis (np.correlate, O(N d_max)) and through
        # sliding sums of hpad^2: no N x d_max matrix is formed.
        num_d = np.zeros(d_max + 1)
        rr_d = np.zeros(d_max + 1)
        qr_d = np.zeros((q.shape[1], d_max + 1))
        hpads.clear()
        for e, o0, o1 in zip(exps, offsets[:-1], offsets[1:]):
            lo = max(0, e.start - d_max)
            h = scipy.signal.lfilter(num, den, e.indicator[lo:e.split])
            hpad = np.concatenate([np.zeros(d_max - (e.start - lo)), h])
            hpads.append(hpad)
            m = o1 - o0
            num_d += np.correlate(hpad, y_perp[o0:o1], "valid")
            c2 = np.concatenate([[0.0], np.cumsum(hpad ** 2)])
            rr_d += c2[m:m + d_max + 1] - c2[:d_max + 1]
            for j in range(q.shape[1]):
                qr_d[j] += np.correlate(hpad, q[o0:o1, j], "valid")
        # index j of the correlations is the shift d_max - d
        num_d, rr_d, qr_d = num_d[::-1], rr_d[::-1], qr_d[:, ::-1]
        den_d = rr_d - np.sum(qr_d ** 2, axis=0)
        with np.errstate(divide="ignore", invalid="ignore"):
            sse = np.where(den_d > 1e-12 * max(rr_d.max(), 1e-300), yy - num_d ** 2 / den_d, np.inf)
        d = int(np.argmin(sse))
        if sse[d] < best[0]:
            resp = np.concatenate([hp[d_max - d: d_max - d + (o1 - o0)]
                                   for hp, o0, o1 in zip(hpads, offsets[:-1], offsets[1:])])
            # sub-sample delay: vertex of the parabola through SSE(d-1), SSE(d), SSE(d+1)
            frac = 0.0
            if 0 < d < d_max and np.all(np.isfinite(sse[d - 1:d + 2])):
                curv = sse[d - 1] - 2 * sse[d] + sse[d + 1]
                if curv > 0:
                    frac = float(np.clip(0.5 * (sse[d - 1] - sse[d + 1]) / curv, -0.5, 0.5))
            best = (float(sse[d]), theta, d + frac, float(num_d[d] / den_d[d]), resp)
    sse, theta, d, gain, resp = best
    coef, *_ = np.linalg.lstsq(z, y - gain * resp, rcond=None)
    theta = np.array((gain,) + theta[1:])
    n_exp = len(exps)
    return theta, d * dt, coef[:n_exp], coef[n_exp:], sse  # d: whole samples plus the parabolic fraction


# ---------------------------------------------------------------------------------------
# Result object and estimator
# ---------------------------------------------------------------------------------------
@dataclass
class BiofeedbackFit:
    """One fitted biofeedback structure (serialisable with :meth:`to_dict`).

    Attributes
    ----------
    structure : str
    params, std : dict of str to float
        Physical parameters (``delay_s`` included) and their standard deviations.
    fit_percent : float
        NRMSE fit on the held-out validation parts (all experiments together) [%].
    fit_percent_estimation : float
        The same on the estimation parts [%].
    aic : float
        On the estimation parts (:func:`identification.statistics.aic`).
    whiteness : dict
        Ljung-Box test of the estimation residuals.
    nuisance : list of dict
        Per experiment: ``offset_n`` and ``drift_n_per_s`` of the pressure difference.
    noise : dict
        Residual split into coloured (human variability) and white (sensor) parts.
    n_estimation, n_validation, n_params : int
    solver : dict
        IPOPT status, iterations, wall time, delay bins visited.
    experiments : list of dict
        Source segments, each with its own validation fit %.
    """

    structure: str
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
    solver: dict[str, Any]
    experiments: list[dict[str, Any]]

    def model(self) -> BiofeedbackModel:
        """The fitted sub-model (:class:`~submodels.biofeedback.FOPDT` or ``SOPDT``)."""
        return STRUCTURES[self.structure].model_cls(**self.params)

    def to_dict(self) -> dict[str, Any]:
        return jsonable(dataclasses.asdict(self))


class BiofeedbackEstimator:
    """Fit one biofeedback structure to one or more biofeedback segments (jointly).

    Parameters
    ----------
    structure : {"fopdt", "sopdt"}
    validation_fraction : float
        Held-out tail of each experiment (default 0.3).
    max_delay_s : float
        Largest delay searched [s] (the published range is 0.12-0.3 s).
    max_bin_moves : int
        How often the integer part of the delay may move after a bin-edge optimum.
    prewhiten : bool
        Refit with the residual whitened by the ARMA(1,1) noise model estimated from the
        output-error fit (default True; see :func:`whitening_filter`).

    Attributes
    ----------
    fit_ : BiofeedbackFit
    model_ : FOPDT or SOPDT
    params_, param_std_ : dict
    """

    def __init__(self, structure: str = "fopdt", *, validation_fraction: float = 0.3, max_delay_s: float = 0.6,
                 max_bin_moves: int = 6, prewhiten: bool = True):
        if structure not in STRUCTURES:
            raise InputError(f"unknown biofeedback structure {structure!r} (expected one of {sorted(STRUCTURES)})",
                             column="structure")
        if not 0.05 <= validation_fraction <= 0.6:
            raise InputError(f"validation_fraction must be in [0.05, 0.6], got {validation_fraction!r}",
                             column="validation_fraction")
        self.structure = structure
        self.validation_fraction = validation_fraction
        self.max_delay_s = max_delay_s
        self.max_bin_moves = max_bin_moves
        self.prewhiten = prewhiten

    def fit(self, segments: Sequence[Segment] | Sequence[BiofeedbackExperiment]) -> "BiofeedbackEstimator":
        """Fit; ``segments`` are biofeedback :class:`Segment` objects (or prepared experiments)."""
        t_start = time.perf_counter()
        exps = self._experiments(segments)
        spec = STRUCTURES[self.structure]
        theta0, delay0, off0, dr0, _ = initial_guess(spec, exps, self.max_delay_s)
        t_grid = time.perf_counter() - t_start
        prob = _Problem.make(spec, exps)
        solver = cached_solver(("bio", spec.name, prob.n, prob.slots), lambda: _build_solver(spec, prob.n, prob.slots))
        lb, ub = prob.bounds()
        k = len(spec.params)
        # start in the bin of the grid's sub-sample delay estimate
        d0 = int(math.floor(delay0 / prob.dt_s))
        w0 = prob.pack(theta0, min(max(delay0 / prob.dt_s - d0, 0.05), 0.95), off0, dr0)
        d_grid = int(round(delay0 / prob.dt_s))  # the grid's own (whole-sample) solution
        iters = 0

        def refine(d_start: int, w_start: np.ndarray, noise_ab: tuple[float, float], two_bins: bool):
            """IPOPT in the bins around ``d_start``, walking outward while the optimum sits on an outer edge."""
            nonlocal iters
            results: dict[int, tuple] = {}

            def solve_bin(d: int, w_init: np.ndarray) -> None:
                nonlocal iters
                p = solver.data(prob.params_vector(d, noise_ab))
                w, stats = solver.solve(w_init, p, lb, ub)
                iters += stats.iterations
                results[d] = (2 * solver.gauss_newton_terms(w, p)[0], d, w, p, stats)

            for d in ((d_start - 1, d_start) if two_bins and d_start > 0 else (d_start,)):
                solve_bin(d, w_start)
            best = min(results.values(), key=lambda t: t[0])
            for _ in range(self.max_bin_moves):
                frac = best[2][k]
                step = 1 if frac >= 1 - 1e-6 else -1 if (frac <= 1e-6 and best[1] > 0) else 0
                if step == 0:
                    break
                # Jump to the best integer delay for the current lag parameters (linear least
                # squares over all shifts) when it lies further out; else move one bin.
                lag = tuple(prob.unpack(best[2])[0][1:])
                _, d_jump, _, _, _ = initial_guess(spec, prob.exps, self.max_delay_s, lags=[lag])
                d_jump = int(round(d_jump / prob.dt_s))
                nd = d_jump if (d_jump - best[1]) * step > 1 and d_jump not in results else best[1] + step
                if nd in results:
                    break
                w_init = best[2].copy()
                w_init[k] = 0.5 if nd != best[1] + step else (1e-3 if step > 0 else 1 - 1e-3)
                solve_bin(nd, w_init)
                if results[nd][0] >= best[0]:
                    break
                best = results[nd]
            return best, sorted(results)

        if self.prewhiten:
            # The residual is coloured (force variability) plus white (sensor noise). Its ARMA(1,1)
            # model, estimated from the output-error residual of the grid start, gives the
            # whitening filter; IPOPT then fits with the residual whitened: a Box-Jenkins-type fit
            # with the noise model fixed, which weights the informative transients properly.
            # One more pass re-estimates the noise model from the fitted model's residual.
            noise_ab = whitening_filter(ar1_plus_white(
                self._oe_residual(spec, prob, theta0, d_grid * prob.dt_s, off0, dr0), prob.dt_s), prob.dt_s)
        else:
            noise_ab = (0.0, 0.0)
        # IPOPT in bin d0 of the grid's delay estimate, walking to a neighbour bin if the optimum
        # is on an edge.
        best, visited = refine(d0, w0, noise_ab, two_bins=False)
        if self.prewhiten:
            theta1, frac1, off1, dr1 = prob.unpack(best[2])
            res1 = self._oe_residual(spec, prob, theta1, (best[1] + frac1) * prob.dt_s, off1, dr1)
            new_ab = whitening_filter(ar1_plus_white(res1, prob.dt_s), prob.dt_s)
            if _noise_model_changed(noise_ab, new_ab):
                noise_ab = new_ab
                w_start = best[2].copy()
                w_start[k] = min(max(frac1, 0.02), 0.98)
                best, visited2 = refine(best[1], w_start, noise_ab, two_bins=False)
                visited = sorted(set(visited) | set(visited2))
        self._noise_ab = noise_ab
        cost, d, w, p, stats = best
        self._finish(spec, prob, solver, d, w, p, stats, iters, visited, t_grid, time.perf_counter() - t_start)
        return self

    # -- internals ------------------------------------------------------------------------
    def _experiments(self, segments) -> list[BiofeedbackExperiment]:
        if not segments:
            raise InputError("no biofeedback segment to fit (the recordings have no indicator-following part)",
                             column="vr_indicator")
        exps = []
        for s in segments:
            if isinstance(s, BiofeedbackExperiment):
                exps.append(s)
            else:
                if s.kind != "biofeedback":
                    raise InputError(f"expected a biofeedback segment, got {s.kind!r}", path=s.recording.path)
                check_segment(s, validation_fraction=self.validation_fraction)
                exps.append(BiofeedbackExperiment.from_segment(s, self.validation_fraction))
        return exps

    def _oe_residual(self, spec, prob, theta, delay_s, offsets, drifts) -> np.ndarray:
        """Output-error residual ``dp - dp_hat`` on the estimation parts [N]."""
        out = []
        for e, c0, c1 in zip(prob.exps, offsets, drifts):
            y_hat = simulate_experiment(spec, theta, delay_s, e, hi=e.split) + c0 + c1 * e.normalised_time(e.start, e.split)
            out.append(e.dp_n[e.start:e.split] - y_hat)
        return np.concatenate(out)

    def _finish(self, spec, prob, solver, d, w, p, stats, iters, visited, t_grid, wall) -> None:
        theta, frac, offsets, drifts = prob.unpack(w)
        delay_s = (d + frac) * prob.dt_s
        _, _, jtj = solver.gauss_newton_terms(w, p)
        rows = np.concatenate([np.arange(r0, r1) for r0, r1 in prob.rows])
        r = solver.residual_vector(w, p)[rows]  # padding rows are zero in r and J
        free = prob.free_indices()
        std_w, _ = std_from_normal_equations(jtj[np.ix_(free, free)], float(r @ r), r.size)
        k = len(spec.params)
        std = {name: float(std_w[i] * spec.scales[i]) for i, name in enumerate(spec.params)}
        std["delay_s"] = float(std_w[k] * prob.dt_s)
        params = {name: float(v) for name, v in zip(spec.params, theta)}
        params["delay_s"] = float(delay_s)
        # Simulation on estimation and validation parts (numpy path).
        est_res, val_y, val_hat, est_y, est_hat, per_exp, nuisance = [], [], [], [], [], [], []
        for e, c0, c1 in zip(prob.exps, offsets, drifts):
            y_hat = simulate_experiment(spec, theta, delay_s, e) + c0 + c1 * e.normalised_time(e.start, e.stop)
            y = e.dp_n[e.start:e.stop]
            m = e.split - e.start
            est_y.append(y[:m]); est_hat.append(y_hat[:m]); est_res.append(y[:m] - y_hat[:m])
            val_y.append(y[m:]); val_hat.append(y_hat[m:])
            per_exp.append(dict(e.source, fit_percent=fit_percent(y[m:], y_hat[m:]),
                                estimation_lines=[e.start + 2, e.split + 1], validation_lines=[e.split + 2, e.stop + 1]))
            nuisance.append({"offset_n": float(c0), "drift_n_per_s": float(c1 / e.duration_s)})
        res = np.concatenate(est_res)
        innovations = r * prob.rscale  # whitened residual [N] (equal to res without prewhitening)
        n_est = res.size
        a, b = self._noise_ab
        n_par = len(free) + (2 if self.prewhiten else 0)
        self.fit_ = BiofeedbackFit(
            structure=spec.name, params=params, std=std,
            fit_percent=fit_percent(np.concatenate(val_y), np.concatenate(val_hat)),
            fit_percent_estimation=fit_percent(np.concatenate(est_y), np.concatenate(est_hat)),
            aic=aic(float(innovations @ innovations), n_est, n_par),
            whiteness=ljung_box(innovations, fitted_params=0),
            nuisance=nuisance,
            noise=dict(ar1_plus_white(res, prob.dt_s), noise_model_a=float(a), noise_model_b=float(b),
                       innovation_std=float(np.std(innovations)),
                       output_error_autocorrelation_lag1=ljung_box(res)["autocorrelation_lag1"]),
            n_estimation=n_est, n_validation=int(sum(v.size for v in val_y)), n_params=n_par,
            solver={"method": "casadi-ipopt-gauss-newton" + (", prewhitened (Box-Jenkins, fixed ARMA(1,1) noise)"
                                                             if self.prewhiten else ", output error"),
                    "status": stats.return_status,
                    "success": stats.success, "iterations": iters, "delay_bins": visited,
                    "grid_s": t_grid, "wall_s": wall, "build_s": solver.build_s,
                    "evaluation": solver.evaluation},
            experiments=per_exp)
        self.model_ = self.fit_.model()
        self.params_ = params
        self.param_std_ = std
        self.nuisance_ = nuisance
        self.fit_percent_ = self.fit_.fit_percent
        self.aic_ = self.fit_.aic

    def predict(self, segment: Segment | BiofeedbackExperiment, experiment: int | None = None) -> np.ndarray:
        """Simulated ``dp`` over a segment [N]; with ``experiment`` (its index in the fit), nuisance included."""
        e = segment if isinstance(segment, BiofeedbackExperiment) else \
            BiofeedbackExperiment.from_segment(segment, self.validation_fraction)
        spec = STRUCTURES[self.structure]
        theta = [self.params_[n] for n in spec.params]
        y = simulate_experiment(spec, theta, self.params_["delay_s"], e)
        if experiment is not None:
            nu = self.nuisance_[experiment]
            y = y + nu["offset_n"] + nu["drift_n_per_s"] * (np.arange(e.start, e.stop) - e.start) * e.dt_s
        return y


def _noise_model_changed(old: tuple[float, float], new: tuple[float, float]) -> bool:
    """Worth a refit: the whitening zero moved by > 0.02 or the noise correlation time by > 10 %.

    (The noise model only weights the residual; the fit stays consistent under small errors in it.)
    """
    if abs(new[1] - old[1]) > 0.02:
        return True
    if not (0 < old[0] < 1 and 0 < new[0] < 1):
        return old[0] != new[0]
    tau_old, tau_new = -1 / math.log(old[0]), -1 / math.log(new[0])
    return abs(tau_new - tau_old) > 0.1 * tau_old


def whitening_filter(noise: dict[str, float], dt_s: float) -> tuple[float, float]:
    """Whitening filter ``(1 - a z^-1) / (1 - b z^-1)`` of AR(1)-plus-white noise (spectral factorisation).

    With ``e = c + w``, ``c`` AR(1) (pole ``a = exp(-dt / tau)``, std ``sigma_c``) and white ``w`` (std
    ``sigma_w``), the spectrum is ``sigma_eps^2 |1 - b z^-1|^2 / |1 - a z^-1|^2`` where
    ``b / (1 + b^2) = a sigma_w^2 / S`` and ``S = sigma_c^2 (1 - a^2) + sigma_w^2 (1 + a^2)``
    (``|b| < 1``). Filtering the residual by the inverse makes it white.
    """
    tau = noise.get("time_constant_s")
    sc, sw = noise.get("coloured_std", 0.0), noise.get("white_std", 0.0)
    if tau is None or not math.isfinite(tau) or tau <= 0 or sc <= 0:
        return 0.0, 0.0
    a = math.exp(-dt_s / tau)
    if sw <= 0:
        return a, 0.0
    s = sc * sc * (1 - a * a) + sw * sw * (1 + a * a)
    q = s / (a * sw * sw)
    b = (q - math.sqrt(q * q - 4.0)) / 2.0
    return a, b


def select_structure(fits: Sequence[BiofeedbackFit], min_fit_gain_percent: float = 1.0) -> BiofeedbackFit:
    """Choose a structure by validation fit and AIC, preferring the simpler one (parsimony).

    Candidates are taken from the simplest up; a more complex one replaces the current choice
    only if it **both** lowers the AIC and raises the validation fit by at least
    ``min_fit_gain_percent`` points. (AIC alone over-selects with the coloured residuals of human
    force variability; the validation margin guards against that.)
    """
    if not fits:
        raise ValueError("no candidate fits")
    ordered = sorted(fits, key=lambda f: STRUCTURES[f.structure].complexity)
    choice = ordered[0]
    for cand in ordered[1:]:
        if cand.aic < choice.aic and cand.fit_percent >= choice.fit_percent + min_fit_gain_percent:
            choice = cand
    return choice
