"""Tests of rl.training and rl.evaluate and of the train/evaluate/export commands: run directories,
metrics log, checkpoints loaded with weights_only=True, exact resume, errors naming the input,
and (slow) the trained pair on setting 4 against random and every fixed action pair."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from rl.simulator import BatchedRehabSim, EnvConfig
from rl.evaluate import baseline_policies, compare_policies, fixed_policy, run_episodes
from rl.numpy_policy import ActorsFile
from rl.ppo import PPOConfig
from rl.training import TrainOptions, train
from rl.runs import TrainingRun, load_checkpoint, load_trainer, read_metrics
from submodels.settings import load_setting
from workbench import cli
from submodels.errors import ConfigError, InputError
from workbench import exit_codes

SHORT = EnvConfig(episode_s=3.0)          # 30 decisions per episode


def tiny_config(updates: int = 4) -> PPOConfig:
    return PPOConfig(total_steps=4 * 30 * updates, num_envs=4, num_steps=30, num_minibatches=2, update_epochs=2,
                     hidden_units=16)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    run = train(4, out, config=tiny_config(), seed=3, env_config=SHORT,
                options=TrainOptions(progress=False, checkpoint_every=2))
    return out, run


def test_run_directory_contents(tiny_run):
    out, run = tiny_run
    assert {p.name for p in out.iterdir()} >= {"run.json", "metrics.jsonl", "checkpoint.pt", "actors.json",
                                               "subject.json"}
    from submodels.subject import SubjectModel

    assert SubjectModel.load(out / "subject.json") == SubjectModel()     # what deploy uses by default
    assert run.status == "complete" and run.updates == 4 and run.global_step == 4 * 4 * 30
    rows = read_metrics(out / "metrics.jsonl")
    assert [r["update"] for r in rows] == [1, 2, 3, 4]
    for agent in ("human", "machine"):
        for key in ("pg_loss", "v_loss", "entropy", "approx_kl", "explained_variance"):
            assert f"losses/{agent}/{key}" in rows[-1]
    assert rows[-1]["charts/episodic_return"] is not None and rows[-1]["charts/episodes"] == 4
    loaded = TrainingRun.load(out)
    assert loaded.to_dict()["config"] == run.config.to_dict() and loaded.setting["number"] == 4
    data = json.loads((out / "run.json").read_text())
    assert data["seed"] == 3 and data["versions"]["torch"] == torch.__version__
    assert data["env_config"]["episode_s"] == 3.0


def test_checkpoint_is_plain_state_dicts(tiny_run):
    out, _ = tiny_run
    state = torch.load(out / "checkpoint.pt", weights_only=True)        # no pickled objects
    assert state["update_index"] == 4 and set(state["models"]) == {"human", "machine"}
    assert "actor.net.0.weight" in state["models"]["human"]


def test_actors_json_is_the_trained_policy(tiny_run):
    out, _ = tiny_run
    run, ppo = load_trainer(out)
    actors = ActorsFile.load(out / "actors.json")
    assert actors.setting["number"] == 4 and actors.env_config["episode_s"] == 3.0
    sim = BatchedRehabSim(4, n_envs=16, seed=0, config=SHORT)
    obs = dict(zip(("human", "machine"), sim.reset()))
    for _ in range(5):
        obs = dict(zip(("human", "machine"), sim.step(*ppo.act(obs).values())[:2]))
    with torch.no_grad():
        for agent in ("human", "machine"):
            want = ppo.models[agent].actor(ppo.normalize(agent, obs[agent])).numpy()
            np.testing.assert_allclose(actors.actors[agent].logits(obs[agent]), want, rtol=0, atol=1e-6)


def test_resume_is_identical_to_an_uninterrupted_run(tiny_run, tmp_path):
    out, _ = tiny_run
    part = tmp_path / "part"
    first = train(4, part, config=tiny_config(), seed=3, env_config=SHORT,
                  options=TrainOptions(progress=False, max_updates=2))
    assert first.status == "running" and first.updates == 2 and not (part / "actors.json").exists()
    with open(part / "metrics.jsonl", "a") as fh:          # a line written after the checkpoint, then a crash
        fh.write(json.dumps({"update": 3, "torn": True}) + "\n")
    done = train(None, part, resume=True, options=TrainOptions(progress=False, log=lambda s: None))
    assert done.status == "complete" and done.updates == 4
    assert [r["update"] for r in read_metrics(part / "metrics.jsonl")] == [1, 2, 3, 4]
    assert not any(r.get("torn") for r in read_metrics(part / "metrics.jsonl"))
    a, b = load_checkpoint(out / "checkpoint.pt"), load_checkpoint(part / "checkpoint.pt")
    for agent in ("human", "machine"):
        for k, v in a["models"][agent].items():
            assert torch.equal(v, b["models"][agent][k]), (agent, k)
    ra, rb = read_metrics(out / "metrics.jsonl"), read_metrics(part / "metrics.jsonl")
    assert [r["charts/episodic_return"] for r in ra] == [r["charts/episodic_return"] for r in rb]


def test_warm_start_loads_the_previous_trainer_exactly(tiny_run, tmp_path, monkeypatch):
    """init_from: before its first update the new run's trainer is the previous checkpoint, tensor for tensor."""
    from rl import training as train_module
    out, _ = tiny_run
    seen = {}
    monkeypatch.setattr(train_module, "_run_updates", lambda ppo, *a, **k: seen.setdefault("state", ppo.state_dict()))
    run = train(2, tmp_path / "warm", config=tiny_config(2), seed=3, env_config=SHORT, init_from=out,
                options=TrainOptions(progress=False))
    prev = load_checkpoint(out / "checkpoint.pt")
    state = seen["state"]
    assert run.status == "running" and state["update_index"] == prev["update_index"] == 4
    assert state["global_step"] == prev["global_step"] and torch.equal(state["torch_rng"], prev["torch_rng"])
    for agent in ("human", "machine"):
        for k, v in prev["models"][agent].items():
            assert torch.equal(v, state["models"][agent][k]), (agent, k)
        for i, st in prev["optimizers"][agent]["state"].items():
            for k, v in st.items():
                assert torch.equal(torch.as_tensor(v), torch.as_tensor(state["optimizers"][agent]["state"][i][k]))


