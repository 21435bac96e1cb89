"""Training over a model bank (issue: the multiple-model core, used): draws by cluster weight, the MMAE
posterior in the observations, the same posterior online at deployment, and a tiny run end to end."""

from __future__ import annotations

import json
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
from workbench import exit_codes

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


def test_the_runtimes_decision_observes_the_posterior_after_the_simulators_vector(tmp_path):
    """Both actors get the simulator's observation vector with the session's posterior at its end."""
    cfg = EnvConfig(observed_models=(WEAK.biofeedback.to_dict(), STRONG.biofeedback.to_dict()))
    rt = DeployRuntime(ActorsFile.load(_actors_file(tmp_path, cfg)),
                       DeployConfig("tcp://127.0.0.1:1", 1.0, tmp_path / "s.csv"), subject=STRONG)
    seen = {}

    class Recording:
        def __init__(self, name, actor):
            self.name, self.actor = name, actor

        def act(self, obs):
            seen[self.name] = obs.copy()
            return self.actor.act(obs)
    for name in ("human", "machine"):
        setattr(rt, f"{name}_actor", Recording(name, getattr(rt, f"{name}_actor")))
    st = _SessionState()
    st.probabilities = np.array([0.3, 0.7])
    rt._decide(st, theta_meas_deg=1.0, ref_deg=2.0, est_angle=0.01, est_vel=0.1, est_h=0.5)
    assert seen["human"].shape == (7,) and seen["machine"].shape == (8,)
    np.testing.assert_array_equal(seen["human"][5:], [0.3, 0.7])
    np.testing.assert_array_equal(seen["machine"][6:], [0.3, 0.7])
    assert seen["machine"][1] == pytest.approx(math.degrees(0.01))        # estimated angle, deg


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
    from rl.training import TrainOptions, train

    run = train(4, tmp_path / "run", model_bank=([WEAK, STRONG], [3, 1]), config=TINY,
                env_config=EnvConfig(episode_s=3.0), options=TrainOptions(progress=False, log=lambda s: None))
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
        train(4, tmp_path / "run2", model=WEAK, model_bank=([WEAK], [1]), config=TINY,
              options=TrainOptions(progress=False, log=lambda s: None))


def test_a_hand_written_actors_file_with_a_bad_observed_model_is_refused(tmp_path):
    cfg = EnvConfig(observed_models=({"structure": "FOPDT", "params": {"gain_n": -1}},))
    with pytest.raises(InputError, match="observed_models"):
        cfg.observed_biofeedback()


def test_a_perturbation_moves_the_features_by_exactly_its_draw():
    """gain x exp(d0), delay + d1, every rise time x exp(d2) (the bank's feature axes), for both structures."""
    from identification.bank import features
    from submodels.biofeedback import SOPDT

    for bio in (FOPDT(gain_n=20.0, time_constant_s=0.1, delay_s=0.2),
                SOPDT(gain_n=15.0, natural_frequency_rad_s=9.0, damping_ratio=0.8, delay_s=0.15)):
        m = SubjectModel(biofeedback=bio)
        moved = SubjectModel(biofeedback=bio.perturbed(math.exp(0.3), -0.05, math.exp(-0.2)))
        d = features(moved) - features(m)
        np.testing.assert_allclose(d[:2], [0.3, -0.05], atol=1e-12)
        assert abs(d[2] + 0.2) < 0.02        # t63 is read off a 1 ms simulation: within its resolution
        assert moved.biofeedback.rise_time_s() == pytest.approx(bio.rise_time_s() * math.exp(-0.2), abs=2e-3)
    assert FOPDT(delay_s=0.1).perturbed(1.0, -0.5, 1.0).delay_s == 0.0
    with pytest.raises(Exception, match="factors > 0"):
        FOPDT().perturbed(0.0, 0.0, 1.0)


def test_perturbed_population_shares_each_members_weight_and_draws_within_its_spread():
    from submodels.model_bank import perturbed_population

    spreads = np.array([[0.2, 0.03, 0.1], [0.0, 0.0, 0.0]])      # the second: a cluster of one
    models, w = perturbed_population([WEAK, STRONG], [0.75, 0.25], spreads, 400, seed=3)
    assert [m.subject for m in models[:3]] == ["weak", "strong", "weak~1"] and len(models) == 402
    np.testing.assert_allclose(w[:2], [0.75 / 401, 0.25])
    np.testing.assert_allclose(w.sum(), 1.0)
    copies = models[2:]
    ln_gain = np.log([m.biofeedback.gain_n for m in copies]) - math.log(WEAK.biofeedback.gain_n)
    delay = np.array([m.biofeedback.delay_s for m in copies]) - WEAK.biofeedback.delay_s
    ln_tau = np.log([m.biofeedback.time_constant_s for m in copies]) - math.log(WEAK.biofeedback.time_constant_s)
    for x, s in ((ln_gain, 0.2), (delay, 0.03), (ln_tau, 0.1)):   # N(0, s): mean within 4 s/sqrt(n), std within 10 %
        assert abs(x.mean()) < 4 * s / math.sqrt(len(x)) and abs(x.std() / s - 1) < 0.1
    assert all(m.plant == WEAK.plant for m in copies)
    again, _ = perturbed_population([WEAK, STRONG], [0.75, 0.25], spreads, 400, seed=3)
    assert again == models                                     # seeded
    assert perturbed_population([WEAK], [1.0], spreads[:1], 0)[0] == (WEAK,)


