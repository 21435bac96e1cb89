"""Reproduce the structure of the paper's Tables 2 and 3 (SPEC section 6).

Trains the dual-agent pair on all eight settings of Table 2 for the subject-1 model, evaluates
each (greedy policies, fresh seeded episodes), and writes ``DIR/tables.json`` and
``DIR/tables.md`` from a :class:`rl.tables.TablesResult` (the tables and relations are defined there):

* Table 2: the settings' sub-controllers and reward, the paper's value beside ours;
* Table 3: human action MSE [N^2], tracking error MSE [deg^2] and value, paper beside ours
  (the paper tested settings 2, 4, 6, 8; we report all eight);
* one line per relation the paper draws, saying whether it holds here (whichever way);
* the ranking of the settings by value within each reward function (the paper picks the
  lowest- and highest-valued setting of each to test on subjects).

Our values are episode returns of eq. (5) with the SPEC's signs (``-mu r_m - kappa r_c + rho
r_e``), so they are negative where the paper's are positive; the paper's offsets and units are
not given. Only orderings and relations are compared, never digits, and nothing depends on a
setting's number: the paper's settings are told by their reward weights and banks (:mod:`rl.tables`).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from rl.jobs import EvaluatePart, Job, TrainPart, run_jobs
from rl.ppo import PPOConfig
from rl.simulator import EnvConfig
from rl.tables import TablesResult, paper_table3
from submodels.errors import InputError
from submodels.settings import Setting, load_settings
from submodels.subject import SubjectModel

QUICK_STEPS = 76_800       # 8 updates of 32 episodes x 300 decisions per setting
FULL_STEPS = 998_400       # 104 updates


def quick_config() -> PPOConfig:
    """Training budget of ``--quick`` (the defaults with 16 updates)."""
    return PPOConfig(total_steps=QUICK_STEPS)


def full_config() -> PPOConfig:
    return PPOConfig(total_steps=FULL_STEPS)


def find_subject1_model(root: str | Path = "data") -> Path | None:
    """A ``dammrl.submodels/1`` file for subject 1 under ``root`` (``*subject01*.json``, ``*subject_01*``), if any."""
    root = Path(root)
    if not root.is_dir():
        return None
    for pattern in ("**/*subject01*.json", "**/*subject_01*.json", "**/*subject-01*.json"):
        for path in sorted(root.glob(pattern)):
            try:
                SubjectModel.load(path)
            except (InputError, OSError, ValueError):
                continue
            return path
    return None


# --------------------------------------------------------------------------------------------
# Running it
# --------------------------------------------------------------------------------------------
def _setting_result(setting: int, result: Mapping[str, Any]) -> dict[str, Any]:
    """One setting's results from its job (:func:`rl.jobs.run_job`: trained, evaluated, with the baselines)."""
    ev, run, base = result["evaluation"], result["run"], result["baselines"]
    trained = Setting.from_dict(run["setting"])
    fixed = {k: v for k, v in base.items() if k.startswith("fixed")}
    best = max(fixed, key=fixed.get)
    return {"setting": setting, "value": ev["value"], "value_std": ev["value_std"],
            "discounted_return": ev["discounted_return"], "critic_value_s0": ev["critic_value_s0"],
            "value_sampled": ev["value_sampled"], "discounted_return_sampled": ev["discounted_return_sampled"],
            "human_action_mse": ev["human_action_mse_n2"], "tracking_mse_deg2": ev["tracking_mse_deg2"],
            "random_value": base["random"], "best_fixed_value": fixed[best], "best_fixed_pair": best,
            "paper_value": trained.paper_value, "reward": trained.reward.label(), "train_steps": run["global_step"],
            "train_wall_time_s": run["wall_time_s"], "wall_time_s": result["seconds"], "run_dir": result["run_dir"]}


