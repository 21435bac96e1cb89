"""The compiled decision period (rl.kernel) against the numpy reference path of BatchedRehabSim."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import warnings

import numpy as np
import pytest

import rl.kernel as kernel
from rl.simulator import BatchedRehabSim, EnvConfig
from submodels.biofeedback import FOPDT, SOPDT
from submodels.errors import ConfigError
from submodels.plant import PedalParams
from submodels.subject import SubjectModel

pytestmark = pytest.mark.skipif(kernel.numba is None, reason="numba is not installed")

TOL = 1e-9
NONLINEAR = SubjectModel(plant=PedalParams(coulomb_friction_nm=0.3, gravity_torque_nm=1.5))
#: a range of motion inside the reference's +-15 deg: episodes hit a stop and restart
STOPS = SubjectModel(plant=PedalParams(rom_plantar_rad=math.radians(14.0), rom_dorsi_rad=math.radians(13.0),
                                       coulomb_friction_nm=0.2, gravity_torque_nm=0.5))


def _pair(setting, estimator, subjects, n, seed, **config):
    cfg = EnvConfig(estimator=estimator, **config)
    ref = BatchedRehabSim(setting, n_envs=n, seed=seed, config=cfg, subjects=subjects, kernel="numpy")
    fast = BatchedRehabSim(setting, n_envs=n, seed=seed, config=cfg, subjects=subjects, kernel="compiled")
    assert not ref.compiled and fast.compiled
    return ref, fast


def _flat(outputs) -> np.ndarray:
    """Every value a step returns (observations, reward, flags, each info entry), as one vector."""
    *arrays, info = outputs
    return np.concatenate([np.asarray(a, dtype=float).ravel() for a in arrays]
                          + [np.asarray(info[k], dtype=float).ravel() for k in sorted(info)])


def _run_lockstep(ref, fast, decisions, seed):
    """Step both with the same random actions; every output and the true state agree to 1e-9.

    Returns the number of episode ends (stops and time limits).
    """
    rng = np.random.default_rng(seed)
    ends = 0
    got_ref, got_fast = [], []
    for k in range(decisions):
        a_h, a_m = rng.integers(0, 5, ref.n), rng.integers(0, ref.n_machine_actions, ref.n)
        given = a_h.copy(), a_m.copy()
        if k % 2:           # either steps first with the same action arrays: neither may change them
            out_fast, out_ref = fast.step(a_h, a_m), ref.step(a_h, a_m)
        else:
            out_ref, out_fast = ref.step(a_h, a_m), fast.step(a_h, a_m)
        np.testing.assert_array_equal(a_h, given[0], err_msg=f"human actions changed at decision {k}")
        np.testing.assert_array_equal(a_m, given[1], err_msg=f"machine actions changed at decision {k}")
        assert sorted(out_ref[5]) == sorted(out_fast[5]), f"info keys at decision {k}"
        got_ref.append(_flat(out_ref))
        got_fast.append(_flat(out_fast))
        ends += int(out_ref[5]["done"].sum())
    for k, (x, y) in enumerate(zip(got_ref, got_fast)):
        assert x.shape == y.shape, f"outputs at decision {k}"
        np.testing.assert_allclose(y, x, rtol=0.0, atol=TOL, err_msg=f"outputs at decision {k}")
    state_ref, state_fast = ref.state_summary(), fast.state_summary()
    for key, x in state_ref.items():
        np.testing.assert_allclose(state_fast[key], x, rtol=0.0, atol=TOL, err_msg=f"state {key}")
    return ends


@pytest.mark.parametrize("estimator", ["kalman", "finite_difference"])
@pytest.mark.parametrize("setting", range(1, 9))
def test_compiled_equals_numpy_with_friction_gravity_and_stops(setting, estimator):
    """A full episode (300 decisions) with plant terms, stops and automatic resets (linear subjects too)."""
    ref, fast = _pair(setting, estimator, [NONLINEAR, STOPS, SubjectModel()], 3, setting, initial_angle_std_deg=2.0)
    assert ref._table.nonlinear
    ends = _run_lockstep(ref, fast, ref.config.max_agent_steps, seed=100 + setting)
    assert ends >= 3                            # every episode ended at least once (stop or time limit)


@pytest.mark.parametrize("setting, estimator", [(4, "kalman"), (7, "finite_difference")])
def test_compiled_equals_numpy_linear_plant(setting, estimator):
    """The linear plant (the friction / gravity term not evaluated at all), a full episode."""
    ref, fast = _pair(setting, estimator, None, 2, 50 + setting)
    assert not ref._table.nonlinear
    _run_lockstep(ref, fast, ref.config.max_agent_steps, seed=setting)


def test_numpy_path_when_forced_or_without_numba(monkeypatch):
    monkeypatch.setenv(kernel.KERNEL_ENV, "numpy")
    assert not BatchedRehabSim(1, n_envs=2).compiled
    monkeypatch.setenv(kernel.KERNEL_ENV, "compiled")
    assert BatchedRehabSim(1, n_envs=2).compiled
    monkeypatch.setenv(kernel.KERNEL_ENV, "fast")
    with pytest.raises(ConfigError):
        BatchedRehabSim(1, n_envs=2)
    monkeypatch.delenv(kernel.KERNEL_ENV)
    monkeypatch.setattr(kernel, "numba", None)
    monkeypatch.setattr(kernel, "_warned_no_numba", False)
    with pytest.warns(RuntimeWarning, match="numba is not installed"):
        sim = BatchedRehabSim(1, n_envs=2, seed=4)
    assert not sim.compiled
    with warnings.catch_warnings():
        warnings.simplefilter("error")              # warned once per process
        assert not BatchedRehabSim(1, n_envs=2).compiled
    with pytest.raises(ConfigError, match="needs numba"):
        BatchedRehabSim(1, n_envs=2, kernel="compiled")
    oh, _, r, *_ = sim.step(np.array([4, 0]), np.array([1, 0]))     # the numpy path runs
    assert np.isfinite(oh).all() and np.isfinite(r).all()


#: a bank of biofeedback sub-models for the multiple-model estimator: the subjects' own, a weaker and slower
#: FOPDT and a second-order one (so the posterior moves between them)
MODEL_BANK = (SubjectModel().biofeedback, FOPDT(gain_n=10.0, time_constant_s=0.2, delay_s=0.25),
              SOPDT(gain_n=25.0, natural_frequency_rad_s=9.0, damping_ratio=0.8, delay_s=0.15))


@pytest.mark.parametrize("setting, estimator", [(2, "kalman"), (5, "finite_difference"), (8, "kalman")])
def test_compiled_equals_numpy_with_the_multiple_model_estimator(setting, estimator):
    """The observation's model probabilities (and everything else) over a full episode, plant terms and stops on."""
    cfg = EnvConfig(estimator=estimator, initial_angle_std_deg=2.0)
    subjects = [NONLINEAR, STOPS, SubjectModel()]
    ref, fast = (BatchedRehabSim(setting, n_envs=3, seed=setting, config=cfg, subjects=subjects,
                                 observed_model_bank=MODEL_BANK, kernel=k) for k in ("numpy", "compiled"))
    assert fast.compiled and not ref.compiled and fast.obs_dim_human == 5 + len(MODEL_BANK)
    _run_lockstep(ref, fast, ref.config.max_agent_steps - 5, seed=200 + setting)   # (stops restart episodes)
    p = fast.model_probabilities
    np.testing.assert_allclose(p.sum(axis=1), 1.0, atol=1e-12)
    assert p.max() > 0.6 and p.min() < 0.3                              # the posterior moved away from the prior
    for f_ref, f_fast in zip(ref.mmae.filters, fast.mmae.filters):     # the filters' states and ages too
        np.testing.assert_allclose(f_fast.x, f_ref.x, rtol=0.0, atol=TOL)
        np.testing.assert_array_equal(f_fast.age, f_ref.age)


