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

import dataclasses
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from rl.evaluate import DEFAULT_EVAL_SEED
from rl.jobs import EvaluatePart, Job, TracePart, TrainPart, run_jobs
from rl.ppo_config import PPOConfig
from rl.simulator import EnvConfig
from rl.tables import RULES, TablesResult, paper_table3, reward_groups
from submodels.errors import InputError
from submodels.io import atomic_path, write_json_atomic, write_text_atomic
from submodels.locking import lock_directory
from submodels.settings import Setting, load_settings
from submodels.subject import SubjectModel

QUICK_STEPS = 76_800       # 8 updates of 32 episodes x 300 decisions per setting
FULL_STEPS = 998_400       # 104 updates
#: Training seeds per setting unless told otherwise (the relations are decided over them).
DEFAULT_SEEDS = 3
_LOG = logging.getLogger(__name__)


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
    v0 = ev.get("critic_value_s0") or {}
    return {"setting": setting, "seed": run["seed"], "value": ev["value"], "value_std": ev["value_std"],
            "discounted_return": ev["discounted_return"], "critic_v0_human": v0.get("human"),
            "critic_v0_machine": v0.get("machine"),
            "value_sampled": ev["value_sampled"], "discounted_return_sampled": ev["discounted_return_sampled"],
            "human_action_mse": ev["human_action_mse_n2"], "tracking_mse_deg2": ev["tracking_mse_deg2"],
            **(ev.get("behaviour") or {}),
            "random_value": base["random"], "best_fixed_value": fixed[best], "best_fixed_pair": best,
            "paper_value": trained.paper_value, "reward": trained.reward.label(), "train_steps": run["global_step"],
            "train_wall_time_s": run["wall_time_s"], "wall_time_s": result["seconds"], "run_dir": result["run_dir"]}


def _subject(model: str | Path | SubjectModel | None, data_root: str | Path, notes: list[str],
             note: Callable[[str], None]) -> tuple[SubjectModel, str]:
    if isinstance(model, SubjectModel):
        return model, f"SubjectModel '{model.subject}'"
    if model is not None:
        return SubjectModel.load(model), str(model)
    found = find_subject1_model(data_root)
    if found is not None:
        return SubjectModel.load(found), str(found)
    msg = (f"no subject-1 model (dammrl.submodels/1, *subject01*.json) under {data_root}/: using the default "
           "SubjectModel(), the reference subject 1 of the synthetic data")
    note(f"note: {msg}")
    notes.append(msg)
    return SubjectModel(), "default SubjectModel()"


@dataclass(frozen=True)
class Variant:
    """One combination of open decisions: overrides of :class:`EnvConfig` and :class:`PPOConfig` fields."""

    env: Mapping[str, Any] = field(default_factory=dict)
    ppo: Mapping[str, Any] = field(default_factory=dict)

    @property
    def label(self) -> str:
        """``human_min_hold_s=0,reward_position_unit=rad`` (``default`` without overrides)."""
        items = [*self.env.items(), *self.ppo.items()]
        return ",".join(f"{k}={'auto' if v is None else v}" for k, v in items) or "default"


def _parse_value(text: str) -> Any:
    t = text.strip()
    if t.lower() in ("auto", "none"):
        return None
    for kind in (int, float):
        try:
            return kind(t)
        except ValueError:
            pass
    return t


#: How ``--vary`` axes combine: every combination, or each value alone beside the defaults.
DESIGNS = ("grid", "one-at-a-time")