def reproduce(out: str | Path, *, quick: bool = False, config: PPOConfig | None = None, seed: int = 0,
              model: str | Path | SubjectModel | None = None, data_root: str | Path = "data",
              env_config: EnvConfig | None = None, settings: Sequence[int] | None = None, episodes: int = 16,
              baseline_episodes: int = 4, processes: int = 2, progress: bool = False,
              log: Callable[[str], None] | None = None) -> TablesResult:
    """Train and evaluate every setting, then write ``out/tables.json`` and ``out/tables.md``.

    Parameters
    ----------
    out : path
        Output directory; each setting's run goes to ``out/runs/setting<N>/`` (an interrupted
        reproduction resumes from those checkpoints).
    quick : bool
        Use :func:`quick_config` (about 10 minutes on 2 cores for all eight settings).
    config : PPOConfig, optional
        Overrides the quick/full budget.
    seed : int
    model : path or SubjectModel, optional
        Subject model; default: the subject-1 model found under ``data_root``, else the
        default ``SubjectModel()`` (which is the reference subject 1 of the bundled synthetic data).
    env_config : EnvConfig, optional
    settings : sequence of int, optional
        Paper settings to run (default all eight; the relations need 2, 4, 6 and 8).
    episodes : int
        Evaluation episodes per setting.
    baseline_episodes : int
        Episodes per baseline policy (random and every fixed action pair).
    processes : int
        Worker processes (settings run in parallel; at most 2 on this project's machines).
    """
    note = log or (lambda s: print(s, file=sys.stderr))
    out = Path(out)
    all_settings = load_settings()
    numbers = sorted(settings) if settings is not None else sorted(all_settings)
    unknown = [n for n in numbers if n not in all_settings]
    if unknown:
        raise InputError(f"unknown setting(s) {unknown} (available {sorted(all_settings)})", column="settings")
    table3 = sorted(paper_table3(all_settings))
    if not set(table3) <= set(numbers):
        raise InputError(f"the tables need settings {table3} (the paper's Table 3)", column="settings")
    notes: list[str] = []
    if model is None:
        found = find_subject1_model(data_root)
        if found is None:
            msg = (f"no subject-1 model (dammrl.submodels/1, *subject01*.json) under {data_root}/: using the default "
                   "SubjectModel(), the reference subject 1 of the synthetic data")
            note(f"note: {msg}")
            notes.append(msg)
            subject, source = SubjectModel(), "default SubjectModel()"
        else:
            subject, source = SubjectModel.load(found), str(found)
    elif isinstance(model, SubjectModel):
        subject, source = model, f"SubjectModel '{model.subject}'"
    else:
        subject, source = SubjectModel.load(model), str(model)
    cfg = config or (quick_config() if quick else full_config())
    env_cfg = env_config or EnvConfig()
    jobs = [Job(f"setting{n}", str(out / "runs" / f"setting{n}"),
                train=TrainPart(setting=n, model=subject.to_dict(), ppo=cfg.to_dict(), env=env_cfg.to_dict(),
                                seed=seed, resume=True, progress=progress),
                evaluate=EvaluatePart(episodes=episodes, baseline_episodes=baseline_episodes)) for n in numbers]
    processes = max(1, min(int(processes), len(jobs)))
    t0 = time.perf_counter()
    results: dict[int, dict[str, Any]] = {}

    def done(job: Job, result: Mapping[str, Any]) -> None:
        r = results[job.train.setting] = _setting_result(job.train.setting, result)
        note(f"setting {r['setting']}: value {r['value']:.6g} ({r['wall_time_s']:.0f} s)")

    run_jobs(jobs, workers=processes, progress=done)
    wall = time.perf_counter() - t0
    tables = TablesResult(results=results, settings={n: all_settings[n] for n in numbers}, subject_source=source,
                          config=cfg, quick=quick, seed=seed, episodes=episodes, wall_time_s=wall,
                          processes=processes, notes=notes)
    tables.save(out)
    return tables


__all__ = ["find_subject1_model", "quick_config", "full_config", "reproduce"]
