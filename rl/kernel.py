"""The simulator's decision period compiled with numba: :func:`rl.chain.decision_period` per episode.

:meth:`rl.simulator.BatchedRehabSim._simulate_period` runs one decision period (``agent_decimation``
servo samples, the 100 Hz estimator updates among them) either in numpy, vectorised over
episodes (the reference path and test oracle), or here: one compiled call that loops over
episodes and runs the same :func:`rl.chain.decision_period` on scalars. The period is composed of
declarations each written once with numpy ufuncs and arithmetic (or comparisons on floats) so that
it runs on arrays and compiles for scalars:

* plant and subject: :func:`submodels.servo.pedal_step` (:func:`submodels.lti.zoh_step_2`,
  :func:`submodels.plant.friction_gravity_torque_nm`, :func:`submodels.plant.pedal_stops`),
  :func:`submodels.servo.subject_step` (:func:`submodels.biofeedback.human_force_noise_step`),
  :func:`submodels.biofeedback.delayed_indicator`, the constants :class:`submodels.servo.SubjectConstants`;
* sensors: :func:`submodels.plant.encoder_reading_rad`, :func:`submodels.biofeedback.pressure_reading_n`;
* sub-controllers: :func:`submodels.controllers.pid_step`, :func:`submodels.controllers.saturate`,
  :func:`submodels.controllers.bumpless_offset` (:func:`rl.chain.switch_bank`, at the start of the period);
* estimators (:func:`estimators_update_py`, in place of :func:`rl.chain.update_estimators`):
  :func:`submodels.estimation.kalman.kalman_predict` / :func:`~submodels.estimation.kalman.kalman_correct`
  (with the filter's precomputed :class:`~submodels.estimation.kalman.GainSchedule`,
  :meth:`~submodels.estimation.kalman.BatchedKalmanFilter.gains_for`) and
  :func:`submodels.estimation.observers.finite_difference_update`;
* the multiple-model estimator (the simulator's ``observed_model_bank``, at the sensor rate): its
  sub-models' Kalman filters through the same two functions, then
  :func:`submodels.estimation.mmae.mmae_step`.

The records the period takes (:mod:`rl.chain`) hold views of the simulator's and the banks'
arrays (:class:`ArrayBlock`), so the kernel advances their state in place.

The noise is drawn by the simulator in numpy, per decision, and passed in, so both paths see
the same draws; they agree to rounding (``tests/test_kernel.py``: 1e-9 over whole episodes).
With an estimator not listed above, the simulator runs its numpy path.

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

from rl import chain as _chain
from rl import kernel_bindings as _bindings
from rl.chain import Bank, Chain, PeriodInputs, PeriodSums, PidLoops, PlantState, decision_period
from rl.kernel_bindings import (BANK_FIELDS, ESTIMATOR_FINITE_DIFFERENCE, ESTIMATOR_KALMAN, STAT_FIELDS,  # noqa: F401
                                STATE_FIELDS, ArrayBlock, EstimatorArrays, EstimatorBinding, KalmanConstants,
                                MMAEArrays, MMAEBinding, bank_binding)
from rl.rewards import comfort_penalty, effort_reward, tracking_penalty
from submodels.biofeedback import delayed_indicator, human_force_noise_step, pressure_reading_n
from submodels.controllers import LoopConstants, LoopGains, bumpless_offset, pid_step, saturate
from submodels.errors import ConfigError
from submodels.estimation.kalman import KalmanEstimator, kalman_correct, kalman_predict
from submodels.estimation.mmae import mmae_step
from submodels.estimation.observers import FiniteDifferenceEstimator, finite_difference_update
from submodels.lti import zoh_step_2
from submodels.plant import encoder_reading_rad, friction_gravity_torque_nm, pedal_stops
from submodels.servo import SubjectConstants, episode_constants, pedal_step, reference_sine, subject_step

try:
    import numba
except ImportError:  # pragma: no cover - exercised by forcing the numpy path
    numba = None

#: Environment variable choosing the simulator's inner loop: ``auto``, ``compiled`` or ``numpy``.
KERNEL_ENV = "DAMMRL_SIM_KERNEL"
KERNEL_CHOICES = ("auto", "compiled", "numpy")


#: The declarations the compiled period calls, each after the ones it calls (compiled in this order, each with those
#: bound to their compiled versions); their source, with :mod:`rl.chain`'s and :mod:`rl.kernel_bindings`', names the
#: on-disk cache entry.
_DECLARATIONS = (saturate, zoh_step_2, friction_gravity_torque_nm, pedal_stops, encoder_reading_rad, delayed_indicator,
                 human_force_noise_step, pressure_reading_n, pid_step, bumpless_offset, reference_sine,
                 episode_constants, pedal_step, subject_step, kalman_predict, kalman_correct, finite_difference_update,
                 mmae_step, tracking_penalty, comfort_penalty, effort_reward, _chain.switch_bank, _chain.loop_state,
                 _chain.store_loop)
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


def supports(estimator: Any) -> bool:
    """True when the kernel covers this pedal-state estimator (the multiple-model one it always covers)."""
    return isinstance(estimator, (KalmanEstimator, FiniteDifferenceEstimator))


# ---------------------------------------------------------------------------------------
# The kernel
# ---------------------------------------------------------------------------------------
_JITTED: dict[Any, Any] = {}


def with_globals(func, bindings: dict[str, Any]):
    """A copy of ``func`` whose global names ``bindings`` refer to the given objects (numba compiles globals as
    constants: the way a kernel calls compiled functions, or one specialised per choice, :mod:`rl.mlp_kernels`)."""
    return types.FunctionType(func.__code__, {**func.__globals__, **bindings}, func.__name__, func.__defaults__,
                              func.__closure__)


def _bound(func):
    """``func`` with the declarations it calls bound to their compiled versions (e.g. ``pid_step`` calls ``saturate``:
    the compiled ``pid_step`` calls the compiled ``saturate``)."""
    deps = {name: _JITTED[obj] for name in func.__code__.co_names
            if (obj := func.__globals__.get(name)) is not None and callable(obj) and obj in _JITTED}
    return with_globals(func, deps) if deps else func


def _jit(func, inline: str = "always"):
    """``numba.njit(func)``, with the declarations ``func`` calls bound to their compiled versions.

    Inlined into the caller by default (numba's IR inlining: a call between compiled functions
    that returns a tuple otherwise costs about 0.2 us, ten times the arithmetic of a PID step).
    """
    if numba is None:
        return func
    _JITTED[func] = numba.njit(inline=inline)(_bound(func))
    return _JITTED[func]


for _declaration in _DECLARATIONS:
    _jit(_declaration)


def window_reward_terms(position_deg, reference_deg, indicator):
    """``(r_m, r_c, r_e)`` of eqs. (2)-(4) (:mod:`rl.rewards`) on decision-rate windows (n, k), newest last.

    Called from numpy by the decision tracker of a simulator on the numpy path; a compiled
    simulator calls :func:`reward_terms`, this function compiled (one call instead of a few dozen
    numpy ones).
    """
    return tracking_penalty(position_deg, reference_deg), comfort_penalty(position_deg), effort_reward(indicator)


def _estimator_update_py(e, ea, angle_meas, motor_mean, dp_meas, out):
    """One sensor-rate update of episode ``e``'s pedal-state estimator (``ea``: :class:`EstimatorArrays`); writes
    ``(angle, velocity, human)`` to ``out[:, e]``."""
    c = ea.const
    if ea.kind == ESTIMATOR_FINITE_DIFFERENCE:
        out[1, e], out[2, e] = finite_difference_update(angle_meas, ea.prev[e], dp_meas, c.dt_s, c.lever)
        out[0, e] = angle_meas
        ea.prev[e] = angle_meas
        return
    xe, xp, bu, z = ea.x[e], ea.x_prior[e], ea.work[0, :ea.b.shape[0]], ea.work[1, :ea.h.shape[0]]
    u = motor_mean
    if c.nonlinear:                                     # the estimator's plant has friction / gravity
        u = u - friction_gravity_torque_nm(xe[0], xe[1], c.coulomb, c.gravity, c.w_c)
    for i in range(ea.b.shape[0]):
        bu[i] = ea.b[i, 0] * u
    kalman_predict(xe, bu, ea.f, xp)
    if c.apply_stops:                                   # FilterConfig.apply_stops
        xp[0], xp[1], _ = pedal_stops(xp[0], xp[1], c.lo, c.hi)
    ea.age[e] += 1
    z[0] = angle_meas
    if ea.h.shape[0] > 1:
        z[1] = dp_meas * c.lever
    last = ea.gains.shape[0] - 1
    kalman_correct(xp, z, ea.h, ea.gains[min(ea.age[e], last)], xe, ea.innovation[e])
    out[0, e], out[1, e], out[2, e] = xe[0], xe[1], xe[2]


_estimator_update = _jit(_estimator_update_py)


def _mmae_update_py(e, dp_meas, mm):
    """One sensor sample of the multiple-model estimator for episode ``e`` (:meth:`BatchedMMAE.update`).

    ``mm``: :class:`MMAEArrays`. Each sub-model's filter steps as
    :meth:`BatchedKalmanFilter.step` (``B u`` over the indicator window, predict, the gain of its
    age, correct); then :func:`mmae_step` on the innovations.
    """
    v_window, f, b_index, b_value, h, gains = mm.v_window, mm.f, mm.b_index, mm.b_value, mm.h, mm.gains
    x, x_prior, innovation, age, prob, work = mm.x, mm.x_prior, mm.innovation, mm.age, mm.probabilities, mm.work
    indicator, s_inv, log_det, floor = mm.indicator, mm.s_inv, mm.log_det, mm.floor
    for j in range(v_window.shape[1] - 1, 0, -1):
        v_window[e, j] = v_window[e, j - 1]
    v_window[e, 0] = indicator[e]
    last = gains.shape[1] - 1
    bu, z = work[0], work[1]
    z[0] = dp_meas
    for i in range(f.shape[0]):
        for r in range(f.shape[1]):
            bu[r] = 0.0
        for q in range(b_value.shape[1]):                       # B u: B's nonzero entries, in row order
            bu[b_index[i, q, 0]] += b_value[i, q] * v_window[e, b_index[i, q, 1]]
        kalman_predict(x[i, e], bu, f[i], x_prior[i, e])
        age[i, e] += 1
        row = min(age[i, e], last)
        kalman_correct(x_prior[i, e], z, h[i], gains[i, row], x[i, e], innovation[i, e])
        work[2, i], work[3, i], work[4, i] = innovation[i, e, 0], s_inv[i, row], log_det[i, row]
    mmae_step(prob[e], work[2], work[3], work[4], floor, prob[e])


_mmae_update = _jit(_mmae_update_py)


def estimators_update_py(e, estimators, angle_meas_rad, motor_mean_nm, pressure_difference_n):
    """:func:`rl.chain.update_estimators` in the kernel: ``estimators`` is ``(EstimatorArrays, MMAEArrays,
    out (3, n))``; the pedal-state estimator, then the multiple-model one (its indicator: this decision's)."""
    ea, mm, out = estimators
    _estimator_update(e, ea, angle_meas_rad, motor_mean_nm, pressure_difference_n, out)
    if mm.enabled:
        _mmae_update(e, pressure_difference_n, mm)


estimators_update = _jit(estimators_update_py)
_episode_period = _jit(with_globals(decision_period, {"update_estimators": estimators_update_py}))


def _rows_source(record_type) -> str:
    """Source of ``rows_<Record>(block) -> record_type(block[0], block[1], ...)``, generated from the field list."""
    return (f"def rows_{record_type.__name__}(block):\n"
            f"    return record_type({', '.join(f'block[{i}]' for i in range(len(record_type._fields)))})\n")


def _rows_record(record_type):
    """The record whose fields are the rows of a ``(len(fields), n)`` block, in the fields' order (compiled: a
    record of views), from :func:`_rows_source`, so the order is the record's own; the source enters
    :func:`_fingerprint`."""
    namespace = {"record_type": record_type}
    exec(compile(_rows_source(record_type), f"<rl.kernel rows of {record_type.__name__}>", "exec"), namespace)
    return _jit(namespace[f"rows_{record_type.__name__}"])


#: The records the plain chain passes as one block each (:func:`plain_chain`), and their row constructors.
_BLOCK_RECORDS = (PlantState, SubjectConstants, PidLoops, PeriodSums)
_ROWS = {record_type: _rows_record(record_type) for record_type in _BLOCK_RECORDS}
_plant_rows, _subject_rows, _loop_rows, _sums_rows = (_ROWS[t] for t in _BLOCK_RECORDS)


def _records_py(plain_chain, plain_estimators):
    """The :class:`rl.chain.Chain` and the estimators' records from the plain tuples :func:`simulate_period` passes
    (:func:`plain_chain`: a block per record of :data:`_BLOCK_RECORDS`; numba types a few arrays at a call far
    faster than many, and plain tuples far faster than named ones)."""
    st, subject, m, h, inp, sums = plain_chain
    chain = Chain(_plant_rows(st), _subject_rows(subject),
                  Bank(_loop_rows(m[0]), LoopGains(*m[1]), LoopConstants(*m[2]), m[3]),
                  Bank(_loop_rows(h[0]), LoopGains(*h[1]), LoopConstants(*h[2]), h[3]), PeriodInputs(*inp),
                  _sums_rows(sums))
    ea, mm, out = plain_estimators
    return chain, (EstimatorArrays(*ea[:10], KalmanConstants(*ea[10]), ea[11]), MMAEArrays(*mm), out)


_records = _jit(_records_py)


def _simulate_period(plain_chain, sensor_decimation, plain_estimators, amplitude_rad, frequency_hz):
    """Every episode's decision period (:func:`rl.chain.decision_period`, compiled, one episode at a time).

    ``chain.inputs.reference`` is one episode's, ``(steps,)``: it is filled here with the reference
    of each episode (once for the episodes in step, which share it); the estimators as for
    :func:`estimators_update_py`.
    """
    chain, estimators = _records(plain_chain, plain_estimators)
    inp = chain.inputs
    ref_time0 = np.nan
    for e in range(inp.step_count.shape[0]):
        time0 = inp.step_count[e] * inp.dt_s
        if time0 != ref_time0:          # episodes in step share the reference (reset together)
            for j in range(inp.reference.shape[0]):
                inp.reference[j] = reference_sine(time0 + j * inp.dt_s, amplitude_rad, frequency_hz)
            ref_time0 = time0
        _episode_period(e, chain, sensor_decimation, estimators)


def _fingerprint() -> str:
    """Hash of this module's and every declaration's source (names the on-disk cache entry)."""
    digest = hashlib.sha256(inspect.getsource(sys.modules[__name__]).encode())
    for source in (*_DECLARATIONS, _chain, _bindings):
        digest.update(inspect.getsource(source).encode())
    for record_type in _BLOCK_RECORDS:
        digest.update(_rows_source(record_type).encode())
    return digest.hexdigest()[:16]


def compile_cached(target, cache: bool = True, **options):
    """``numba.njit(target, **options)``, cached on disk where a cache directory is writable, else in memory.

    The one place the workbench compiles numba code (the simulator's kernel here, the learner's in
    :mod:`rl.mlp_kernels`). Where numba finds no cache locator (no writable cache directory) it warns and
    compiles in memory.
    """
    if cache:
        try:
            return numba.njit(cache=True, **options)(target)
        except RuntimeError as exc:             # no cache locator: no writable cache directory
            warnings.warn(f"numba cannot cache {target.__name__} ({exc}); it is compiled in memory",
                          RuntimeWarning, stacklevel=2)
    return numba.njit(**options)(target)


class Compiled:
    """A function compiled with :func:`compile_cached` on first call; a cache directory that stops being writable
    between import and that first compilation (numba then raises ``OSError`` while saving) costs a warning and an
    in-memory compilation.

    Parameters
    ----------
    target : function
        The Python function to compile (numba's nopython subset).
    **options
        ``numba.njit`` options (``fastmath``, ``error_model``, ...).

    Attributes
    ----------
    dispatcher : numba dispatcher
    """

    def __init__(self, target, **options):
        self.target, self.options = target, options
        self.dispatcher = compile_cached(target, **options)

    def __call__(self, *args):
        try:
            return self.dispatcher(*args)
        except OSError as exc:
            warnings.warn(f"numba could not save {self.target.__name__} to its cache ({exc}); compiling it in memory",
                          RuntimeWarning, stacklevel=2)
            self.dispatcher = compile_cached(self.target, cache=False, **self.options)
            return self.dispatcher(*args)


def _compile(func, **options) -> Compiled | None:
    """:class:`Compiled` of ``func`` (:func:`_simulate_period` or :func:`window_reward_terms`) with the declarations
    it calls bound to their compiled versions, under a name that carries :func:`_fingerprint` (which names its
    on-disk cache entry), with ``numba.njit`` ``options``; None without numba."""
    if numba is None:
        return None
    target = _bound(func)
    target.__qualname__ = f"{func.__name__}_{_fingerprint()}"
    return Compiled(target, **options)


def _prune_cache(compiled: Compiled | None, name: str) -> None:
    """Delete the cache entries of function ``name`` with other fingerprints (earlier versions of the declarations)."""
    dispatcher = getattr(compiled, "dispatcher", None)
    path = getattr(getattr(dispatcher, "_cache", None), "_cache_path", None)
    current = dispatcher.py_func.__qualname__ if dispatcher is not None else None
    if not path or not current:
        return
    try:
        for entry in os.listdir(path):
            if entry.startswith(f"kernel.{name}_") and not entry.startswith(f"kernel.{current}-"):
                os.remove(os.path.join(path, entry))
    except OSError:
        pass


#: The decision period allocates nothing and only reads and writes the caller's arrays, which the caller holds for
#: the whole call, so it is compiled without numba's runtime (``_nrt=False``): with the runtime, every array argument
#: costs a runtime object at the call, and every array a record field or a view yields in the body an atomic
#: increment and decrement of its reference count, together more time than the period's arithmetic at one episode.
_simulate = _compile(_simulate_period, _nrt=False)
_rewards = _compile(window_reward_terms)
_prune_cache(_simulate, _simulate_period.__name__)
_prune_cache(_rewards, window_reward_terms.__name__)


def _block_of(record: tuple) -> np.ndarray:
    """The ``(len(record), n)`` array whose rows are ``record``'s fields, in order (views of it).

    Raises
    ------
    ValueError
        Where the fields are not the rows of one array.
    """
    block = record[0].base
    if block is None or block.ndim != 2 or block.shape[0] != len(record) or not block.flags.c_contiguous or any(
            field.base is not block or field.ctypes.data != row.ctypes.data for field, row in zip(record, block)):
        raise ValueError(f"the fields of {type(record).__name__} are not the rows of one C-contiguous array")
    return block


def plain_chain(chain: Chain) -> tuple:
    """The records of ``chain`` as the compiled period takes them: one block per record of :data:`_BLOCK_RECORDS`
    (:func:`_block_of`: their fields must be the rows of one array), the rest as plain tuples. Views of the same
    arrays: the caller builds this once per set of records and passes it to every :func:`simulate_period`."""
    st, subject, m, h, inp, sums = chain
    return (_block_of(st), _block_of(subject), (_block_of(m.loops), tuple(m.table), tuple(m.const), m.index),
            (_block_of(h.loops), tuple(h.table), tuple(h.const), h.index), tuple(inp), _block_of(sums))


def simulate_period(records: tuple, sensor_decimation: int, estimators: tuple, amplitude_rad: float,
                    frequency_hz: float) -> None:
    """Run the compiled decision period of every episode (:func:`rl.chain.decision_period`), compiling on first use.

    Parameters
    ----------
    records : tuple
        :func:`plain_chain` of the :class:`rl.chain.Chain`, advanced in place (``chain.inputs.reference``: a
        ``(steps,)`` buffer the kernel fills with each episode's reference).
    sensor_decimation : int
        Servo samples per estimator update.
    estimators : tuple
        ``(EstimatorArrays, MMAEArrays, out (3, n))``: the estimators' arrays, advanced in place, and the
        estimated angle, velocity and human torque after the period.
    amplitude_rad, frequency_hz : float
        The reference :func:`submodels.servo.reference_sine`.
    """
    ea, mm, out = estimators
    plain_estimators = ((*ea[:10], tuple(ea.const), ea.work), tuple(mm), out)
    _simulate(records, sensor_decimation, plain_estimators, amplitude_rad, frequency_hz)


def reward_terms(position_deg: np.ndarray, reference_deg: np.ndarray, indicator: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`window_reward_terms` compiled (compiling on first use)."""
    return _rewards(position_deg, reference_deg, indicator)