def parse_vary(specs: Sequence[str], design: str = "grid") -> list[Variant]:
    """The variants of ``--vary KEY=V1,V2,...`` options.

    ``KEY`` is a field of :class:`rl.simulator.EnvConfig` or :class:`rl.ppo.PPOConfig` (optionally
    prefixed ``env.`` or ``ppo.``); ``auto``/``none`` is None (for ``human_min_hold_s``: the
    subject's response time). ``design`` ``"grid"``: every combination of the values given;
    ``"one-at-a-time"``: the defaults first, then one variant per value that differs from its
    default, all else at the defaults. Each variant is checked by building its configurations.
    """
    if design not in DESIGNS:
        raise InputError(f"unknown design {design!r} (known: {', '.join(DESIGNS)})", column="design")
    env_fields = {f.name for f in dataclasses.fields(EnvConfig)}
    ppo_fields = {f.name for f in dataclasses.fields(PPOConfig)}
    axes: list[tuple[str, str, list[Any]]] = []
    for spec in specs:
        key, sep, values = spec.partition("=")
        key = key.strip()
        where, _, name = key.rpartition(".")
        if not sep or not values.strip():
            raise InputError(f"--vary needs KEY=V1,V2,..., got {spec!r}", column="vary")
        if where not in ("", "env", "ppo") or (where != "ppo" and name not in env_fields and
                                               (where == "env" or name not in ppo_fields)):
            raise InputError(f"{key!r} is not a field of EnvConfig or PPOConfig", column="vary")
        part = "env" if (where == "env" or (not where and name in env_fields)) else "ppo"
        if part == "ppo" and name not in ppo_fields:
            raise InputError(f"{key!r} is not a field of PPOConfig", column="vary")
        axes.append((part, name, [_parse_value(v) for v in values.split(",")]))
    variants = [Variant()]
    if design == "grid":
        for part, name, values in axes:
            variants = [dataclasses.replace(v, **{part: {**getattr(v, part), name: x}})
                        for v in variants for x in values]
    else:
        defaults = {"env": EnvConfig(), "ppo": PPOConfig()}
        variants += [Variant(**{part: {name: x}}) for part, name, values in axes for x in values
                     if x != getattr(defaults[part], name)]
    for v in variants:
        try:
            EnvConfig.from_dict(dict(v.env))
            PPOConfig.from_dict(dict(v.ppo))
        except (ValueError, TypeError) as exc:
            raise InputError(f"variant {v.label}: {exc}", column="vary") from None
    return variants


@dataclass
class _Plan:
    """The jobs of one variant: every (seed, setting), in ``out/runs/seed<S>/setting<N>/``."""

    out: Path
    variant: Variant
    env_cfg: EnvConfig
    config: PPOConfig
    jobs: list[Job]


def _plan(out: Path, variant: Variant, *, numbers: Sequence[int], seeds: Sequence[int], subject: SubjectModel,
          config: PPOConfig, env_config: EnvConfig, episodes: int, baseline_episodes: int, progress: bool) -> _Plan:
    cfg = dataclasses.replace(config, **dict(variant.ppo))
    env_cfg = dataclasses.replace(env_config, **dict(variant.env)).resolved(subject)
    jobs = [Job(f"{variant.label}/seed{seed}/setting{n}", str(out / "runs" / f"seed{seed}" / f"setting{n}"),
                train=TrainPart(setting=n, model=subject.to_dict(), ppo=cfg.to_dict(), env=env_cfg.to_dict(),
                                seed=seed, resume=True, progress=progress),
                evaluate=EvaluatePart(episodes=episodes, baseline_episodes=baseline_episodes),
                trace=TracePart(seed=DEFAULT_EVAL_SEED, model=subject.to_dict()) if seed == seeds[0] else None)
            for seed in seeds for n in numbers]
    return _Plan(out, variant, env_cfg, cfg, jobs)


def _check_settings(settings: Sequence[int] | None) -> tuple[dict[int, Setting], list[int]]:
    all_settings = load_settings()
    numbers = sorted(settings) if settings is not None else sorted(all_settings)
    unknown = [n for n in numbers if n not in all_settings]
    if unknown:
        raise InputError(f"unknown setting(s) {unknown} (available {sorted(all_settings)})", column="settings")
    table3 = sorted(paper_table3(all_settings))
    if not set(table3) <= set(numbers):
        raise InputError(f"the tables need settings {table3} (the paper's Table 3)", column="settings")
    return {n: all_settings[n] for n in numbers}, numbers


