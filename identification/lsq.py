"""CasADi building blocks of the fits: exact ZOH of a symbolic LTI model and a Gauss-Newton IPOPT solver.

Why these choices (measured, see ``benchmarks/bench_identify.py``):

* The simulation over the sample grid is a one-sample step function (``SX``) unrolled over a
  chunk of :data:`CHUNK` samples (one ``SX`` function, built once per structure) and repeated
  chunk by chunk with an ``MX`` ``mapaccum`` (:func:`chunked_scan`). A per-sample ``MX``
  ``mapaccum`` is about 50x slower to evaluate; a fully unrolled ``SX`` graph of the whole
  recording evaluates as fast but takes 3-5x longer to build and must be rebuilt for every
  data length. Chunking keeps the evaluation speed of ``SX`` and the set-up cost small.
* Where a C compiler exists the chunk is instead a loop over the step, generated as C and
  compiled once per machine (:mod:`identification.codegen`): about 3x faster again, the same
  numbers, and what makes the fits faster than the scipy baseline (median 1.37x; without a
  compiler 0.94x).
* IPOPT gets the Gauss-Newton Hessian ``J' J`` of the residual (option ``hess_lag``) and the
  gradient ``J' r`` (option ``grad_f``) instead of the exact Hessian: only first derivatives are
  built, which halves the set-up time; near a good initial guess Gauss-Newton converges in a
  few iterations on these small-residual problems.
* The objective IPOPT's line search asks for comes from the same residual-and-Jacobian scan
  (:class:`_Objective`): full steps are nearly always accepted, so each iteration costs one
  sensitivity scan instead of that plus a residual-only scan (about 25 % less time per fit).
* A solver is built once per model structure and data length and cached; the data (inputs,
  outputs, masks) are NLP parameters, so fitting another subject of the same length reuses it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable

import casadi as ca
import numpy as np

from identification import codegen

#: Taylor order and scaling-and-squaring steps of :func:`expm_symbolic`.
EXPM_ORDER = 10
EXPM_SQUARINGS = 12


def expm_symbolic(m: ca.SX, order: int = EXPM_ORDER, squarings: int = EXPM_SQUARINGS) -> ca.SX:
    """Matrix exponential of a small symbolic matrix by scaling and squaring of a Taylor series.

    ``exp(M) = (sum_{k<=order} (M / 2^s)^k / k!)^(2^s)``. With ``s = 12`` the scaled matrix
    has norm below 1 for ``||M|| < 4096``; the truncation error is then below
    ``1 / (order + 1)! = 2.5e-8`` relative and far smaller for the norms met here
    (``||A dt|| < 20``: error ``< 1e-30``).
    """
    n = m.shape[0]
    scaled = m / (2.0 ** squarings)
    term = ca.SX.eye(n)
    out = ca.SX.eye(n)
    for k in range(1, order + 1):
        term = term @ scaled / k
        out = out + term
    for _ in range(squarings):
        out = out @ out
    return out


def zoh_symbolic(a: ca.SX, b: ca.SX, h) -> tuple[ca.SX, ca.SX]:
    """Exact ZOH ``(Ad, Gamma)`` of ``x' = A x + B u`` over a (symbolic) interval ``h``.

    ``Ad = e^{A h}``, ``Gamma = int_0^h e^{A s} ds B``, from the exponential of the augmented
    matrix ``[[A, B], [0, 0]] h`` (Van Loan), the same construction as
    :func:`submodels.lti.zoh_discretize` (which evaluates it numerically with scipy).
    """
    n = a.shape[0]
    m = b.shape[1]
    aug = ca.vertcat(ca.horzcat(a, b), ca.SX.zeros(m, n + m)) * h
    e = expm_symbolic(aug)
    return e[:n, :n], e[:n, n:]


def fractional_delay_zoh(a: ca.SX, b: ca.SX, dt_s: float, frac) -> tuple[ca.SX, ca.SX, ca.SX]:
    """Exact discretisation with a delay of ``(d + frac) dt`` (modified z-transform).

    For a piecewise-constant input ``v`` (``v[k]`` on ``[t_k, t_{k+1})``) delayed by
    ``L = (d + frac) dt`` with ``0 <= frac <= 1``, the delayed input on ``[t_k, t_{k+1})`` is
    ``v[k-d-1]`` for the first ``frac dt`` and ``v[k-d]`` for the rest, so exactly::

        x[k+1] = Ad x[k] + B1 v[k-d-1] + B2 v[k-d]
        Ad = e^{A dt},  B1 = e^{A (1-frac) dt} Gamma(frac dt),  B2 = Gamma((1-frac) dt)

    The map is smooth in ``frac`` and continuous across bins (``frac = 1`` with ``d`` equals
    ``frac = 0`` with ``d + 1``), so the delay is a continuous decision variable.

    Returns
    -------
    ad, b1, b2 : SX
    """
    ad, _ = zoh_symbolic(a, b, dt_s)
    ad2, g2 = zoh_symbolic(a, b, (1 - frac) * dt_s)
    _, g1 = zoh_symbolic(a, b, frac * dt_s)
    return ad, ad2 @ g1, g2


@dataclass
class SolveStats:
    """Outcome of one IPOPT solve."""

    success: bool
    return_status: str
    iterations: int
    wall_s: float


class _GaussNewtonTerms(ca.Callback):
    """``(f, J' r, J' J)`` from one evaluation of ``(r, J)``, cached for the last ``w``.

    IPOPT asks for the gradient and the Hessian at the same point in separate calls; computing
    both from one residual-and-Jacobian evaluation halves the cost of an iteration. The data
    ``p`` (tens of thousands of numbers) is set once per solve by :meth:`GaussNewtonSolver.solve`
    instead of passing through the callback at every call.
    """

    def __init__(self, name: str, terms: ca.Function, n_w: int):
        ca.Callback.__init__(self)
        self._terms = terms
        self._n_w = n_w
        self.data = None
        self._w = None
        self._out = None
        self.construct(name, {})

    def set_data(self, p: ca.DM) -> None:
        self.data = p
        self._w = None
        self._out = None

    def get_n_in(self):
        return 1

    def get_n_out(self):
        return 3

    def get_sparsity_in(self, i):
        return ca.Sparsity.dense(self._n_w, 1)

    def get_sparsity_out(self, i):
        return [ca.Sparsity.dense(1, 1), ca.Sparsity.dense(self._n_w, 1), ca.Sparsity.dense(self._n_w, self._n_w)][i]

    def eval(self, arg):
        w = np.asarray(arg[0]).ravel()
        if self._out is None or not np.array_equal(w, self._w):
            self._w = w
            self._out = self._terms(w, self.data)
        return list(self._out)


class _Objective(ca.Callback):
    """``f(w) = 0.5 r'r`` from the :class:`_GaussNewtonTerms` cache, with its gradient ``J' r`` as derivative.

    IPOPT's trial point is nearly always accepted (full Gauss-Newton steps); evaluating the
    residual *and* its Jacobian there means the gradient and Hessian at the accepted point are
    already cached, so an iteration costs one scan instead of a sensitivity scan plus a
    residual-only scan.
    """

    def __init__(self, name: str, terms: _GaussNewtonTerms, n_w: int):
        ca.Callback.__init__(self)
        self._src = terms
        self._n_w = n_w
        self.construct(name, {})

    def get_n_in(self):
        return 1

    def get_n_out(self):
        return 1

    def get_sparsity_in(self, i):
        return ca.Sparsity.dense(self._n_w, 1)

    def get_sparsity_out(self, i):
        return ca.Sparsity.dense(1, 1)

    def eval(self, arg):
        return [self._src.eval(arg)[0]]

    def has_reverse(self, nadj):
        return nadj == 1

    def get_reverse(self, nadj, name, inames, onames, opts):
        w = ca.MX.sym("w", self._n_w)
        f = ca.MX.sym("f")
        adj = ca.MX.sym("adj")
        _, g, _ = self._src(w)
        return ca.Function(name, [w, f, adj], [adj * g], inames, onames, opts)


class GaussNewtonSolver:
    """Bounded nonlinear least squares ``min 0.5 ||r(w; p)||^2`` with IPOPT and a Gauss-Newton Hessian.

    Parameters
    ----------
    w : SX or MX, shape (n, 1)
        Scaled decision variables (each about 0.1-100).
    p : SX or MX, shape (m, 1)
        Data parameters.
    r : SX or MX, shape (N, 1)
        Residual vector.
    jac : SX or MX, shape (N, n), optional
        Its Jacobian, when computed otherwise (forward sensitivities); by default ``ca.jacobian(r, w)``.
    r_cheap : SX or MX, optional
        The same residual computed without the sensitivities (for the line-search objective).
    name : str
        Solver name (for CasADi).
    tol : float
        IPOPT tolerance.
    evaluation : str
        How the residual is evaluated (:func:`scan_backend`), recorded for provenance.
    """

    def __init__(self, w, p, r, name: str = "lsq", tol: float = 1e-8, jac=None, r_cheap=None,
                 max_iter: int = 100, print_level: int = 0, mu_init: float = 1e-6,
                 acceptable_obj_change_tol: float = 1e-8, evaluation: str = "CasADi virtual machine"):
        t0 = time.perf_counter()
        self.evaluation = evaluation
        jac = ca.jacobian(r, w) if jac is None else jac
        self.residual = ca.Function(f"{name}_res", [w, p], [r, jac], ["w", "p"], ["r", "J"])
        r_only = ca.Function(f"{name}_r", [w, p], [r if r_cheap is None else r_cheap])
        wm = ca.MX.sym("w", w.numel())
        pm = ca.MX.sym("p", p.numel())
        # f, J'r and J'J are formed inside CasADi: only small matrices cross into Python.
        terms = ca.Function(f"{name}_gnterms", [w, p], [0.5 * ca.dot(r, r), jac.T @ r, jac.T @ jac])
        self._terms_fn = terms
        self._r_only = r_only
        self._terms = _GaussNewtonTerms(f"{name}_terms", terms, int(w.numel()))
        self._objective = _Objective(f"{name}_obj", self._terms, int(w.numel()))
        f_gn, g_gn, h_gn = self._terms(wm)
        lam_f = ca.MX.sym("lam_f")
        lam_g = ca.MX.sym("lam_g", 0)
        hess = ca.Function(f"{name}_gn", [wm, pm, lam_f, lam_g], [lam_f * ca.triu(h_gn)],
                           ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"])
        grad = ca.Function(f"{name}_grad", [wm, pm], [f_gn, g_gn], ["x", "p"], ["f", "grad_f_x"])
        opts = {"ipopt.print_level": print_level, "print_time": False, "ipopt.sb": "yes", "ipopt.tol": tol,
                "ipopt.max_iter": max_iter, "hess_lag": hess, "grad_f": grad,
                # (the multipliers of the data parameters would need derivatives of the callback)
                "calc_lam_p": False,
                # Started near the optimum (grid search): a small initial barrier parameter
                # avoids a long central-path phase.
                "ipopt.mu_init": mu_init, "ipopt.bound_push": 1e-6, "ipopt.bound_frac": 1e-6,
                # Gauss-Newton converges linearly on large-residual fits (model mismatch, e.g. an
                # FOPDT fitted to a second-order response): stop once the objective stalls. A
                # relative change of 1e-8 leaves the parameters within a few hundredths of a
                # standard deviation of the optimum (the scipy comparison test checks 2 %).
                "ipopt.acceptable_tol": 1e-4, "ipopt.acceptable_iter": 3,
                "ipopt.acceptable_obj_change_tol": acceptable_obj_change_tol}
        # The objective also comes from the Gauss-Newton callback: IPOPT's trial point is nearly
        # always accepted (full Gauss-Newton steps), and its gradient and Hessian are then already
        # cached, so each iteration costs one residual-and-Jacobian evaluation instead of that plus
        # a residual-only one.
        self.solver = ca.nlpsol(name, "ipopt", {"x": wm, "p": pm, "f": self._objective(wm)}, opts)
        self.n_w = int(w.numel())
        self.n_p = int(p.numel())
        self.build_s = time.perf_counter() - t0

    @staticmethod
    def data(p) -> ca.DM:
        """The data vector as a CasADi ``DM`` (convert once and reuse: tens of thousands of numbers)."""
        return p if isinstance(p, ca.DM) else ca.DM(np.asarray(p, float).ravel().tolist())

    def solve(self, w0: np.ndarray, p, lbw: np.ndarray, ubw: np.ndarray) -> tuple[np.ndarray, SolveStats]:
        t0 = time.perf_counter()
        w0 = np.clip(np.asarray(w0, float), lbw, ubw)
        p = self.data(p)
        self._terms.set_data(p)  # the gradient and Hessian callbacks read the data from here
        sol = self.solver(x0=w0, p=p, lbx=lbw, ubx=ubw)
        st = self.solver.stats()
        stats = SolveStats(success=bool(st.get("success", False)), return_status=str(st.get("return_status")),
                           iterations=int(st.get("iter_count", -1)), wall_s=time.perf_counter() - t0)
        return np.asarray(sol["x"]).ravel(), stats

    def gauss_newton_terms(self, w: np.ndarray, p) -> tuple[float, np.ndarray, np.ndarray]:
        """``(0.5 r'r, J'r, J'J)`` at ``w`` (from the last solve's cache when ``w`` is its solution)."""
        p = self.data(p)
        cb = self._terms
        w = np.asarray(w, float).ravel()
        if cb._out is not None and cb.data is p and np.array_equal(w, cb._w):
            f, g, h = cb._out
        else:
            f, g, h = self._terms_fn(w, p)
        return float(f), np.asarray(g).ravel(), np.asarray(h)

    def residual_vector(self, w: np.ndarray, p) -> np.ndarray:
        """The residual ``r`` at ``w`` (without the Jacobian)."""
        return np.asarray(self._r_only(w, self.data(p))).ravel()

    def residual_and_jacobian(self, w: np.ndarray, p) -> tuple[np.ndarray, np.ndarray]:
        r, jac = self.residual(w, self.data(p))
        return np.asarray(r).ravel(), np.asarray(jac)


_CACHE: dict[tuple, GaussNewtonSolver] = {}


def cached_solver(key: tuple, build: Callable[[], GaussNewtonSolver]) -> GaussNewtonSolver:
    """Return the solver for ``key``, building it on first use (see the module docstring).

    The code generation mode (:func:`identification.codegen.mode`) is part of the key: a solver
    built with interpreted scans is not reused once compilation is switched on, or the reverse.
    """
    key = (*key, codegen.mode())
    solver = _CACHE.get(key)
    if solver is None:
        solver = _CACHE[key] = build()
    return solver


def clear_cache() -> None:
    """Forget all built solvers and chunk functions (the benchmark uses it to time a cold start)."""
    _CACHE.clear()
    _CHUNKS.clear()


#: Samples per unrolled chunk of :func:`chunked_scan` (data lengths are padded to a multiple).
CHUNK = 500
_CHUNKS: dict[tuple[str, int, str], ca.Function] = {}


def chunked_scan(step: ca.Function, x0, inputs, params: list, chunk: int = CHUNK):
    """Run ``x[k+1], out[k] = step(x[k], in[k], *params)`` over all columns of ``inputs`` (MX).

    ``step`` is an ``SX`` function ``(x, in_k, *params) -> (x_next, out_k)``; the number of
    columns of ``inputs`` must be a multiple of ``chunk``. Returns the outputs, one column per sample.

    The chunk function is compiled to native code where a C compiler is available
    (:func:`identification.codegen.compiled`: a loop over the step, about 3x faster than the
    virtual machine, same numbers); otherwise it is the step unrolled over the chunk in ``SX``,
    the fastest form for the virtual machine.
    """
    key = (step.name(), chunk, codegen.mode())
    fn = _CHUNKS.get(key)
    if fn is None:
        fn = _compiled_chunk(step, chunk, len(params))
        if fn is None:
            xs = ca.SX.sym("x", step.sparsity_in(0))
            ins = ca.SX.sym("in", step.size1_in(1), chunk)
            ps = [ca.SX.sym(f"p{i}", step.sparsity_in(2 + i)) for i in range(len(params))]
            x_last, outs = step.mapaccum(f"{step.name()}_acc", chunk)(xs, ins, *ps)
            fn = ca.Function(f"{step.name()}_chunk", [xs, ins, *ps], [x_last, outs])
        _CHUNKS[key] = fn
    n = inputs.shape[1]
    if n % chunk:
        raise ValueError(f"{n} samples is not a multiple of the chunk length {chunk}")
    _, outs = fn.mapaccum(f"{step.name()}_scan", n // chunk)(x0, inputs, *params)
    return outs


def scan_backend(step: ca.Function, chunk: int = CHUNK) -> str:
    """How :func:`chunked_scan` runs ``step`` now: ``"compiled C"`` or ``"CasADi virtual machine"``.

    For provenance (the fit's ``solver`` record); the chunk function must have been built.
    """
    fn = _CHUNKS.get((step.name(), chunk, codegen.mode()))
    if fn is None:
        raise KeyError(f"no chunk function built for {step.name()!r}")
    return "compiled C" if fn.is_a("External") else "CasADi virtual machine"


def _compiled_chunk(step: ca.Function, chunk: int, n_params: int) -> ca.Function | None:
    """The chunk as a compiled loop over ``step`` (None where code generation is off or impossible)."""
    if codegen.mode() == "off":
        return None
    xs = ca.MX.sym("x", step.sparsity_in(0))
    ins = ca.MX.sym("in", step.size1_in(1), chunk)
    ps = [ca.MX.sym(f"p{i}", step.sparsity_in(2 + i)) for i in range(n_params)]
    x_last, outs = step.mapaccum(f"{step.name()}_acc", chunk)(xs, ins, *ps)
    loop = ca.Function(f"{step.name()}_chunk{chunk}", [xs, ins, *ps], [x_last, outs])
    fn = codegen.compiled(loop)
    return None if fn is loop else fn


def sensitivity_step(step: ca.Function, n_dirs: int) -> ca.Function:
    """Augment ``step(x, in, q) -> (x_next, out)`` with forward sensitivities along ``n_dirs`` directions.

    With ``Q = dq/dw`` (n_q x n_dirs, a parameter) and ``S = dx/dw``::

        S[k+1] = (d x_next / d x) S[k] + (d x_next / d q) Q,     d out / d w = (d out / d x) S + (d out / d q) Q

    The returned step is ``([x; vec(S)], in, q, Q) -> ([x_next; vec(S_next)], [out, d out / d w])``.
    Forward sensitivities of the small step replace automatic differentiation of the whole
    recursion: the Jacobian of the residual comes out of the same scan.
    """
    nx = step.size1_in(0)
    x = ca.SX.sym("x", nx)
    sens = ca.SX.sym("S", nx, n_dirs)
    inp = ca.SX.sym("in", step.sparsity_in(1))
    q = ca.SX.sym("q", step.sparsity_in(2))
    big_q = ca.SX.sym("Q", q.numel(), n_dirs)
    x_next, out = step(x, inp, q)
    s_next = ca.jacobian(x_next, x) @ sens + ca.jacobian(x_next, q) @ big_q
    d_out = ca.jacobian(out, x) @ sens + ca.jacobian(out, q) @ big_q
    return ca.Function(f"{step.name()}_sens{n_dirs}", [ca.vertcat(x, ca.vec(sens)), inp, q, big_q],
                       [ca.vertcat(x_next, ca.vec(s_next)), ca.horzcat(out, d_out).T])


def bucket_length(n: int, quantum: int = CHUNK) -> int:
    """Round a data length up to a multiple of ``quantum`` so that similar lengths share a solver."""
    return int(math.ceil(max(n, 1) / quantum) * quantum)
