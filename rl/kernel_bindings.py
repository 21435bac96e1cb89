"""The simulator's arrays as the records the compiled decision period takes (:mod:`rl.kernel`, :mod:`rl.chain`).

:class:`ArrayBlock` makes attributes of the simulator and of its controller banks rows of one
array (views), so the kernel's in-place updates are their new state; the bindings give the
estimators' arrays as named records (:class:`EstimatorArrays`, :class:`MMAEArrays`), read through
the estimators' public accessors (:meth:`submodels.estimation.kalman.BatchedKalmanFilter.gains_for`,
:meth:`~submodels.estimation.kalman.BatchedKalmanFilter.advanced`, ``ControllerBank.gain_table``).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from rl.chain import PeriodSums, PidLoops, PlantState
from submodels.controllers import ControllerBank
from submodels.estimation.observers import FiniteDifferenceEstimator

#: Fields of the plant-state record (:class:`rl.chain.PlantState`), attributes of the simulator.
STATE_FIELDS = PlantState._fields
#: Fields of a controller bank's loops (:class:`rl.chain.PidLoops`), attributes of the bank.
BANK_FIELDS = PidLoops._fields
#: Fields of the period sums the kernel returns (:class:`rl.chain.PeriodSums`).
STAT_FIELDS = PeriodSums._fields
ESTIMATOR_FINITE_DIFFERENCE, ESTIMATOR_KALMAN = 0, 1


class ArrayBlock:
    """One ``(k, n)`` array whose rows are attributes of other objects, for the kernel to advance in place.

    :meth:`gather` makes each attribute a view of its row (copying in the values of an attribute
    that numpy code has rebound since), so the kernel's in-place updates are the objects' new
    state without copying back, and numpy code that updates the attributes in place (resets,
    bumpless switching) updates the block.

    Parameters
    ----------
    slots : sequence of (object, str)
        The owner and attribute name of each row; each attribute an array of shape ``(n,) + trailing``.
    n : int
    trailing : tuple of int
    dtype : numpy dtype
    """

    def __init__(self, slots, n: int, trailing: tuple[int, ...] = (), dtype: Any = float):
        self.slots = tuple(slots)
        self.block = np.zeros((len(self.slots), n) + tuple(trailing), dtype=dtype)
        self._views = tuple(self.block[i] for i in range(len(self.slots)))

    @property
    def views(self) -> tuple[np.ndarray, ...]:
        """The rows, one per slot (what the attributes are after :meth:`gather`)."""
        return self._views

    def gather(self) -> np.ndarray:
        for (owner, name), view in zip(self.slots, self._views):
            current = getattr(owner, name)
            if current is not view:
                view[...] = current
                setattr(owner, name, view)
        return self.block


def bank_binding(bank: ControllerBank, n: int) -> tuple[ArrayBlock, Any, Any]:
    """``(loops, gain table, constants)`` of a bank for :class:`rl.chain.Bank`: its loops' attributes
    (:data:`BANK_FIELDS`) as one block, its sub-controllers' gains and its constants (public accessors)."""
    table = type(bank.gain_table)(*(np.ascontiguousarray(a, dtype=float) for a in bank.gain_table))
    return ArrayBlock([(bank, k) for k in BANK_FIELDS], n), table, bank.constants


class KalmanConstants(NamedTuple):
    """The pedal-state estimator's constants the kernel reads (of :class:`FiniteDifferenceEstimator`: lever, dt)."""

    lo: float
    hi: float
    apply_stops: bool
    nonlinear: bool
    coulomb: float
    gravity: float
    w_c: float
    lever: float
    dt_s: float


class EstimatorArrays(NamedTuple):
    """The pedal-state estimator's arrays as the kernel advances them (placeholders for the finite difference)."""

    kind: int
    prev: np.ndarray
    x: np.ndarray
    age: np.ndarray
    gains: np.ndarray
    f: np.ndarray
    b: np.ndarray
    h: np.ndarray
    x_prior: np.ndarray
    innovation: np.ndarray
    const: KalmanConstants
    work: np.ndarray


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
            self.const = KalmanConstants(0.0, 0.0, False, False, 0.0, 0.0, 1.0, estimator.lever_arm_m, estimator.dt_s)
            self._unused = (np.zeros((n, 1)), np.zeros(n, dtype=np.int64), np.zeros((1, 1, 1)), np.zeros((n, 1)),
                            np.zeros((n, 1)))
            self._work = np.zeros((2, 1))
            return
        m = estimator.model
        plant = m.plant
        lo, hi = plant.angle_limits_rad
        self.kind = ESTIMATOR_KALMAN
        self.matrices = tuple(np.ascontiguousarray(a, dtype=float) for a in (m.F, m.B, m.H))
        self.const = KalmanConstants(lo, hi, bool(m.config.apply_stops), not plant.is_linear,
                                     plant.coulomb_friction_nm, plant.gravity_torque_nm, plant.coulomb_smoothing_rad_s,
                                     m.lever_arm_m, m.dt_s)
        self._prev = np.zeros(n)
        self._work = np.zeros((2, max(m.F.shape[0], m.H.shape[0])))

    def args(self, n_updates: int) -> EstimatorArrays:
        """The arrays for a period of ``n_updates`` sensor samples."""
        est = self.estimator
        if self.kind == ESTIMATOR_FINITE_DIFFERENCE:
            x, age, gains, x_prior, innovation = self._unused
            return EstimatorArrays(self.kind, est.prev, x, age, gains, *self.matrices, x_prior, innovation, self.const,
                                   self._work)
        f = est.filter
        gains = f.gains_for(n_updates)
        return EstimatorArrays(self.kind, self._prev, f.x, f.age, gains, *self.matrices, f.x_prior, f.innovation,
                               self.const, self._work)

    def done(self, n_updates: int) -> None:
        """The numpy filter's bookkeeping after the kernel advanced it ``n_updates`` cycles."""
        if self.kind == ESTIMATOR_KALMAN:
            self.estimator.filter.advanced(n_updates)


