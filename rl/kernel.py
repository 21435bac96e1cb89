"""The simulator's decision period compiled with numba from the sub-models' elementwise declarations.

:meth:`rl.simulator.BatchedRehabSim._simulate_period` runs one decision period (``agent_decimation``
servo samples, the 100 Hz estimator updates among them) either in numpy, vectorised over
episodes (the reference path and test oracle), or here: one compiled call that loops over
episodes and samples in scalars. Both paths are built from the same declarations, each written
once with numpy ufuncs and arithmetic so that it runs on arrays and compiles for scalars:

* plant: :func:`submodels.lti.zoh_step_2`, :func:`submodels.plant.friction_gravity_torque_nm`,
  :func:`submodels.plant.pedal_stops`, :func:`submodels.plant.encoder_reading_rad`;
* biofeedback and subject: :func:`submodels.biofeedback.delayed_indicator`,
  :func:`submodels.biofeedback.human_force_noise_step`, :func:`submodels.biofeedback.pressure_reading_n`;
* sub-controllers: :func:`submodels.controllers.pid_step`, :func:`submodels.controllers.saturate`;
* estimators: :func:`submodels.estimation.kalman.kalman_predict` / :func:`~submodels.estimation.kalman.kalman_correct`
  (with the filter's precomputed :class:`~submodels.estimation.kalman.GainSchedule`) and
  :func:`submodels.estimation.observers.finite_difference_update`.

The noise is drawn by the simulator in numpy, per decision, and passed in, so both paths see
the same draws; they agree to rounding (``tests/test_kernel.py``: 1e-9 over whole episodes).
With a multiple-model estimator (the simulator's ``observed_model_bank``, numpy, updated at the
sensor rate) or an estimator not listed above, the simulator runs its numpy path.

Which path runs: the environment variable :data:`KERNEL_ENV` (or the simulator's ``kernel``
argument), ``auto`` (default: compiled when numba imports, else numpy with one warning),
``compiled`` or ``numpy``. The compiled code is cached on disk (numba ``cache=True``, next to this
file or in ``NUMBA_CACHE_DIR``); the cache entry's name carries a hash of every declaration's
source, so editing a sub-model recompiles. Where no cache directory is writable numba compiles
in memory (a warning, no failure).
"""

from __future__ import annotations

import hashlib
import inspect
import os
import sys
import types
import warnings
from typing import Any

import numpy as np

from submodels.biofeedback import delayed_indicator, human_force_noise_step, pressure_reading_n
from submodels.controllers import ControllerBank, pid_step, saturate
from submodels.errors import ConfigError
from submodels.estimation.kalman import KalmanEstimator, kalman_correct, kalman_predict
from submodels.estimation.observers import FiniteDifferenceEstimator, finite_difference_update
from submodels.lti import zoh_step_2
from submodels.plant import encoder_reading_rad, friction_gravity_torque_nm, pedal_stops

try:
    import numba
except ImportError:  # pragma: no cover - exercised by forcing the numpy path
    numba = None

#: Environment variable choosing the simulator's inner loop: ``auto``, ``compiled`` or ``numpy``.
KERNEL_ENV = "DAMMRL_SIM_KERNEL"
KERNEL_CHOICES = ("auto", "compiled", "numpy")

#: Rows of the per-episode subject matrix (keys of the simulator's subject table).
SUBJECT_FIELDS = ("p_a00", "p_a01", "p_a10", "p_a11", "p_b0", "p_b1", "h_a00", "h_a01", "h_a10", "h_a11",
                  "h_b0", "h_b1", "hn_a", "hn_b", "lever", "dp_max", "tau_max", "lo", "hi", "enc_sd", "enc_q",
                  "dp_sd", "coulomb", "gravity", "w_c")
