"""The one job runner (rl.jobs): the same results inline and in two spawned processes, results in job
order with one progress call each, temporary run directories, and refused backends."""

from __future__ import annotations

import functools
import json

import pytest

from rl.jobs import EvaluatePart, Job, TracePart, TrainPart, run_job, run_jobs
from submodels.errors import InputError

PPO = {"num_envs": 2, "num_steps": 20, "num_minibatches": 2, "update_epochs": 1, "hidden_units": 8}
ENV = {"episode_s": 2.0}
STRONG = {"schema": "dammrl.submodels/1", "subject": "strong",
          "biofeedback": {"structure": "fopdt", "params": {"gain_n": 48.0, "time_constant_s": 0.08, "delay_s": 0.14}}}


def _jobs(root) -> list[Job]:
    return [Job(f"s{n}", str(root / f"s{n}"), train=TrainPart(setting=n, steps=80, seed=n, env=ENV, ppo=PPO),
                evaluate=EvaluatePart(episodes=2, baseline_episodes=1), trace=TracePart(seed=1, model=STRONG))
            for n in (2, 4)]


def _comparable(result: dict, root) -> str:
    r = {k: v for k, v in result.items() if k not in ("seconds", "run_dir")}
    r["run"] = {k: v for k, v in r["run"].items() if k not in ("wall_time_s", "steps_per_second", "versions")}
    r["evaluation"] = {**r["evaluation"], "run_dir": None}
    return json.dumps(r, sort_keys=True).replace(str(root), "ROOT")


def test_inline_and_two_processes_give_the_same_results(tmp_path):
    seen: dict[str, list[str]] = {"inline": [], "pool": []}
    out = {}
    for mode, workers in (("inline", 1), ("pool", 2)):
        root = tmp_path / mode
        out[mode] = run_jobs(_jobs(root), workers=workers, progress=lambda job, r, m=mode: seen[m].append(job.label))
        assert [r["label"] for r in out[mode]] == ["s2", "s4"]                  # job order
        assert sorted(seen[mode]) == ["s2", "s4"]                               # one progress call each
        for job in _jobs(root):
            assert {"evaluation.json", "actors.json", "checkpoint.pt"} <= {p.name for p in (root / job.label).iterdir()}
    for a, b in zip(out["inline"], out["pool"]):
        assert _comparable(a, tmp_path / "inline") == _comparable(b, tmp_path / "pool")
    r = out["inline"][0]
    assert r["run"]["global_step"] == 80 and set(r["baselines"]) >= {"random", "fixed h=2 m=0"}
    assert r["trace"]["subject"] == "strong" and len(r["trace"]["signals"]["time_s"]) > 0


def test_a_job_without_run_directory_trains_in_a_temporary_one():
    job = Job("tmp", train=TrainPart(setting=2, steps=40, env=ENV, ppo=PPO),
              evaluate=EvaluatePart(episodes=1, seed=3, model=STRONG))
    r = run_job(job)
    assert r["run_dir"] is None and r["evaluation"]["episodes"] == 1 and "baselines" not in r


def test_any_function_and_bad_backends():
    assert run_jobs([1, 2, 3], functools.partial(pow, 2), workers=2) == [2, 4, 8]
    with pytest.raises(InputError, match="unknown backend"):
        run_jobs([1], abs, backend="slurm")
