"""Training over a model bank (issue: the multiple-model core, used): draws by cluster weight, the MMAE
posterior in the observations, the same posterior online at deployment, and a tiny run end to end."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rl.numpy_policy import ActorsFile
from rl.ppo_config import PPOConfig
from rl.runs import TrainingRun
from rl.simulator import BatchedRehabSim, EnvConfig
from submodels.biofeedback import FOPDT
from submodels.errors import InputError
from submodels.settings import load_setting
from submodels.subject import SubjectModel
from workbench.robot.runtime import DeployConfig, DeployRuntime, _SessionState

WEAK = SubjectModel(subject="weak", biofeedback=FOPDT(gain_n=10.0, time_constant_s=0.09, delay_s=0.19))
STRONG = SubjectModel(subject="strong", biofeedback=FOPDT(gain_n=40.0, time_constant_s=0.12, delay_s=0.25))
TINY = PPOConfig(total_steps=2 * 4 * 30, num_envs=4, num_steps=30, num_minibatches=2, update_epochs=1, hidden_units=8)


def test_episodes_draw_their_subject_with_the_cluster_weights():
    w = np.array([0.5, 0.3, 0.2])
    sim = BatchedRehabSim(4, n_envs=6000, seed=7, subjects=[WEAK, STRONG, SubjectModel()], subject_weights=w)
    sim.reset()
    share = np.bincount(sim.subject_index, minlength=3) / sim.n
    sigma = np.sqrt(w * (1 - w) / sim.n)
    assert np.all(np.abs(share - w) < 4 * sigma), share


def test_the_runtime_computes_the_simulators_posterior_from_the_same_signals(tmp_path):
    cfg = EnvConfig(episode_s=2.0, human_min_hold_s=0.0,
                    observed_models=(WEAK.biofeedback.to_dict(), STRONG.biofeedback.to_dict()))
    sim = BatchedRehabSim(4, n_envs=1, seed=3, config=cfg, subjects=STRONG, kernel="numpy")
    seen = []
    update = sim.mmae.update

    def recording(indicator, dp):
        seen.append((float(indicator[0]), float(dp[0])))
        return update(indicator, dp)
    sim.mmae.update = recording
    obs, _ = sim.reset()
    rng = np.random.default_rng(0)
    posteriors = []
    for _ in range(cfg.max_agent_steps - 1):
        obs, *_ = sim.step(rng.integers(0, 5, 1), np.zeros(1, dtype=int))
        posteriors.append(obs[0, 5:].copy())
    actors = ActorsFile.load(_actors_file(tmp_path, cfg))
    rt = DeployRuntime(actors, DeployConfig("tcp://127.0.0.1:1", 1.0, tmp_path / "s.csv"), subject=STRONG)
    st = _SessionState()
    rt._update_posterior(st, 0.0)                            # the first sample: the prior
    np.testing.assert_array_equal(st.probabilities, [0.5, 0.5])
    every = cfg.agent_decimation // cfg.sensor_decimation
    for i, (indicator, dp) in enumerate(seen):
        st.indicator = indicator
        rt._update_posterior(st, dp)
        if (i + 1) % every == 0:
            np.testing.assert_allclose(st.probabilities, posteriors[i // every], rtol=0, atol=1e-12)
    assert len(seen) == every * len(posteriors) and posteriors[-1][1] > 0.9   # it tells the strong subject


def _actors_file(tmp_path, cfg: EnvConfig):
    """An actors file with random weights for ``cfg`` (5 + K and 6 + K observations)."""
    import torch

    from rl.export import export_actors
    from rl.ppo import DualAgentPPO

    torch.manual_seed(0)
    k = len(cfg.observed_models)
    ppo = DualAgentPPO({"human": 5 + k, "machine": 6 + k}, {"human": 5, "machine": 2}, TINY, seed=0)
    return export_actors(ppo, tmp_path / "actors.json", setting=load_setting(4), env_config=cfg)


@pytest.mark.slow
def test_train_over_a_bank_end_to_end(tmp_path):
    from rl.evaluate import evaluate_run
    from rl.train import train

    run = train(4, tmp_path / "run", model_bank=([WEAK, STRONG], [3, 1]), config=TINY,
                env_config=EnvConfig(episode_s=3.0), progress=False, log=lambda s: None)
    loaded = TrainingRun.load(tmp_path / "run")
    models, weights = loaded.population_obj()
    assert [m.subject for m in models] == ["weak", "strong"] and weights.tolist() == [0.75, 0.25]
    assert run.subject["subject"] == "weak" and len(loaded.env_config_obj().observed_models) == 2
    assert loaded.env_config["human_min_hold_s"] == pytest.approx(WEAK.biofeedback.response_time_s())
    actors = ActorsFile.load(tmp_path / "run" / "actors.json")
    assert actors.actors["human"].obs_dim == 7 and actors.actors["machine"].obs_dim == 8
    ev = evaluate_run(tmp_path / "run", episodes=4, seed=1)
    assert math.isfinite(ev.value) and ev.behaviour["rest_fraction"] is not None
    DeployRuntime(actors, DeployConfig("tcp://127.0.0.1:1", 1.0, tmp_path / "s.csv"), subject=WEAK)  # dims accepted
    with pytest.raises(Exception, match="not both"):
        train(4, tmp_path / "run2", model=WEAK, model_bank=([WEAK], [1]), config=TINY, progress=False,
              log=lambda s: None)


def test_a_hand_written_actors_file_with_a_bad_observed_model_is_refused(tmp_path):
    cfg = EnvConfig(observed_models=({"structure": "FOPDT", "params": {"gain_n": -1}},))
    with pytest.raises(InputError, match="observed_models"):
        cfg.observed_biofeedback()
