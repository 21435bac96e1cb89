"""The batched simulator's decision-rate bookkeeping: what a step returns, the indicator history, the action checks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rl.simulator import BatchedRehabSim, EnvConfig
from submodels.biofeedback import FOPDT
from submodels.errors import ConfigError
from submodels.plant import PedalParams
from submodels.subject import SubjectModel

#: a range of motion inside the reference's +-15 deg: episodes hit a stop and restart
STOPS = SubjectModel(plant=PedalParams(rom_plantar_rad=math.radians(14.0), rom_dorsi_rad=math.radians(13.0)))
#: indicator delays of 0, 1 and 3 whole decision periods (and a remainder)
DELAYED = [SubjectModel(biofeedback=FOPDT(gain_n=20.0, time_constant_s=0.2, delay_s=d)) for d in (0.05, 0.15, 0.35)]


def _walk(sim: BatchedRehabSim, decisions: int, seed: int):
    """Step ``sim`` with random actions; yields each step's outputs."""
    rng = np.random.default_rng(seed)
    for _ in range(decisions):
        yield sim.step(rng.integers(0, sim.n_human_actions, sim.n), rng.integers(0, sim.n_machine_actions, sim.n))


@pytest.mark.parametrize("kernel", ["compiled", "numpy"])
def test_later_steps_leave_the_returned_arrays_alone(kernel):
    """Callers keep what a step returns: no later step (nor a restart) writes into it."""
    cfg = EnvConfig(episode_s=2.0, initial_angle_std_deg=2.0, human_min_hold_s=0.0)
    sim = BatchedRehabSim(2, n_envs=4, seed=3, config=cfg, subjects=[STOPS, SubjectModel()],
                          observed_model_bank=[SubjectModel().biofeedback, DELAYED[2].biofeedback], kernel=kernel)
    kept, ends = [], 0
    for out in _walk(sim, 45, seed=1):
        *arrays, info = out
        # without a hold the level shown is the one asked for, in the rows of restarted episodes too
        np.testing.assert_array_equal(info["indicator"], info["indicator_requested"])
        arrays += list(info.values())
        kept.append([(a, np.array(a, copy=True)) for a in arrays])
        ends += int(info["done"].sum())
    assert ends > sim.n                          # stops and time limits restarted episodes
    for k, pairs in enumerate(kept):
        for returned, copy in pairs:
            np.testing.assert_array_equal(returned, copy, err_msg=f"an array returned at decision {k} changed")


def test_the_delay_sees_the_indicators_of_earlier_decisions():
    """``v_before`` / ``v_jump`` of each period: the shown indicators ``q + 1`` and ``q`` decisions back
    (``q`` whole periods of the episode's delay), rest before its episode began."""
    sim = BatchedRehabSim(2, n_envs=6, seed=2, config=EnvConfig(episode_s=1.5), subjects=DELAYED, kernel="numpy")
    seen = []
    period = sim._simulate_period

    def spy(v_before, v_jump, *args):
        seen.append((v_before.copy(), v_jump.copy()))
        return period(v_before, v_jump, *args)

    sim._simulate_period = spy
    history = [[] for _ in range(sim.n)]         # shown indicators of each running episode, newest first
    for k, out in enumerate(_walk(sim, 40, seed=5)):
        info = out[-1]
        lag = sim._table.arrays["delay"][info["subject_index"]] // sim.config.agent_decimation
        v_before, v_jump = seen[k]
        for e in range(sim.n):
            history[e].insert(0, info["indicator"][e])
            padded = history[e] + [0.0] * (lag[e] + 2)
            assert v_before[e] == padded[lag[e] + 1] and v_jump[e] == padded[lag[e]] - padded[lag[e] + 1], (k, e)
            if info["done"][e]:
                history[e] = []
    assert len(set(sim.subject_index.tolist())) > 1


def test_actions_out_of_range_are_refused():
    sim = BatchedRehabSim(4, n_envs=3)
    for human, machine, column in (([0, -1, 2], [0, 0, 0], "human action"), ([0, 1, 5], [0, 0, 0], "human action"),
                                   ([0, 1, 2], [0, -1, 0], "machine action"), ([0, 1, 2], [0, 2, 0], "machine action")):
        with pytest.raises(ConfigError, match=f"{column} must be in 0.."):
            sim.step(np.array(human), np.array(machine))
    sim.step(np.array([0, 4, 2]), np.array([1, 0, 1]))        # the ends of the ranges are actions


@pytest.mark.parametrize("kernel", ["compiled", "numpy"])
def test_an_ending_episodes_last_step_reports_its_period_means(kernel):
    """The step that ends an episode reports that period's torque means (the restart does not zero them): the same
    as a twin simulator whose episodes run longer, on the same seed and actions."""
    short, long = (BatchedRehabSim(4, n_envs=3, seed=5, config=EnvConfig(episode_s=s), kernel=kernel) for s in (1.0, 2.0))
    steps = short.config.max_agent_steps
    for k, (a, b) in enumerate(zip(_walk(short, steps, seed=2), _walk(long, steps, seed=2))):
        assert a[5]["done"].all() == (k == steps - 1)
        for key in ("machine_torque_nm", "human_pd_torque_nm", "motor_torque_nm", "tracking_sq_error_deg2"):
            np.testing.assert_array_equal(a[5][key], b[5][key], err_msg=f"{key} at decision {k}")
    assert np.all(a[5]["machine_torque_nm"] != 0.0)