def _seeds(seeds: int | Sequence[int] | None) -> list[int]:
    if seeds is None:
        seeds = DEFAULT_SEEDS
    out = list(range(int(seeds))) if isinstance(seeds, int) else [int(s) for s in seeds]
    if not out or len(set(out)) != len(out):
        raise InputError(f"needs one or more distinct seeds, got {seeds!r}", column="seeds")
    return out


@dataclass(frozen=True)
class ReproduceOptions:
    """How :func:`reproduce` and :func:`study` evaluate, where they run, and how they decide the relations.

    Attributes
    ----------
    episodes : int
        Evaluation episodes per setting and seed.
    baseline_episodes : int
        Episodes per baseline policy (random and every fixed action pair).
    processes : int
        Parallel jobs: local worker processes (at most one per run), or Ray tasks with ``backend="ray"``.
    backend : {"local", "ray"}
        The job runner's backend (:func:`rl.jobs.run_jobs`).
    progress : bool
        The trainers' progress bars from the workers.
    rule : str
        How seeds decide each relation (:data:`rl.tables.RULES`).
    figures : bool
        Write one figure per reward function (indicator, pressure difference, angle of the first
        seed's evaluation episode).
    """

    episodes: int = 16
    baseline_episodes: int = 4
    processes: int = 2
    backend: str = "local"
    progress: bool = False
    rule: str = "seeds"
    figures: bool = True


def _run_plans(plans: Sequence[_Plan], opts: ReproduceOptions, note: Callable[[str], None]
               ) -> dict[str, dict[str, Any]]:
    """Every plan's jobs on the one job runner; results by job label."""
    jobs = [j for p in plans for j in p.jobs]
    results: dict[str, dict[str, Any]] = {}

    def done(job: Job, result: Mapping[str, Any]) -> None:
        results[job.label] = dict(result)
        note(f"{job.label}: value {result['evaluation']['value']:.6g} ({result['seconds']:.0f} s)")

    run_jobs(jobs, workers=max(1, min(int(opts.processes), len(jobs))), backend=opts.backend, progress=done)
    return results


def _collect(plan: _Plan, results: Mapping[str, Mapping[str, Any]], *, settings: dict[int, Setting],
             seeds: Sequence[int], source: str, quick: bool, wall: float, notes: list[str],
             opts: ReproduceOptions) -> TablesResult:
    per: dict[int, list[dict[str, Any]]] = {n: [] for n in settings}
    traces: dict[int, Mapping[str, Any]] = {}
    for job in plan.jobs:
        res = results[job.label]
        n = job.train.setting
        per[n].append(_setting_result(n, res))
        if "trace" in res:
            traces[n] = res["trace"]
    tables = TablesResult(results=per, settings=settings, subject_source=source, config=plan.config, quick=quick,
                          seeds=list(seeds), episodes=opts.episodes, wall_time_s=wall, processes=opts.processes,
                          notes=list(notes), rule=opts.rule, env_config=plan.env_cfg.to_dict())
    if opts.figures and traces:
        tables.figures = plot_reward_traces(traces, settings, plan.out)
    tables.save(plan.out)
    return tables


def reproduce(out: str | Path, *, quick: bool = False, config: PPOConfig | None = None,
              seeds: int | Sequence[int] | None = None, model: str | Path | SubjectModel | None = None,
              data_root: str | Path = "data", env_config: EnvConfig | None = None,
              settings: Sequence[int] | None = None, options: ReproduceOptions | None = None,
              log: Callable[[str], None] | None = None) -> TablesResult:
    """Train and evaluate every setting with several seeds, then write ``out/tables.json`` and ``out/tables.md``.

    Parameters
    ----------
    out : path
        Output directory; each run goes to ``out/runs/seed<S>/setting<N>/`` (an interrupted
        reproduction resumes from those checkpoints).
    quick : bool
        Use :func:`quick_config` (a few minutes on 2 cores for all eight settings and three seeds).
    config : PPOConfig, optional
        Overrides the quick/full budget.
    seeds : int or sequence of int, optional
        Training seeds: a count (seeds ``0..N-1``) or the seeds (default :data:`DEFAULT_SEEDS`).
    model : path or SubjectModel, optional
        Subject model; default: the subject-1 model found under ``data_root``, else the
        default ``SubjectModel()`` (which is the reference subject 1 of the bundled synthetic data).
    env_config : EnvConfig, optional
        Its subject-derived defaults (the virtual human's hold) are resolved from the subject model.
    settings : sequence of int, optional
        Paper settings to run (default all eight; the relations need 2, 4, 6 and 8).
    options : ReproduceOptions, optional
        Evaluation episodes, parallel jobs and their backend, the relations' rule, figures.
    log : callable, optional
        ``log(text)`` for each finished job.
    """
    return study(out, [Variant()], quick=quick, config=config, seeds=seeds, model=model, data_root=data_root,
                 env_config=env_config, settings=settings, options=options, log=log)[0]


