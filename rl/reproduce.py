"""Reproduce the structure of the paper's Tables 2 and 3 (SPEC section 6).

Trains the dual-agent pair on all eight settings of Table 2 for the subject-1 model, evaluates
each (greedy policies, fresh seeded episodes), and writes ``DIR/tables.json`` and
``DIR/tables.md`` from a :class:`TablesResult`:

* Table 2: the settings' sub-controllers and reward, the paper's value beside ours;
* Table 3: human action MSE [N^2], tracking error MSE [deg^2] and value, paper beside ours
  (the paper tested settings 2, 4, 6, 8; we report all eight);
* one line per relation the paper draws, saying whether it holds here (whichever way);
* the ranking of the settings by value within each reward function (the paper picks the
  lowest- and highest-valued setting of each to test on subjects).

Our values are episode returns of eq. (5) with the SPEC's signs (``-mu r_m - kappa r_c + rho
r_e``), so they are negative where the paper's are positive; the paper's offsets and units are
not given. Only orderings and relations are compared, never digits, and nothing here depends
on which setting is which beyond the paper's own grouping by reward function.
"""

from __future__ import annotations

import dataclasses
import math
import multiprocessing as mp
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from rl.evaluate import baseline_policies, compare_policies, evaluate_trainer
from rl.ppo import PPOConfig
from rl.runs import load_trainer
from rl.simulator import EnvConfig
from rl.train import train
from submodels.errors import InputError
from submodels.io import write_json_atomic, write_text_atomic
from submodels.settings import Setting, load_settings
from submodels.subject import SubjectModel

# Paper, Table 3 ("Comparison of MSE values of subject 1 for selected settings"), also SPEC section 6:
# setting -> (human action MSE, tracking error MSE, value)
PAPER_TABLE3: dict[int, tuple[float, float, float]] = {
    2: (502.25, 308.80, 1940.50), 4: (468.17, 4.57, 2738.69), 6: (419.35, 2.29, 908.92), 8: (460.84, 1.46, 1626.40)}
# The settings the paper tested on subjects (lowest and highest value per reward, by its own account).
PAPER_TESTED = {"effort-weighted": (2, 4), "comfort-weighted": (6, 8)}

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
# Tables from per-setting results (pure: unit-tested on hand-made numbers)
# --------------------------------------------------------------------------------------------
@dataclass
class Relation:
    """One relation the paper draws, checked on the paper's numbers and on ours."""

    claim: str
    paper: bool | None
    here: bool
    detail: str

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _kendall_tau(a: Sequence[float], b: Sequence[float]) -> float:
    """Kendall's tau-a of two equally long sequences (ties count 0)."""
    n, s = len(a), 0
    for i in range(n):
        for j in range(i + 1, n):
            s += int(math.copysign(1, (a[i] - a[j]) * (b[i] - b[j]))) if (a[i] - a[j]) * (b[i] - b[j]) else 0
    return 2 * s / (n * (n - 1)) if n > 1 else float("nan")


def reward_groups(settings: Mapping[int, Setting]) -> dict[str, list[int]]:
    """Settings grouped by reward function label (e.g. ``r_m + r_c + 5 r_e``), in setting order."""
    groups: dict[str, list[int]] = {}
    for n in sorted(settings):
        groups.setdefault(settings[n].reward.label(), []).append(n)
    return groups


def _effort_and_comfort_groups(settings: Mapping[int, Setting]) -> tuple[list[int], list[int]]:
    """The group weighting effort most (relative to comfort) and the one weighting comfort most."""
    groups = reward_groups(settings)
    ratio = {lab: settings[ns[0]].reward.effort / max(settings[ns[0]].reward.comfort, 1e-12)
             for lab, ns in groups.items()}
    labs = sorted(ratio, key=ratio.get)
    return groups[labs[-1]], groups[labs[0]]