#: Rows of the plant-state block.
STATE_FIELDS = ("theta", "omega", "xb0", "xb1", "human_noise", "dp_true", "theta_meas", "dp_meas", "drift")
#: Rows of a controller bank's block (gains of the active sub-controller, then the loop state).
BANK_FIELDS = ("kp", "ki", "kd", "aw", "e_prev", "deriv", "integ", "offset", "output")
#: Rows of the period statistics the kernel returns.
STAT_FIELDS = ("sum_machine", "sum_human", "sum_motor", "peak_motor", "sq_track", "sq_dp", "hit")
ESTIMATOR_FINITE_DIFFERENCE, ESTIMATOR_KALMAN = 0, 1

_DECLARATIONS = (zoh_step_2, friction_gravity_torque_nm, pedal_stops, encoder_reading_rad, delayed_indicator,
                 human_force_noise_step, pressure_reading_n, pid_step, saturate, kalman_predict, kalman_correct,
                 finite_difference_update)
_warned_no_numba = False


def use_compiled(choice: str | None = None) -> bool:
    """Whether the simulator should run the compiled kernel for ``choice`` (None: :data:`KERNEL_ENV`, else ``auto``).

    Raises
    ------
    ConfigError
        For an unknown choice, or ``compiled`` without numba.
    """
    global _warned_no_numba
    choice = (choice or os.environ.get(KERNEL_ENV) or "auto").strip().lower()
    if choice not in KERNEL_CHOICES:
        raise ConfigError(f"must be one of {list(KERNEL_CHOICES)}, got {choice!r}", column=KERNEL_ENV)
    if choice == "numpy":
        return False
    if numba is None:
        if choice == "compiled":
            raise ConfigError("the compiled simulator needs numba (pip install numba)", column=KERNEL_ENV)
        if not _warned_no_numba:
            warnings.warn("numba is not installed: the simulator runs its numpy inner loop (much slower)",
                          RuntimeWarning, stacklevel=3)
            _warned_no_numba = True
        return False
    return True


def supports(estimator: Any, has_mmae: bool) -> bool:
    """True when the kernel covers this configuration (its estimator; no multiple-model estimator)."""
    return not has_mmae and isinstance(estimator, (KalmanEstimator, FiniteDifferenceEstimator))


# ---------------------------------------------------------------------------------------
# The simulator's arrays as the kernel's blocks
# ---------------------------------------------------------------------------------------
def subject_matrix(params: dict[str, np.ndarray]) -> np.ndarray:
    """The per-episode subject constants as one ``(len(SUBJECT_FIELDS), n)`` array."""
    return np.ascontiguousarray(np.stack([np.asarray(params[k], dtype=float) for k in SUBJECT_FIELDS]))


class ArrayBlock:
    """One ``(k, n)`` array whose rows are attributes of other objects, for the kernel to advance in place.

    :meth:`gather` makes each attribute a view of its row (copying in the values of an attribute
    that numpy code has rebound since), so the kernel's in-place updates are the objects' new
    state without copying back, and numpy code that updates the attributes in place (resets,
    bumpless switching) updates the block.

    Parameters
    ----------
    slots : sequence of (object, str)
        The owner and attribute name of each row; each attribute an array of shape (n,).
    n : int
    """

    def __init__(self, slots, n: int):
        self.slots = tuple(slots)
        self.block = np.zeros((len(self.slots), n))
        self._views = tuple(self.block[i] for i in range(len(self.slots)))

    def gather(self) -> np.ndarray:
        for (owner, name), view in zip(self.slots, self._views):
            current = getattr(owner, name)
            if current is not view:
                view[...] = current
                setattr(owner, name, view)
        return self.block


def bank_constants(bank: ControllerBank) -> np.ndarray:
    """``[a, c, dt, limit, offset decay]`` of a bank (``limit = inf`` without saturation)."""
    limit = np.inf if bank.output_limit is None else bank.output_limit
    return np.array([bank.filter_pole, bank.filter_gain, bank.dt_s, limit, bank.offset_decay])