def study(out: str | Path, variants: Sequence[Variant], *, quick: bool = False, config: PPOConfig | None = None,
          seeds: int | Sequence[int] | None = None, model: str | Path | SubjectModel | None = None,
          data_root: str | Path = "data", env_config: EnvConfig | None = None,
          settings: Sequence[int] | None = None, options: ReproduceOptions | None = None,
          log: Callable[[str], None] | None = None) -> list[TablesResult]:
    """:func:`reproduce` for each variant of the open decisions, all runs on the one job runner.

    With one variant without overrides this is :func:`reproduce` (``out/tables.*``). Otherwise each
    variant's tables go to ``out/variants/<label>/`` and ``out/study.json`` / ``out/study.md`` hold
    one row per variant with every relation's verdict and effect size (:func:`write_study`).
    """
    note = log or _LOG.info
    opts = options or ReproduceOptions()
    if opts.rule not in RULES:
        raise InputError(f"unknown rule {opts.rule!r} (known: {sorted(RULES)})", column="rule")
    out = Path(out)
    with lock_directory(out, what="reproduction output"):      # one writer per output directory
        chosen, numbers = _check_settings(settings)
        seed_list = _seeds(seeds)
        notes: list[str] = []
        subject, source = _subject(model, data_root, notes, note)
        cfg = config or (quick_config() if quick else full_config())
        single = len(variants) == 1 and variants[0] == Variant()
        plans = [_plan(out if single else out / "variants" / v.label, v, numbers=numbers, seeds=seed_list,
                       subject=subject, config=cfg, env_config=env_config or EnvConfig(), episodes=opts.episodes,
                       baseline_episodes=opts.baseline_episodes, progress=opts.progress) for v in variants]
        t0 = time.perf_counter()
        results = _run_plans(plans, opts, note)
        wall = time.perf_counter() - t0
        tables = [_collect(p, results, settings=chosen, seeds=seed_list, source=source, quick=quick, wall=wall,
                           notes=notes, opts=opts) for p in plans]
        if not single:
            write_study(out, variants, tables, wall)
        return tables