def relations(results: Mapping[int, Mapping[str, float]], settings: Mapping[int, Setting]) -> list[Relation]:
    """The paper's relations (SPEC section 6), each on the paper's numbers and on ``results``.

    ``results[n]`` has ``value``, ``human_action_mse``, ``tracking_mse_deg2``.
    """
    effort, comfort = _effort_and_comfort_groups(settings)
    e_lo, e_hi = PAPER_TESTED["effort-weighted"]
    c_lo, c_hi = PAPER_TESTED["comfort-weighted"]
    p = PAPER_TABLE3
    h = {n: r["human_action_mse"] for n, r in results.items()}
    t = {n: r["tracking_mse_deg2"] for n, r in results.items()}
    v = {n: r["value"] for n, r in results.items()}

    def mean(d, ns):
        return sum(d[n] for n in ns) / len(ns)

    def fmt(d, ns):
        return ", ".join(f"{n}: {d[n]:.4g}" for n in ns)

    out = []
    tested = (e_lo, e_hi, c_lo, c_hi)
    out.append(Relation(
        f"human action MSE: settings {e_lo} and {e_hi} (effort-weighted) above {c_lo} and {c_hi} (comfort-weighted)",
        min(p[e_lo][0], p[e_hi][0]) > max(p[c_lo][0], p[c_hi][0]),
        min(h[e_lo], h[e_hi]) > max(h[c_lo], h[c_hi]), f"here {fmt(h, tested)} [N^2]"))
    out.append(Relation(
        f"human action MSE: mean over settings {effort[0]}-{effort[-1]} above mean over {comfort[0]}-{comfort[-1]}",
        None, mean(h, effort) > mean(h, comfort),
        f"here {mean(h, effort):.4g} vs {mean(h, comfort):.4g} [N^2] (paper: only 2, 4, 6, 8 reported)"))
    out.append(Relation(
        f"tracking error MSE: settings {e_lo} and {e_hi} (effort-weighted) above {c_lo} and {c_hi} (comfort-weighted)",
        min(p[e_lo][1], p[e_hi][1]) > max(p[c_lo][1], p[c_hi][1]),
        min(t[e_lo], t[e_hi]) > max(t[c_lo], t[c_hi]), f"here {fmt(t, tested)} [deg^2]"))
    out.append(Relation(
        f"tracking error MSE: mean over settings {effort[0]}-{effort[-1]} above mean over {comfort[0]}-{comfort[-1]}",
        None, mean(t, effort) > mean(t, comfort),
        f"here {mean(t, effort):.4g} vs {mean(t, comfort):.4g} [deg^2] (paper: only 2, 4, 6, 8 reported)"))
    for lo, hi in ((e_lo, e_hi), (c_lo, c_hi)):
        out.append(Relation(
            f"setting {hi} (higher paper value) tracks better than setting {lo}",
            p[hi][1] < p[lo][1], t[hi] < t[lo], f"here tracking {t[hi]:.4g} vs {t[lo]:.4g} [deg^2]"))
        out.append(Relation(
            f"setting {hi} has a higher value than setting {lo}",
            p[hi][2] > p[lo][2], v[hi] > v[lo], f"here value {v[hi]:.6g} vs {v[lo]:.6g}"))
    for lab, ns in reward_groups(settings).items():
        best, worst = max(ns, key=v.get), min(ns, key=v.get)
        out.append(Relation(
            f"within {lab}: the highest-valued setting here ({best}) tracks better than the lowest-valued ({worst})",
            None, t[best] < t[worst], f"here tracking {t[best]:.4g} vs {t[worst]:.4g} [deg^2]"))
    return out


def rankings(results: Mapping[int, Mapping[str, float]], settings: Mapping[int, Setting]) -> dict[str, dict[str, Any]]:
    """Settings ranked by value (highest first) within each reward function, ours and the paper's."""
    out = {}
    for lab, ns in reward_groups(settings).items():
        here = sorted(ns, key=lambda n: results[n]["value"], reverse=True)
        paper_vals = [settings[n].paper_value for n in ns]
        paper = sorted(ns, key=lambda n: settings[n].paper_value, reverse=True) if None not in paper_vals else None
        out[lab] = {"settings": ns, "here": here, "paper": paper,
                    "highest_here": here[0], "lowest_here": here[-1],
                    "highest_paper": paper[0] if paper else None, "lowest_paper": paper[-1] if paper else None,
                    "kendall_tau": _kendall_tau([results[n]["value"] for n in ns], paper_vals)
                    if paper else None}
    return out