class EstimatorBinding:
    """The pedal-state estimator's arrays as kernel arguments, advanced in place.

    Parameters
    ----------
    estimator : KalmanEstimator or FiniteDifferenceEstimator
    n : int
        Number of episodes.
    """

    def __init__(self, estimator: Any, n: int):
        self.estimator = estimator
        if isinstance(estimator, FiniteDifferenceEstimator):
            one = np.zeros((1, 1))
            self.kind = ESTIMATOR_FINITE_DIFFERENCE
            self.matrices = (one, one, one)
            self.const = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, estimator.lever_arm_m, estimator.dt_s])
            self._unused = (np.zeros((n, 1)), np.zeros(n, dtype=np.int64), np.zeros((1, 1, 1)), np.zeros((n, 1)),
                            np.zeros((n, 1)))
            return
        m = estimator.model
        plant = m.plant
        lo, hi = plant.angle_limits_rad
        self.kind = ESTIMATOR_KALMAN
        self.matrices = tuple(np.ascontiguousarray(a, dtype=float) for a in (m.F, m.B, m.H))
        self.const = np.array([lo, hi, float(m.config.apply_stops), float(not plant.is_linear),
                               plant.coulomb_friction_nm, plant.gravity_torque_nm, plant.coulomb_smoothing_rad_s,
                               m.lever_arm_m, m.dt_s])
        self._prev = np.zeros(n)

    def args(self, n_updates: int) -> tuple:
        """``(kind, prev_angle, x, age, gains, F, B, H, x_prior, innovation, constants)`` for a period of
        ``n_updates`` sensor samples; constants ``[lo, hi, apply_stops, nonlinear, Fc, G, w_c, lever, dt]``."""
        est = self.estimator
        if self.kind == ESTIMATOR_FINITE_DIFFERENCE:
            x, age, gains, x_prior, innovation = self._unused
            return (self.kind, est.prev, x, age, gains, *self.matrices, x_prior, innovation, self.const)
        f = est.filter
        sched = f.schedule
        if sched.steady_age is None and f._age_hi + n_updates >= len(sched.K):
            sched.extend(f._age_hi + n_updates)
        if not f.x_prior.flags.c_contiguous:
            f.x_prior = np.ascontiguousarray(f.x_prior)
        return (self.kind, self._prev, f.x, f.age, sched.K, *self.matrices, f.x_prior, f.innovation, self.const)

    def done(self, n_updates: int) -> None:
        """The numpy filter's bookkeeping after the kernel advanced it ``n_updates`` cycles."""
        if self.kind == ESTIMATOR_KALMAN:
            f = self.estimator.filter
            f._age_lo += n_updates
            f._age_hi += n_updates
            last = len(f.schedule.K) - 1
            lo, hi = min(f._age_lo, last), min(f._age_hi, last)
            f._rows = lo if lo == hi else np.minimum(f.age, last)


# ---------------------------------------------------------------------------------------
# The kernel
# ---------------------------------------------------------------------------------------
_JITTED: dict[Any, Any] = {}


def _jit(func, inline: str = "always"):
    """``numba.njit(func)``, with the declarations ``func`` calls bound to their compiled versions.

    Inlined into the caller by default (numba's IR inlining: a call between compiled functions
    that returns a tuple otherwise costs about 0.2 us, ten times the arithmetic of a PID step).
    """
    if numba is None:
        return func
    deps = {name: _JITTED[obj] for name in func.__code__.co_names
            if (obj := func.__globals__.get(name)) is not None and callable(obj) and obj in _JITTED}
    target = func
    if deps:    # e.g. pid_step calls saturate: the compiled pid_step calls the compiled saturate
        target = types.FunctionType(func.__code__, {**func.__globals__, **deps}, func.__name__, func.__defaults__,
                                    func.__closure__)
    _JITTED[func] = numba.njit(inline=inline)(target)
    return _JITTED[func]