def write_study(out: str | Path, variants: Sequence[Variant], tables: Sequence[TablesResult], wall_s: float
                ) -> dict[str, Path]:
    """``out/study.json`` and ``out/study.md``: one row per variant, every relation's verdict and effect."""
    out = Path(out)
    rows = []
    for v, t in zip(variants, tables):
        rows.append({"variant": v.label, "env": dict(v.env), "ppo": dict(v.ppo),
                     "tables": f"variants/{v.label}/tables.json",
                     "relations": [{"claim": r.claim, "verdict": r.verdict, "paper": r.paper,
                                    "effect": r.effect.to_dict(), "unit": r.unit, "seeds_agree": r.seeds_agree}
                                   for r in t.relations],
                     "settings": {str(n): {q: t.summary[n][q].mean for q in ("human_action_mse", "tracking_mse_deg2",
                                                                              "value", "rest_fraction")
                                           if q in t.summary[n]} for n in sorted(t.results)}})
    first = tables[0]
    data = {"schema": "dammrl.study/1", "seeds": first.seeds, "rule": first.rule, "rule_text": RULES[first.rule],
            "steps_per_setting": first.config.num_updates * first.config.batch_size, "wall_time_s": wall_s,
            "variants": rows}
    lines = ["# Study of the open decisions", "",
             f"{len(variants)} variants x {len(first.results)} settings x {len(first.seeds)} seeds, "
             f"{data['steps_per_setting']} training steps each; wall-clock time {wall_s:.0f} s. "
             f"Rule: a relation {RULES[first.rule]}. Each cell: verdict, then the claimed difference "
             "(positive where the relation holds) as mean [95 % interval] over seeds.", ""]
    claims = [r.claim for r in first.relations]
    lines += [f"{i + 1}. {c}" + ("" if first.relations[i].paper is None else " (drawn by the paper)")
              for i, c in enumerate(claims)]
    lines += ["", "| variant | " + " | ".join(f"R{i + 1}" for i in range(len(claims))) + " |",
              "|---|" + "---|" * len(claims)]
    for v, t in zip(variants, tables):
        cells = [f"{r.verdict} {r.effect.text('.3g')}" for r in t.relations]
        lines.append(f"| {v.label} | " + " | ".join(cells) + " |")
    lines += ["", "Per variant, human action MSE [N^2] / tracking MSE [deg^2] / rest share, mean over seeds:", "",
              "| variant | " + " | ".join(f"setting {n}" for n in sorted(first.results)) + " |",
              "|---|" + "---|" * len(first.results)]
    for v, t in zip(variants, tables):
        cells = [f"{t.summary[n]['human_action_mse'].mean:.4g} / {t.summary[n]['tracking_mse_deg2'].mean:.3g} / "
                 f"{100 * t.summary[n]['rest_fraction'].mean:.0f} %" if 'rest_fraction' in t.summary[n] else "-"
                 for n in sorted(t.results)]
        lines.append(f"| {v.label} | " + " | ".join(cells) + " |")
    return {"json": write_json_atomic(out / "study.json", data), "md": write_text_atomic(out / "study.md",
                                                                                        "\n".join(lines) + "\n")}


def plot_reward_traces(traces: Mapping[int, Mapping[str, Any]], settings: Mapping[int, Setting], out: Path
                       ) -> dict[str, str]:
    """One figure per reward function (the paper's Figures 5-8 analogue): per setting of that reward,
    the indicator shown, the pressure difference and the angle with its reference over one greedy
    evaluation episode. Returns reward label -> file name (SVG, in ``out``)."""
    from matplotlib.figure import Figure

    written = {}
    for i, (label, keys) in enumerate(reward_groups({n: settings[n] for n in traces}).items()):
        fig = Figure(figsize=(3.2 * len(keys), 6.0), layout="constrained")
        axes = fig.subplots(3, len(keys), sharex=True, squeeze=False)
        for j, n in enumerate(keys):
            sig = traces[n]["signals"]
            t = sig["time_s"]
            axes[0, j].step(t, sig["indicator"], where="post", lw=1)
            axes[0, j].set_title(f"setting {n}")
            axes[1, j].plot(t, sig["human_action_n"], lw=0.8)
            axes[2, j].plot(t, sig["reference_deg"], "k--", lw=0.8, label="reference")
            axes[2, j].plot(t, sig["angle_deg"], lw=0.8, label="pedal")
            axes[2, j].set_xlabel("time [s]")
        for row, name in enumerate(("indicator", "dp [N]", "angle [deg]")):
            axes[row, 0].set_ylabel(name)
        axes[2, 0].legend(fontsize=7, loc="lower left")
        fig.suptitle(f"{label}: one greedy evaluation episode per setting")
        name = f"traces-reward{i + 1}.svg"
        with atomic_path(out / name) as tmp:
            fig.savefig(tmp, format="svg")
        written[label] = name
    return written


__all__ = ["DEFAULT_SEEDS", "DESIGNS", "Variant", "ReproduceOptions", "find_subject1_model", "quick_config", "full_config", "parse_vary",
           "reproduce", "study", "write_study", "plot_reward_traces"]