class MMAEArrays(NamedTuple):
    """The multiple-model estimator's arrays as the kernel advances them (:meth:`MMAEBinding.args`): per sub-model
    ``i`` its filter's matrices, gain schedule (padded), and states over episodes."""

    enabled: bool
    indicator: np.ndarray
    v_window: np.ndarray
    f: np.ndarray
    b_index: np.ndarray
    b_value: np.ndarray
    h: np.ndarray
    gains: np.ndarray
    s_inv: np.ndarray
    log_det: np.ndarray
    x: np.ndarray
    x_prior: np.ndarray
    innovation: np.ndarray
    age: np.ndarray
    probabilities: np.ndarray
    work: np.ndarray
    floor: float


class MMAEBinding:
    """The multiple-model estimator's arrays (:class:`submodels.estimation.BatchedMMAE`) as one kernel argument.

    Its filters' states, prior states, innovations and ages are blocks over the bank (views, as
    :class:`ArrayBlock`); their gain schedules are padded to one length with each one's last row
    (the row the numpy filter uses from that age on). Without an estimator (``mmae`` None) the
    argument is a placeholder of the same types that the kernel does not touch.

    Parameters
    ----------
    mmae : BatchedMMAE or None
    n : int
        Number of episodes.
    """

    def __init__(self, mmae: Any, n: int):
        self.mmae = mmae
        if mmae is None:
            self._blocks = ()
            self._fixed = (np.zeros((n, 1)), np.zeros((1, 1, 1)), np.zeros((1, 1, 2), dtype=np.int64),
                           np.zeros((1, 1)), np.zeros((1, 1, 1)))
            self._schedule = (np.zeros((1, 1, 1, 1)), np.zeros((1, 1)), np.zeros((1, 1)))
            self._state = (np.zeros((1, n, 1)), np.zeros((1, n, 1)), np.zeros((1, n, 1)),
                           np.zeros((1, n), dtype=np.int64))
            self._work = np.zeros((5, 1))
            return
        filters = mmae.filters
        nx = filters[0].model.dim_x
        self._blocks = tuple(ArrayBlock([(f, name) for f in filters], n, shape, dtype) for name, shape, dtype in
                             (("x", (nx,), float), ("x_prior", (nx,), float), ("innovation", (1,), float),
                              ("age", (), np.int64)))
        stacked = {k: np.ascontiguousarray(np.stack([getattr(f.model, k) for f in filters]), float) for k in "FBH"}
        # B u over the indicator window: B's nonzero entries (each sub-model's delayed ZOH columns), row by row
        nonzero = [np.argwhere(b != 0.0) for b in stacked["B"]]
        width = max(1, max(len(ij) for ij in nonzero))
        b_index, b_value = np.zeros((len(filters), width, 2), dtype=np.int64), np.zeros((len(filters), width))
        for i, ij in enumerate(nonzero):          # padding: 0 x v[0] added to row 0, which changes nothing
            b_index[i, :len(ij)], b_value[i, :len(ij)] = ij, stacked["B"][i][tuple(ij.T)]
        self._fixed = (None, stacked["F"], b_index, b_value, stacked["H"])
        self._lengths: tuple[int, ...] = ()
        self._work = np.zeros((5, max(nx, len(filters))))

    def _schedules(self, n_updates: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Gains (M, L, nx, 1), ``1/S`` (M, L) and ``log(2 pi S)`` (M, L), covering the next ``n_updates`` ages."""
        for f in self.mmae.filters:
            f.gains_for(n_updates)
        scheds = [f.schedule for f in self.mmae.filters]
        lengths = tuple(len(sc.K) for sc in scheds)
        if lengths != self._lengths:
            rows = np.arange(max(lengths))

            def padded(table_of):
                return np.ascontiguousarray(np.stack([table_of(sc)[np.minimum(rows, len(sc.K) - 1)] for sc in scheds]))

            self._schedule = (padded(lambda sc: sc.K), padded(lambda sc: sc.S_inv[:, 0, 0]),
                              padded(lambda sc: sc.log_det_2pi_S))
            self._lengths = lengths
        return self._schedule

    def args(self, indicator: np.ndarray, n_updates: int) -> MMAEArrays:
        """The arrays for a period of ``n_updates`` sensor samples showing ``indicator``."""
        if self.mmae is None:
            return MMAEArrays(False, indicator, *self._fixed, *self._schedule, *self._state, self._fixed[0],
                              self._work, 0.0)
        m = self.mmae
        if not (m.probabilities.flags.c_contiguous and m.probabilities.dtype == np.float64):
            m.probabilities = np.ascontiguousarray(m.probabilities, dtype=float)
        return MMAEArrays(True, indicator, m.v_window, *self._fixed[1:], *self._schedules(n_updates),
                          *(b.gather() for b in self._blocks), m.probabilities, self._work, m.floor)

    def done(self, n_updates: int) -> np.ndarray | None:
        """The numpy filters' bookkeeping after the kernel advanced them; the posterior probabilities (a copy)."""
        if self.mmae is None:
            return None
        for f in self.mmae.filters:
            f.advanced(n_updates)
        return self.mmae.probabilities.copy()


__all__ = ["STATE_FIELDS", "BANK_FIELDS", "STAT_FIELDS", "ArrayBlock", "bank_binding", "KalmanConstants",
           "EstimatorArrays", "EstimatorBinding", "MMAEArrays", "MMAEBinding"]