_saturate = _jit(saturate)
_zoh_step_2 = _jit(zoh_step_2)
_friction_gravity = _jit(friction_gravity_torque_nm)
_pedal_stops = _jit(pedal_stops)
_encoder_reading = _jit(encoder_reading_rad)
_delayed_indicator = _jit(delayed_indicator)
_human_force_noise_step = _jit(human_force_noise_step)
_pressure_reading = _jit(pressure_reading_n)
_pid_step = _jit(pid_step)
_kalman_predict = _jit(kalman_predict)
_kalman_correct = _jit(kalman_correct)
_finite_difference_update = _jit(finite_difference_update)


def _estimator_update_py(e, angle_meas, motor_mean, dp_meas, kind, prev, xe, age, gains, steady_gain, f, b, h, xp,
                         innovation, const, bu, z, out):
    """One sensor-rate estimator update of episode ``e``; writes ``(angle, velocity, human)`` to ``out[:, e]``.

    ``xe``, ``xp``, ``innovation`` are the episode's rows of the filter's ``x``, ``x_prior`` and
    ``innovation``; ``steady_gain`` the schedule's last row (used from that age on).
    """
    if kind == ESTIMATOR_FINITE_DIFFERENCE:
        out[1, e], out[2, e] = _finite_difference_update(angle_meas, prev[e], dp_meas, const[8], const[7])
        out[0, e] = angle_meas
        prev[e] = angle_meas
        return
    u = motor_mean
    if const[3] != 0.0:                                 # the estimator's plant has friction / gravity
        u = u - _friction_gravity(xe[0], xe[1], const[4], const[5], const[6])
    for i in range(b.shape[0]):
        bu[i] = b[i, 0] * u
    _kalman_predict(xe, bu, f, xp)
    if const[2] != 0.0:                                 # FilterConfig.apply_stops
        xp[0], xp[1], _ = _pedal_stops(xp[0], xp[1], const[0], const[1])
    age[e] += 1
    z[0] = angle_meas
    if h.shape[0] > 1:
        z[1] = dp_meas * const[7]
    gain = steady_gain if age[e] >= gains.shape[0] - 1 else gains[age[e]]
    _kalman_correct(xp, z, h, gain, xe, innovation)
    out[0, e], out[1, e], out[2, e] = xe[0], xe[1], xe[2]


_estimator_update = _jit(_estimator_update_py)


