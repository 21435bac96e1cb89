"""Sweeps: the same tasks give the same table on local processes and on Ray (local instance)."""

from __future__ import annotations

import json

import pytest

from submodels.errors import InputError
from workbench.sweep import SweepResult, make_tasks, parse_int_list, resolve_subjects, run_sweep

FIXED = "workbench.sweep:fixed_policy_evaluation"


def test_parse_int_list():
    assert parse_int_list("1-3,8, 5") == [1, 2, 3, 5, 8]
    with pytest.raises(InputError, match="cannot read 'x'"):
        parse_int_list("1,x", name="--settings")
    with pytest.raises(InputError, match="9 is outside 1..8"):
        parse_int_list("9", low=1, high=8)


def test_bad_sweeps_are_refused(tmp_path):
    tasks = make_tasks([2], {"default": None}, [0], eval_episodes=1, env={"episode_s": 1.0})
    with pytest.raises(InputError, match="duplicate"):
        run_sweep(tasks + tasks, task_function=FIXED)
    with pytest.raises(InputError, match="unknown backend"):
        run_sweep(tasks, backend="slurm", task_function=FIXED)
    with pytest.raises(InputError, match="cannot import task function"):
        run_sweep(tasks, task_function="workbench.sweep:nope")
    with pytest.raises(InputError, match="give --workspace"):
        resolve_subjects("subject01")


def test_fixed_policy_sweep_depends_on_seed_and_model(tmp_path):
    strong = {"schema": "dammrl.submodels/1", "subject": "strong",
              "biofeedback": {"structure": "fopdt", "params": {"gain_n": 48.0, "time_constant_s": 0.08,
                                                               "delay_s": 0.14}}}
    tasks = make_tasks([2], {"default": None, "strong": strong}, [0, 1], eval_episodes=1, env={"episode_s": 2.0})
    res = run_sweep(tasks, task_function=FIXED, max_workers=1)
    rows = res.table()
    assert [(r["subject"], r["seed"]) for r in rows] == [("default", 0), ("default", 1), ("strong", 0),
                                                          ("strong", 1)]
    assert rows[0]["tracking_mse_deg2"] != rows[1]["tracking_mse_deg2"]     # seeds differ
    paths = res.save(tmp_path)
    back = SweepResult.from_dict(json.loads(paths["json"].read_text()))
    assert back.table() == rows and len(back.summary_rows()) == 2


@pytest.mark.slow
def test_local_and_ray_backends_give_identical_tables():
    """2 settings x 1 seed, trained and evaluated: byte-identical rows on both backends (each backend's start-up
    and its workers' imports are most of this test's time, so the sweep is kept small)."""
    ray = pytest.importorskip("ray")
    tasks = make_tasks([2, 4], {"default": None}, [3], train_steps=64, eval_episodes=1,
                       env={"episode_s": 2.0}, ppo={"num_envs": 2, "num_steps": 16, "num_minibatches": 2,
                                                     "update_epochs": 1, "hidden_units": 16})
    local = run_sweep(tasks, backend="local", max_workers=2)
    ray_res = run_sweep(tasks, backend="ray", num_cpus=2)
    assert not ray.is_initialized()
    assert json.dumps(local.table()) == json.dumps(ray_res.table())
    assert len(local.table()) == 2
    assert {r["setting"] for r in local.table()} == {2, 4}