@dataclass
class TablesResult:
    """The reproduction: per-setting results, relations, rankings and how they were obtained."""

    results: dict[int, dict[str, Any]]
    settings: dict[int, Setting]
    subject_source: str
    config: PPOConfig
    quick: bool
    seed: int
    episodes: int
    wall_time_s: float
    processes: int
    notes: list[str] = field(default_factory=list)

    @property
    def relations(self) -> list[Relation]:
        return relations(self.results, self.settings)

    @property
    def rankings(self) -> dict[str, dict[str, Any]]:
        return rankings(self.results, self.settings)

    def to_dict(self) -> dict[str, Any]:
        return {"schema": "dammrl.tables/1", "quick": self.quick, "subject_source": self.subject_source,
                "seed": self.seed, "episodes": self.episodes, "steps_per_setting": self.config.num_updates *
                self.config.batch_size, "config": self.config.to_dict(), "processes": self.processes,
                "wall_time_s": self.wall_time_s,
                "settings": {str(n): r for n, r in sorted(self.results.items())},
                "paper_table3": {str(n): {"human_action_mse": a, "tracking_mse_deg2": b, "value": c}
                                 for n, (a, b, c) in PAPER_TABLE3.items()},
                "relations": [r.to_dict() for r in self.relations],
                "rankings": self.rankings, "notes": self.notes}

    def to_markdown(self) -> str:
        def g(x, fmt=".4g"):
            return "-" if x is None else format(x, fmt)

        def gains(gs, pd):
            return ", ".join(f"{x:g}" for x in ((gs.kp, gs.kd) if pd else (gs.kp, gs.ki, gs.kd)))

        lines = ["# The paper's Tables 2 and 3, reproduced in simulation", ""]
        lines += [f"Subject model: {self.subject_source}. Training: {self.config.num_updates} PPO updates x "
                  f"{self.config.batch_size} decisions = {self.config.num_updates * self.config.batch_size} "
                  f"environment steps per setting, seed {self.seed}"
                  f"{' (--quick)' if self.quick else ''}; evaluation: {self.episodes} episodes per setting, greedy "
                  f"policies. Wall-clock time: {self.wall_time_s:.0f} s ({self.processes} process"
                  f"{'es' if self.processes > 1 else ''}).", ""]
        lines += ["Values here are mean episode returns of eq. (5) with the SPEC's signs "
                  "(-mu r_m - kappa r_c + rho r_e, summed over the 30 s episode), so they are negative; the "
                  "paper's are positive with offsets and units it does not give. Compare orderings, not digits.", ""]
        lines += ["## Table 2: settings and values", "",
                  "| setting | reward | human PD 1 | human PD 2 | machine PID 1 | machine PID 2 | value (paper) "
                  "| value (here) | best fixed pair (here) | V(s0) human / machine critic | discounted return, "
                  "sampled actions |",
                  "|---|---|---|---|---|---|---|---|---|---|---|"]
        for n in sorted(self.results):
            s, r = self.settings[n], self.results[n]
            pd, pid = s.human_pd, s.machine_pid
            v0 = r.get("critic_value_s0", {})
            lines.append(f"| {n} | {s.reward.label()} | {gains(pd[0], True)} | "
                         f"{gains(pd[1], True) if len(pd) > 1 else '-'} | {gains(pid[0], False)} | "
                         f"{gains(pid[1], False) if len(pid) > 1 else '-'} | {g(s.paper_value, '.2f')} | "
                         f"{g(r['value'], '.5g')} | {g(r.get('best_fixed_value'), '.5g')} | "
                         f"{g(v0.get('human'), '.4g')} / {g(v0.get('machine'), '.4g')} | "
                         f"{g(r.get('discounted_return_sampled'), '.4g')} |")
        lines += ["", "Value: mean episode return of the trained pair's most probable actions (as deployed). Best "
                  "fixed pair: the best of the 10 constant (indicator, PID) pairs on the same kind of episodes. "
                  f"V(s0) is each critic's estimate of the discounted return (gamma {self.config.gamma:g}) of the "
                  "sampling policy it was trained with; the last column is that return measured.", ""]
        lines += ["## Table 3: human action and tracking error (paper: subject 1, settings 2, 4, 6, 8)", "",
                  "| setting | human action MSE [N^2] paper | here | tracking error MSE [deg^2] paper | here "
                  "| value paper | here |", "|---|---|---|---|---|---|---|"]
        for n in sorted(self.results):
            r, pp = self.results[n], PAPER_TABLE3.get(n)
            lines.append(f"| {n} | {g(pp[0] if pp else None, '.2f')} | {g(r['human_action_mse'])} | "
                         f"{g(pp[1] if pp else None, '.2f')} | {g(r['tracking_mse_deg2'])} | "
                         f"{g(pp[2] if pp else None, '.2f')} | {g(r['value'], '.5g')} |")
        lines += ["", "## The paper's relations: do they hold here?", ""]
        for rel in self.relations:
            paper = "n/a" if rel.paper is None else ("holds" if rel.paper else "does not hold")
            lines.append(f"- **{'holds' if rel.here else 'does not hold'} here** (paper: {paper}): {rel.claim}; "
                         f"{rel.detail}")
        lines += ["", "## Ranking by value within each reward function", ""]
        for lab, rk in self.rankings.items():
            lines.append(f"- {lab}: here {' > '.join(map(str, rk['here']))}"
                         + (f"; paper {' > '.join(map(str, rk['paper']))} (Kendall tau {rk['kendall_tau']:+.2f})"
                            if rk["paper"] else "")
                         + f"; lowest/highest here {rk['lowest_here']}/{rk['highest_here']}"
                         + (f", paper {rk['lowest_paper']}/{rk['highest_paper']}" if rk["paper"] else ""))
        lines += ["", "The paper tested settings 2 and 4 (effort-weighted) and 6 and 8 (comfort-weighted) as the "
                  "lowest- and highest-valued of each reward; by its own Table 2 the lowest comfort-weighted "
                  "setting is 7 (460.14), not 6 (908.92). Setting 7's machine gains in Table 2 equal setting 4's "
                  "although the text calls it similar to setting 3; the table's numbers are used.", ""]
        if self.notes:
            lines += ["## Notes", ""] + [f"- {n}" for n in self.notes] + [""]
        return "\n".join(lines)

    def save(self, out_dir: str | Path) -> dict[str, Path]:
        out_dir = Path(out_dir)
        return {"json": write_json_atomic(out_dir / "tables.json", self.to_dict()),
                "md": write_text_atomic(out_dir / "tables.md", self.to_markdown())}


