"""The one rollout (rl.rollout): equal to a hand-written loop over BatchedRehabSim.step, with the
alive mask of episodes that ended, the recorded signals, and the greedy actors of an actors file."""

from __future__ import annotations

import numpy as np
import pytest

from rl.evaluate import fixed_policy, random_policy
from rl.numpy_policy import ActorsFile, NumpyActor
from rl.rollout import TRACE_SIGNALS, Rollout, actors_policy, actors_rollout, greedy_trace
from rl.simulator import BatchedRehabSim, EnvConfig
from submodels.errors import ConfigError
from submodels.settings import Setting, load_setting
from workbench.report_traces import simulate_trace

SHORT = EnvConfig(episode_s=3.0)          # 30 decisions per episode


def test_rollout_equals_a_hand_written_loop():
    setting = load_setting(4)
    ro = Rollout(fixed_policy(3, 1), setting, env_config=SHORT, episodes=3, seed=11)
    steps = list(ro)
    sim = BatchedRehabSim(setting, n_envs=3, seed=11, config=SHORT)
    obs_h, _ = sim.reset(seed=11)
    np.testing.assert_array_equal(ro.first_obs["human"], obs_h)
    assert len(steps) == 30 and [s.index for s in steps] == list(range(30))
    for s in steps:
        _, _, r, te, tr, info = sim.step(np.full(3, 3), np.full(3, 1))
        np.testing.assert_array_equal(s.reward, r)
        np.testing.assert_array_equal(s.terminated, te)
        np.testing.assert_array_equal(s.truncated, tr)
        for k in ("tracking_sq_error_deg2", "human_action_sq_n2", "angle_deg", "motor_torque_nm"):
            np.testing.assert_array_equal(s.info[k], info[k])
        assert s.alive.all()
    assert (ro.lengths == 30).all() and ro.truncated.all() and not ro.terminated.any()


def test_ended_episodes_leave_the_alive_mask_and_the_rollout_stops_when_all_ended():
    setting = load_setting(1)                   # random actions on setting 1 hit the range-of-motion stops
    ro = Rollout(random_policy(2, seed=3), setting, episodes=6, seed=2)
    steps = list(ro)
    assert ro.terminated.any()
    ended = np.zeros(6, dtype=bool)
    for s in steps:
        np.testing.assert_array_equal(s.alive, ~ended)
        ended |= s.terminated | s.truncated
    assert ended.all() and steps[-1].alive.any()
    np.testing.assert_array_equal(ro.lengths, [sum(s.alive[i] for s in steps) for i in range(6)])
    np.testing.assert_array_equal(ro.terminated | ro.truncated, np.ones(6, dtype=bool))


def test_record_stacks_the_per_decision_signals():
    ro = Rollout(fixed_policy(2, 0), load_setting(2), env_config=EnvConfig(episode_s=1.0), episodes=2, seed=5)
    rec = ro.record(["time_s", "indicator"])
    assert rec["time_s"].shape == (10, 2) and (rec["indicator"] == 0.0).all()
    np.testing.assert_allclose(rec["time_s"][:, 0], np.arange(1, 11) * 0.1)


def _actors(n_machine: int, seed: int = 0) -> dict[str, NumpyActor]:
    rng = np.random.default_rng(seed)

    def actor(obs_dim: int, n_actions: int) -> NumpyActor:
        w = (rng.normal(size=(8, obs_dim)), rng.normal(size=(n_actions, 8)))
        return NumpyActor(w, (rng.normal(size=8), rng.normal(size=n_actions)), ("tanh", "none"),
                          np.zeros(obs_dim), np.ones(obs_dim))

    return {"human": actor(5, 5), "machine": actor(6, n_machine)}


def test_greedy_actors_trace(tmp_path):
    setting = load_setting(3)
    actors = _actors(len(setting.machine_pid))
    path = ActorsFile(actors, setting.to_dict(), EnvConfig(episode_s=2.0).to_dict()).save(tmp_path / "actors.json")
    obs = {"human": np.ones((4, 5)), "machine": np.ones((4, 6))}
    act = actors_policy(actors)(obs)
    np.testing.assert_array_equal(act["machine"], actors["machine"].act(obs["machine"]))
    rec = greedy_trace(path, seed=3)
    assert set(rec["signals"]) == set(TRACE_SIGNALS) and rec["setting"] == 3 and rec["n_machine_pid"] == 2
    n = len(rec["signals"]["time_s"])
    assert 0 < n <= 20 and rec["completed"] == (n == 20)
    ro = actors_rollout(path, seed=3)
    want = [(int(s.actions["machine"][0]), float(s.info["angle_deg"][0])) for s in ro]
    assert [(int(m), a) for m, a in zip(rec["signals"]["machine_pid_index"], rec["signals"]["angle_deg"])] == want
    tr = simulate_trace(path, seed=3, subject="x")
    assert tr.subject == "x" and tr.setting == "3" and list(tr.angle_deg) == rec["signals"]["angle_deg"]
    with pytest.raises(ConfigError, match="machine actor has 2 actions"):
        actors_rollout(path, setting=Setting.from_dict({**setting.to_dict(),
                                                        "machine_pid": [[1, 0, 0], [2, 0, 0], [3, 0, 0]]}))