def test_warm_start_continues_the_counters_on_the_new_setting(tiny_run, tmp_path):
    out, prev = tiny_run
    run = train(2, tmp_path / "warm", config=tiny_config(2), seed=3, env_config=SHORT, init_from=out,
                options=TrainOptions(progress=False))
    assert run.status == "complete" and run.updates == 6 and run.setting["number"] == 2
    assert run.config.total_steps == prev.global_step + tiny_config(2).total_steps
    assert "warm start from" in run.subject_source
    assert [r["update"] for r in read_metrics(tmp_path / "warm" / "metrics.jsonl")] == [5, 6]
    bank = {"schema": "dammrl.controller-bank/1", "subject": "s",
            "machine_pid": [{"gains": [20, 2, 20]}, {"gains": [10, 1, 10]}, {"gains": [5, 0.5, 5]}],
            "human_pd": [{"gains": [10, 0.1]}, {"gains": [5, 0.05]}]}
    (tmp_path / "bank.json").write_text(json.dumps(bank))
    with pytest.raises(ConfigError, match="3 PIDs, the previous policy 2 actions"):
        train(4, tmp_path / "w2", bank=tmp_path / "bank.json", init_from=out, options=TrainOptions(progress=False))
    with pytest.raises(InputError, match="run.json"):
        train(4, tmp_path / "w3", init_from=tmp_path / "nothing", options=TrainOptions(progress=False))