# --------------------------------------------------------------------------------------------
# Running it
# --------------------------------------------------------------------------------------------
def _train_and_evaluate(job: dict[str, Any]) -> dict[str, Any]:
    """One setting: train, evaluate, compare with the fixed-pair and random baselines (worker)."""
    import torch


    torch.set_num_threads(1)
    setting = job["setting"]
    run_dir = Path(job["run_dir"])
    config = PPOConfig.from_dict(job["config"])
    env_cfg = EnvConfig.from_dict(job["env_config"])
    subject = SubjectModel.from_dict(job["subject"])
    t0 = time.perf_counter()
    resume = (run_dir / "checkpoint.pt").exists() and (run_dir / "run.json").exists()
    train(setting, run_dir, model=subject, config=None if resume else config, seed=job["seed"],
          env_config=env_cfg, resume=resume, progress=job["progress"], log=lambda s: None)
    run, ppo = load_trainer(run_dir)
    ev = evaluate_trainer(ppo, run.setting_obj(), subject=subject, env_config=env_cfg, episodes=job["episodes"],
                          greedy=True, run_dir=str(run_dir))
    ev.save(run_dir)
    base = compare_policies(baseline_policies(len(run.setting_obj().machine_pid)), run.setting_obj(),
                            subject=subject, env_config=env_cfg, episodes=job["baseline_episodes"])
    fixed = {k: float(v.returns.mean()) for k, v in base.items() if k.startswith("fixed")}
    best = max(fixed, key=fixed.get)
    return {"setting": setting, "value": ev.value, "value_std": ev.value_std,
            "discounted_return": ev.discounted_return, "critic_value_s0": ev.critic_value_s0,
            "value_sampled": ev.value_sampled, "discounted_return_sampled": ev.discounted_return_sampled,
            "human_action_mse": ev.human_action_mse_n2, "tracking_mse_deg2": ev.tracking_mse_deg2,
            "random_value": float(base["random"].returns.mean()), "best_fixed_value": fixed[best],
            "best_fixed_pair": best, "paper_value": run.setting_obj().paper_value,
            "reward": run.setting_obj().reward.label(), "train_steps": run.global_step,
            "train_wall_time_s": run.wall_time_s, "wall_time_s": time.perf_counter() - t0,
            "run_dir": str(run_dir)}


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
    if not set(PAPER_TABLE3) <= set(numbers):
        raise InputError(f"the tables need settings {sorted(PAPER_TABLE3)} (the paper's Table 3)", column="settings")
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
    jobs = [{"setting": n, "run_dir": str(out / "runs" / f"setting{n}"), "config": cfg.to_dict(),
             "env_config": env_cfg.to_dict(), "subject": subject.to_dict(), "seed": seed, "episodes": episodes,
             "baseline_episodes": baseline_episodes, "progress": progress} for n in numbers]
    processes = max(1, min(int(processes), len(jobs)))
    t0 = time.perf_counter()
    results: dict[int, dict[str, Any]] = {}
    if processes == 1:
        for job in jobs:
            r = _train_and_evaluate(job)
            results[r["setting"]] = r
            note(f"setting {r['setting']}: value {r['value']:.6g} ({r['wall_time_s']:.0f} s)")
    else:
        with mp.get_context("spawn").Pool(processes) as pool:
            for r in pool.imap_unordered(_train_and_evaluate, jobs):
                results[r["setting"]] = r
                note(f"setting {r['setting']}: value {r['value']:.6g} ({r['wall_time_s']:.0f} s)")
    wall = time.perf_counter() - t0
    tables = TablesResult(results=results, settings={n: all_settings[n] for n in numbers}, subject_source=source,
                          config=cfg, quick=quick, seed=seed, episodes=episodes, wall_time_s=wall,
                          processes=processes, notes=notes)
    tables.save(out)
    return tables


__all__ = ["PAPER_TABLE3", "PAPER_TESTED", "Relation", "TablesResult", "relations", "rankings", "reward_groups",
           "find_subject1_model", "quick_config", "full_config", "reproduce"]