def test_multiple_model_estimator_with_a_linear_plant():
    """Two full episodes: the time limit restarts every episode (the estimator's reset) once."""
    ref, fast = (BatchedRehabSim(4, n_envs=2, seed=9, observed_model_bank=MODEL_BANK[:2], kernel=k)
                 for k in ("numpy", "compiled"))
    assert not ref._table.nonlinear and fast.compiled
    assert _run_lockstep(ref, fast, 2 * ref.config.max_agent_steps - 3, seed=4) == 2


def test_no_writable_cache_directory_compiles_in_memory():
    """Where numba finds no cache directory (no locator), importing the kernel warns and does not fail."""
    code = ("import warnings\n"
            "with warnings.catch_warnings(record=True) as w:\n"
            "    warnings.simplefilter('always')\n"
            "    import rl.kernel as k\n"
            "assert any('compiled in memory' in str(x.message) for x in w), [str(x.message) for x in w]\n"
            "assert type(k._simulate.dispatcher._cache).__name__ == 'NullCache'\n"
            "print('ok')\n")
    env = {**os.environ, "NUMBA_CACHE_LOCATOR_CLASSES": "IPythonCacheLocator"}   # none fits a plain file
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().endswith("ok")


def test_fingerprint_names_the_cache_entry():
    assert kernel._simulate.dispatcher.py_func.__qualname__ == f"_simulate_period_{kernel._fingerprint()}"


def test_the_compiled_period_takes_each_record_as_the_rows_of_one_array():
    """The simulator's records are views of blocks (the kernel passes one array per record); a record whose fields
    are separate arrays is refused, and each generated row constructor keeps the record's field order."""
    sim = BatchedRehabSim(4, n_envs=3, seed=0, kernel="compiled")
    sim.step(np.zeros(3, dtype=int), np.zeros(3, dtype=int))
    plain = kernel.plain_chain(sim._period_records())
    assert plain[0] is sim._state_block.block and plain[1].shape == (len(sim.p), 3)
    np.testing.assert_array_equal(plain[1][list(type(sim.p)._fields).index("dp_max")], sim.p.dp_max)
    with pytest.raises(ValueError, match="PlantState are not the rows of one C-contiguous array"):
        kernel._block_of(kernel.PlantState(*(np.zeros(3) for _ in kernel.PlantState._fields)))
    block = np.arange(2.0 * len(kernel.PeriodSums._fields)).reshape(-1, 2)
    rows = kernel._ROWS[kernel.PeriodSums](block)
    assert type(rows).__name__ == "PeriodSums" and rows.hit.tolist() == block[-1].tolist()
    rows.peak_motor[0] = -1.0                                    # views: the kernel's writes reach the block
    assert block[kernel.PeriodSums._fields.index("peak_motor"), 0] == -1.0


def test_the_compiled_period_runs_without_numbas_runtime():
    """The decision period allocates nothing, so it is compiled without numba's runtime (no reference counting of
    the arrays its records hold, no runtime object per array argument)."""
    assert kernel._simulate.dispatcher.targetoptions.get("_nrt") is False