def test_training_errors_name_the_input(tiny_run, tmp_path):
    out, _ = tiny_run
    with pytest.raises(InputError, match="resume"):
        train(4, out, config=tiny_config(), env_config=SHORT, options=TrainOptions(progress=False))
    with pytest.raises(InputError, match="run.json"):
        train(None, tmp_path / "nothing", resume=True, options=TrainOptions(progress=False))
    with pytest.raises(InputError, match="--setting N"):
        train(None, tmp_path / "x", options=TrainOptions(progress=False))
    with pytest.raises(InputError, match="missing_bank.json"):
        train(None, tmp_path / "y", bank=tmp_path / "missing_bank.json", options=TrainOptions(progress=False))
    bad = tmp_path / "model.json"
    bad.write_text('{"schema": "something/else"}')
    with pytest.raises(InputError, match="model.json"):
        train(4, tmp_path / "z", model=bad, options=TrainOptions(progress=False))
    with pytest.raises(InputError, match="checkpoint"):
        load_checkpoint(tmp_path / "none.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="junk.pt"):
        load_checkpoint(tmp_path / "junk.pt")


def test_bank_file_supplies_the_sub_controllers(tmp_path):
    bank = {"schema": "dammrl.controller-bank/1", "subject": "s",
            "machine_pid": [{"gains": [20, 2, 20]}, {"gains": [10, 1, 10]}, {"gains": [5, 0.5, 5]}],
            "human_pd": [{"gains": [10, 0.1]}, {"gains": [5, 0.05]}]}
    (tmp_path / "bank.json").write_text(json.dumps(bank))
    run = train(4, tmp_path / "run", bank=tmp_path / "bank.json", config=tiny_config(1), env_config=SHORT,
                options=TrainOptions(progress=False))
    assert run.setting["machine_pid"] == [[20, 2, 20], [10, 1, 10], [5, 0.5, 5]]
    assert run.setting["reward"]["effort"] == 5          # setting 4's reward weights
    assert ActorsFile.load(tmp_path / "run" / "actors.json").actors["machine"].n_actions == 3


def test_evaluation_measures_match_the_simulator():
    """Episode averages of the evaluation equal a direct loop over the simulator's per-period signals."""
    setting = load_setting(4)
    stats = run_episodes(fixed_policy(3, 0), setting, env_config=SHORT, episodes=3, seed=11)
    sim = BatchedRehabSim(setting, n_envs=3, seed=11, config=SHORT)
    sim.reset(seed=11)
    ret, ha, tr = np.zeros(3), [], []
    for _ in range(30):
        *_, r, te, trunc, info = sim.step(np.full(3, 3), np.zeros(3, int))
        ret += r
        ha.append(info["human_action_sq_n2"])
        tr.append(info["tracking_sq_error_deg2"])
    assert not stats.terminated.any() and (stats.lengths == 30).all()
    np.testing.assert_allclose(stats.returns, ret)
    np.testing.assert_allclose(stats.human_action_mse_n2, np.mean(ha, axis=0))
    np.testing.assert_allclose(stats.tracking_mse_deg2, np.mean(tr, axis=0))
    both = compare_policies({"a": fixed_policy(3, 0), "b": fixed_policy(2, 1)}, setting, env_config=SHORT, episodes=2)
    assert set(both) == {"a", "b"} and both["a"].returns.shape == (2,)


def test_cli_train_evaluate_export(tmp_path, capsys):
    run_dir = tmp_path / "run"
    args = ["train", "--setting", "4", "--steps", "240", "--num-envs", "4", "--num-steps", "30",
            "--num-minibatches", "2", "--hidden-units", "16", "--env", "episode_s=3", "--seed", "1",
            "--out", str(run_dir), "--no-progress"]
    assert cli.main(args) == 0
    assert "2 updates, 240 steps" in capsys.readouterr().out
    assert cli.main(["evaluate", str(run_dir), "--episodes", "3"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["episodes"] == 3 and summary["policy"] == "greedy"
    assert set(summary["critic_value_s0"]) == {"human", "machine"}
    rows = (run_dir / "evaluation.csv").read_text().splitlines()
    assert rows[0].startswith("episode,return,discounted_return") and len(rows) == 4
    assert json.loads((run_dir / "evaluation.json").read_text())["tracking_mse_deg2"] == summary["tracking_mse_deg2"]
    assert cli.main(["export", str(run_dir), "--no-onnx"]) == 0
    assert cli.main(["train", "--setting", "4", "--gae-lambda", "2", "--out", str(tmp_path / "r2")]) == exit_codes.BAD_INPUT
    assert "gae_lambda" in capsys.readouterr().err


@pytest.mark.slow
def test_setting4_trained_pair_beats_random_and_every_fixed_pair():
    """Margin: the trained pair's (greedy) mean return is at least 75 % closer to zero than the best fixed
    pair's (returns are negative), and above random. Budget: 8 updates of 32 episodes (76,800 decisions)."""
    from rl.ppo import DualAgentPPO
    from rl.training import make_env, rollout_seed
    from submodels.subject import SubjectModel

    setting = load_setting(4)
    cfg = PPOConfig(total_steps=8 * 32 * 300)
    # the learner's check, on the indicator free to change at every decision (the margin was measured
    # there); with the default hold of the subject's response time the pair is 46 % closer at this budget
    free = EnvConfig(human_min_hold_s=0.0)
    env = make_env(setting, SubjectModel(), cfg.num_envs, rollout_seed(0, 0), free)
    ppo = DualAgentPPO(env.obs_dims, env.n_actions, cfg, seed=0)
    for u in range(cfg.num_updates):
        ppo.train_iteration(env, reset_seed=rollout_seed(0, u))
    policies = baseline_policies(len(setting.machine_pid))
    assert len(policies) == 1 + 5 * 2                     # random and every (indicator, PID) pair
    policies["trained"] = lambda obs: ppo.act(obs, greedy=True)
    res = {k: float(v.returns.mean())
           for k, v in compare_policies(policies, setting, env_config=free, episodes=4).items()}
    trained = res.pop("trained")
    best_name = max(res, key=res.get)
    best = res[best_name]
    print(f"trained {trained:.0f}, best fixed {best_name} {best:.0f}, random {res['random']:.0f}")
    assert best < 0 and trained > res["random"]
    assert trained > best + 0.75 * abs(best), (trained, best_name, best)