def _three_weak_one_strong() -> list[SubjectModel]:
    """s0-s2 evenly spaced (s1 in the middle: the weak cluster's representative), s3 far from them."""
    return [SubjectModel(subject=f"s{i}", biofeedback=FOPDT(gain_n=g, time_constant_s=t, delay_s=d))
            for i, (g, t, d) in enumerate([(10, 0.09, 0.19), (11, 0.10, 0.2), (12, 0.11, 0.21), (40, 0.2, 0.3)])]


def test_a_bank_file_carries_each_clusters_spread(tmp_path):
    from identification.bank import build_bank, features
    from submodels.model_bank import load_model_bank, read_model_bank

    subjects = _three_weak_one_strong()
    bank = build_bank(subjects, 2, seed=0)
    path = bank.save(tmp_path / "bank.json")
    models, weights, spreads = read_model_bank(path)
    assert [m.subject for m in models] == ["s3", "s1"] and weights.tolist() == [0.25, 0.75]   # strongest first
    f = np.array([features(m) for m in subjects[:3]])
    np.testing.assert_allclose(spreads, [[0, 0, 0], f.std(axis=0)], atol=1e-12)
    assert len(load_model_bank(path)[0]) == 2
    data = json.loads(path.read_text())
    data["entries"][1]["spread"]["delay_s"] = -1.0
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(data))
    with pytest.raises(InputError, match=r"entries\[1\]\.spread\.delay_s"):
        read_model_bank(bad)
    del data["entries"][1]["spread"]                           # older files: no spread, read as 0
    bad.write_text(json.dumps(data))
    assert read_model_bank(bad)[2].tolist() == [[0, 0, 0], [0, 0, 0]]


def test_training_over_a_perturbed_bank_records_its_population_and_observes_the_members(tmp_path):
    from rl.training import TrainOptions, train
    from identification.bank import build_bank

    subjects = _three_weak_one_strong()
    path = build_bank(subjects, 2, seed=0).save(tmp_path / "bank.json")
    tiny = PPOConfig(total_steps=4 * 10, num_envs=4, num_steps=10, num_minibatches=1, update_epochs=1, hidden_units=8)
    train(4, tmp_path / "run", model_bank=path, config=tiny, env_config=EnvConfig(episode_s=1.0),
          options=TrainOptions(perturb=3, progress=False, log=lambda s: None))
    run = TrainingRun.load(tmp_path / "run")
    models, weights = run.population_obj()
    assert len(models) == 2 + 3 and run.population["perturb"]["per_member"] == 3
    assert [m.subject for m in models[2:]] == ["s1~1", "s1~2", "s1~3"]
    np.testing.assert_allclose(weights, [1 / 4] + [3 / 4 / 4] * 4)
    assert len(run.env_config_obj().observed_models) == 2


def test_perturb_without_a_model_bank_is_refused_by_name(tmp_path, capsys):
    from workbench.cli import main

    assert main(["train", "--setting", "4", "--perturb", "2", "--out", str(tmp_path / "run")]) == exit_codes.BAD_INPUT
    assert "--perturb" in capsys.readouterr().err and not (tmp_path / "run").exists()


def test_member_shares_are_the_cluster_weights_or_equal_shares():
    from submodels.model_bank import member_shares

    np.testing.assert_allclose(member_shares(np.array([3.0, 1.0]), "cluster"), [0.75, 0.25])
    np.testing.assert_allclose(member_shares(np.array([0.6, 0.3, 0.1]), "uniform"), [1 / 3] * 3)
    with pytest.raises(InputError, match="unknown member weighting 'rank'") as err:
        member_shares(np.array([1.0]), "rank")
    assert err.value.column == "member_weights"


def test_uniform_member_weights_give_every_member_an_equal_share_of_the_episodes(tmp_path):
    from rl.training import TrainOptions, train
    from identification.bank import build_bank

    path = build_bank(_three_weak_one_strong(), 2, seed=0).save(tmp_path / "bank.json")   # weights 3/4, 1/4
    tiny = PPOConfig(total_steps=4 * 10, num_envs=4, num_steps=10, num_minibatches=1, update_epochs=1, hidden_units=8)
    train(4, tmp_path / "run", model_bank=path, config=tiny, env_config=EnvConfig(episode_s=1.0),
          options=TrainOptions(member_weights="uniform", perturb=1, progress=False, log=lambda s: None))
    run = TrainingRun.load(tmp_path / "run")
    models, weights = run.population_obj()
    # an equal half each (the cluster weights are 3/4 and 1/4); the weak cluster's member shares its half
    # with its copy, the strong one (a cluster of one, spread 0) has none
    assert [m.subject for m in models] == ["s3", "s1", "s1~1"]
    np.testing.assert_allclose(weights, [0.5, 0.25, 0.25])
    assert run.population["member_weights"] == "uniform"


def test_member_weights_without_a_model_bank_or_unknown_are_refused_by_name(tmp_path, capsys):
    from workbench.cli import main

    out = tmp_path / "run"
    assert main(["train", "--setting", "4", "--member-weights", "uniform", "--out", str(out)]) == exit_codes.BAD_INPUT
    assert "--member-weights" in capsys.readouterr().err and not out.exists()
    bank = tmp_path / "bank.json"
    from identification.bank import build_bank

    build_bank(_three_weak_one_strong(), 2, seed=0).save(bank)
    assert main(["train", "--setting", "4", "--model-bank", str(bank), "--member-weights", "rank",
                 "--out", str(out)]) == exit_codes.BAD_INPUT
    assert "unknown member weighting 'rank'" in capsys.readouterr().err and not out.exists()