def _run_episode_py(e, steps, dec, dt, ref_rad, nonlinear, s, delay_r, v_before, v_jump, noise, st, step_count,
                    mb, mc, hb, hc, kind, prev, x, age, gains, f, b, h, x_prior, innovation, ec, est, stats):
    """One decision period of episode ``e``, in the order of :meth:`BatchedRehabSim._simulate_period_numpy`.

    The numeric kernel: the episode's state, gains and constants (``st``, ``mb``, ``hb``, ``s``: rows
    :data:`STATE_FIELDS`, :data:`BANK_FIELDS`, :data:`BANK_FIELDS`, :data:`SUBJECT_FIELDS`) are held in
    locals over its ``steps`` servo samples (``ref_rad``: the reference at each) and written back
    at the end, with the period sums (``stats``, rows :data:`STAT_FIELDS`).
    """
    theta, omega, xb0, xb1, hn = st[0, e], st[1, e], st[2, e], st[3, e], st[4, e]
    dp_true, theta_meas, dp_meas, drift = st[5, e], st[6, e], st[7, e], st[8, e]
    m_kp, m_ki, m_kd, m_aw, m_ep, m_d, m_i, m_o = (mb[0, e], mb[1, e], mb[2, e], mb[3, e], mb[4, e], mb[5, e],
                                                   mb[6, e], mb[7, e])
    h_kp, h_ki, h_kd, h_aw, h_ep, h_d, h_i, h_o = (hb[0, e], hb[1, e], hb[2, e], hb[3, e], hb[4, e], hb[5, e],
                                                   hb[6, e], hb[7, e])
    pa00, pa01, pa10, pa11, pb0, pb1 = s[0, e], s[1, e], s[2, e], s[3, e], s[4, e], s[5, e]
    ha00, ha01, ha10, ha11, hb0, hb1 = s[6, e], s[7, e], s[8, e], s[9, e], s[10, e], s[11, e]
    hn_a, hn_b, lever, inv_dpmax, tau_max = s[12, e], s[13, e], s[14, e], 1.0 / s[15, e], s[16, e]
    lo, hi, enc_sd, enc_q, dp_sd = s[17, e], s[18, e], s[19, e], s[20, e], s[21, e]
    coulomb, gravity, w_c = s[22, e], s[23, e], s[24, e]
    v0, dv, delay, count = v_before[e], v_jump[e], delay_r[e], step_count[e]
    xe, xp, inn, steady_gain = x[e], x_prior[e], innovation[e], gains[gains.shape[0] - 1]
    bu, z = np.empty(b.shape[0]), np.empty(h.shape[0])
    sum_m = sum_h = sum_motor = sum_sensor_motor = peak = sq_track = sq_dp = 0.0
    hit_any = False
    tau_m = tau_hpd = 0.0
    for k in range(steps // dec):
        for j in range(k * dec, (k + 1) * dec):
            ref = ref_rad[j]
            u_bf = _delayed_indicator(v0, dv, j, delay)
            h_in = dp_meas * inv_dpmax
            tau_hpd, h_d, h_i, h_o = _pid_step(h_in, h_ep, h_d, h_i, h_o, h_kp, h_ki, h_kd, h_aw, hc[0], hc[1], hc[2],
                                               hc[3], hc[4])
            h_ep = h_in
            err = ref - theta_meas
            tau_m, m_d, m_i, m_o = _pid_step(err, m_ep, m_d, m_i, m_o, m_kp, m_ki, m_kd, m_aw, mc[0], mc[1], mc[2],
                                             mc[3], mc[4])
            m_ep = err
            motor = _saturate(tau_m + tau_hpd, tau_max)
            torque = motor + lever * dp_true
            if nonlinear:
                torque = torque - _friction_gravity(theta, omega, coulomb, gravity, w_c)
            theta, omega = _zoh_step_2(theta, omega, torque, pa00, pa01, pa10, pa11, pb0, pb1)
            theta, omega, hit = _pedal_stops(theta, omega, lo, hi)
            hit_any = hit_any or hit
            xb0, xb1 = _zoh_step_2(xb0, xb1, u_bf, ha00, ha01, ha10, ha11, hb0, hb1)
            hn = _human_force_noise_step(hn, hn_a, hn_b, noise[j, 2, e])
            dp_true = xb0 + hn
            count += 1
            theta_meas = _encoder_reading(theta, enc_sd, enc_q, noise[j, 0, e])
            dp_meas = _pressure_reading(dp_true, dp_sd, noise[j, 1, e], drift, count * dt)
            sum_m += tau_m
            sum_h += tau_hpd
            sum_motor += motor
            sum_sensor_motor += motor
            peak = max(peak, abs(motor))
            e_deg = np.rad2deg(ref - theta_meas)
            sq_track += e_deg * e_deg
            sq_dp += dp_meas * dp_meas
        _estimator_update(e, theta_meas, sum_sensor_motor / dec, dp_meas, kind, prev, xe, age, gains, steady_gain,
                          f, b, h, xp, inn, ec, bu, z, est)
        sum_sensor_motor = 0.0
    st[0, e], st[1, e], st[2, e], st[3, e], st[4, e] = theta, omega, xb0, xb1, hn
    st[5, e], st[6, e], st[7, e] = dp_true, theta_meas, dp_meas
    step_count[e] = count
    mb[4, e], mb[5, e], mb[6, e], mb[7, e], mb[8, e] = m_ep, m_d, m_i, m_o, tau_m
    hb[4, e], hb[5, e], hb[6, e], hb[7, e], hb[8, e] = h_ep, h_d, h_i, h_o, tau_hpd
    stats[0, e], stats[1, e], stats[2, e], stats[3, e] = sum_m, sum_h, sum_motor, peak
    stats[4, e], stats[5, e], stats[6, e] = sq_track, sq_dp, 1.0 if hit_any else 0.0


_run_episode = _jit(_run_episode_py, inline="never")


def _simulate_period(steps, dec, dt, w_ref, amp, nonlinear, s, delay_r, v_before, v_jump, noise, st, step_count,
                     mb, mc, hb, hc, kind, prev, x, age, gains, f, b, h, x_prior, innovation, ec, est, stats):
    """Every episode's decision period (``steps`` servo samples, the estimator every ``dec``).

    The blocks ``st``, ``mb``, ``hb``, ``step_count`` and the estimator's ``prev``, ``x``, ``age``,
    ``x_prior``, ``innovation`` are advanced in place; ``est`` (angle, velocity, human torque) and
    ``stats`` are filled.
    """
    ref_rad = np.empty(steps)
    ref_time0 = np.nan
    for e in range(s.shape[1]):
        time0 = step_count[e] * dt
        if time0 != ref_time0:          # episodes in step share the reference (reset together)
            for j in range(steps):
                ref_rad[j] = amp * np.sin(w_ref * (time0 + j * dt))
            ref_time0 = time0
        _run_episode(e, steps, dec, dt, ref_rad, nonlinear, s, delay_r, v_before, v_jump, noise, st, step_count,
                     mb, mc, hb, hc, kind, prev, x, age, gains, f, b, h, x_prior, innovation, ec, est, stats)


def _fingerprint() -> str:
    """Hash of this module's and every declaration's source (names the on-disk cache entry)."""
    digest = hashlib.sha256(inspect.getsource(sys.modules[__name__]).encode())
    for func in _DECLARATIONS:
        digest.update(inspect.getsource(func).encode())
    return digest.hexdigest()[:16]


def _compile_kernel(cache: bool = True):
    """The numba dispatcher of :func:`_simulate_period`, cached on disk where a cache directory is writable."""
    if numba is None:
        return None
    _simulate_period.__qualname__ = f"_simulate_period_{_fingerprint()}"
    if cache:
        try:
            return numba.njit(cache=True)(_simulate_period)
        except RuntimeError as exc:             # no cache locator: no writable cache directory
            warnings.warn(f"numba cannot cache the simulator kernel ({exc}); it is compiled in memory",
                          RuntimeWarning, stacklevel=2)
    return numba.njit(_simulate_period)


def _prune_cache(dispatcher) -> None:
    """Delete this kernel's cache entries of other fingerprints (earlier versions of the declarations)."""
    path = getattr(getattr(dispatcher, "_cache", None), "_cache_path", None)
    current = dispatcher.py_func.__qualname__ if dispatcher is not None else None
    if not path or not current:
        return
    try:
        for name in os.listdir(path):
            if name.startswith("kernel._simulate_period_") and not name.startswith(f"kernel.{current}-"):
                os.remove(os.path.join(path, name))
    except OSError:
        pass


_dispatcher = _compile_kernel()
_prune_cache(_dispatcher)


def simulate_period(*args) -> None:
    """Run the compiled decision period (arguments of :func:`_simulate_period`), compiling on first use.

    A cache directory that stops being writable between import and the first compilation
    (numba then raises ``OSError`` while saving) costs a warning and an in-memory compilation.
    """
    global _dispatcher
    try:
        _dispatcher(*args)
    except OSError as exc:
        warnings.warn(f"numba could not save the simulator kernel to its cache ({exc}); compiling it in memory",
                      RuntimeWarning, stacklevel=2)
        _dispatcher = _compile_kernel(cache=False)
        _dispatcher(*args)
