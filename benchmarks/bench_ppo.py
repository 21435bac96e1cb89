"""Our dual-agent PPO against Stable-Baselines3's PPO on the same task, in one run, on one core.

Prints JSON. All learners train on setting 4 of the paper for the same number of environment
steps (decisions summed over parallel episodes) with the same networks (actor and critic
64-64 tanh MLPs), the same PPO hyper-parameters (32 episodes x 300 decisions per rollout,
8 minibatches, 10 epochs, Adam 2e-3 annealed linearly, gamma 0.99, GAE lambda 0.95, clip 0.2,
entropy 0.001, value 0.5, gradient norm 0.5) and observation normalisation:

``ours``
    :class:`rl.ppo.DualAgentPPO`: two decentralised agents (human, machine), the batched simulator.
``sb3_dummy_vecenv``
    SB3 PPO, one joint ``MultiDiscrete([5, 2])`` agent that sees both agents' observations, on 32
    :class:`rl.sb3_wrapper.JointRehabEnv` gymnasium environments in SB3's ``DummyVecEnv`` (the
    standard way to use SB3), ``VecNormalize`` for observations and rewards.
``sb3_batched_vecenv``
    The same SB3 learner on :func:`rl.sb3_wrapper.batched_joint_vec_env`: one batched simulator
    behind SB3's ``VecEnv`` interface. It separates what batching the simulation buys from what
    the PPO implementation does.
``baseline`` (with ``--baseline-ppo FILE``)
    An earlier version of our learner loaded from a copy of its ``rl/ppo.py``, with copies of the ``rl``
    modules of that version it needs beside it (e.g. ``mkdir /tmp/before && for m in ppo mlp_kernels; do git
    show main:rl/$m.py > /tmp/before/$m.py; done``, then ``--baseline-ppo /tmp/before/ppo.py``), on the
    simulator loop ``--baseline-kernel``; ``speedup_vs_baseline`` and both learners' returns show the speed-up
    at equal return.

Returns: ``final_train_return`` is the mean episode return of the last rollout (sampled actions);
``eval_return`` the mean return of the most probable actions on 16 fresh episodes, the same
seeded episodes for every learner. ``speedup_*`` are ratios of decisions (environment steps)
per second within one seed's run. SB3's learning does not depend on which ``VecEnv`` steps the
episodes, so over several seeds the slow ``DummyVecEnv`` runs only on the first.

Where the time goes, per learner: ``sim_s`` inside the simulator's ``step`` (the same
:class:`rl.simulator.BatchedRehabSim` for every learner), ``update_s`` in the PPO updates (ours:
:meth:`DualAgentPPO.update`; SB3: ``PPO.train``), ``rollout_overhead_s`` the rest of the rollouts
(policies, buffers, wrappers). ``learner_s = wall_s - sim_s`` is what the learner itself costs, and
``learner_speedup_vs_*`` the ratio of its cost per decision between learners. ``cpu_speedup_vs_*`` compares
decisions per second of the process's CPU time, which a busy machine disturbs less than the wall clock.
``best_iteration_speedup_vs_*`` compares each learner's fastest training iteration (one rollout and
its update, the first left out as warm-up; wall clock): the learners run one after the other, so on
a machine whose load changes over minutes the whole-run ratios measure the load as much as the
learners, and the fastest iteration of each is the least disturbed.

Time to a return (``--curve``): every learner's greedy return on the same 16 evaluation episodes after
each training iteration, against its training wall clock (the evaluations' own time left out of every
clock above). ``time_to_return`` per seed: the training seconds and decisions at which each learner's
greedy return first reaches SB3's (batched ``VecEnv``) return at its full budget, null where it never
does within the budget; ``ratio`` is ours over SB3's. The race is in wall seconds, so ``--ours-steps N`` may give
our learner a longer budget in decisions than SB3's (e.g. the decisions it runs in SB3's wall time); its learning
rate then anneals over ``N``.

Usage: ``python benchmarks/bench_ppo.py [--steps 96000] [--setting 4] [--seeds 0 1 2] [--skip-dummy] [--curve]
[--ours-ppo JSON] [--ours-steps N] [--baseline-ppo FILE [--baseline-kernel numpy]] [--out FILE.json]`` (the JSON
is printed, and written to ``FILE.json`` with ``--out``).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import os
import sys
import time
from pathlib import Path
from types import ModuleType
from typing import Any, Callable, Iterator

from workbench.benchmarking import emit, machine, pin_one_core

pin_one_core()

import numpy as np  # noqa: E402
import torch  # noqa: E402

import rl.ppo  # noqa: E402
from rl.evaluate import run_episodes  # noqa: E402
from rl.kernel import KERNEL_ENV  # noqa: E402
from rl.ppo import PPOConfig  # noqa: E402
from rl.training import make_env, rollout_seed  # noqa: E402
from submodels.settings import load_setting  # noqa: E402
from submodels.subject import SubjectModel  # noqa: E402

EVAL_EPISODES = 16
EVAL_SEED = 777


def config(steps: int) -> PPOConfig:
    return PPOConfig(total_steps=steps, torch_threads=1)


class Stopwatch:
    """Seconds spent inside the callables it has wrapped (wall clock, summed)."""

    def __init__(self) -> None:
        self.seconds = 0.0

    def wrap(self, fn: Callable[..., Any]) -> Callable[..., Any]:
        def timed(*args: Any, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds += time.perf_counter() - t0
        return timed

    def time_steps(self, sims: list) -> "Stopwatch":
        """Time every ``sim.step`` of ``sims`` (an instance attribute shadows the method)."""
        for sim in sims:
            sim.step = self.wrap(sim.step)
        return self


def timings(steps: int, wall: float, cpu: float, sim_s: float, update_s: float, updates: int,
            marks: list[tuple[float, float]]) -> dict[str, float]:
    """Decisions/s and where the wall time went (see the module docstring).

    ``cpu_s`` is the process's CPU time over the same span: on a shared machine
    ``decisions_per_cpu_s`` is the steadier figure, since waiting for the core is not in it.
    ``marks``: ``(perf_counter, process_time)`` at the start of every training iteration and at the end.
    """
    per_iteration = np.diff(np.asarray(marks), axis=0)[1:]          # the first iteration: warm-up
    batch = steps / max(updates, 1)
    return {"env_steps": steps, "wall_s": wall, "decisions_per_s": steps / wall, "cpu_s": cpu,
            "decisions_per_cpu_s": steps / cpu, "sim_s": sim_s, "update_s": update_s,
            "rollout_overhead_s": wall - sim_s - update_s, "learner_s": wall - sim_s,
            "update_s_per_iteration": update_s / max(updates, 1),
            "best_iteration_s": float(per_iteration[:, 0].min()),
            "decisions_per_s_best_iteration": float(batch / per_iteration[:, 0].min()),
            "decisions_per_cpu_s_best_iteration": float(batch / per_iteration[:, 1].min())}


class TrainingClock:
    """Wall and CPU time with the greedy evaluations of a return curve left out, and that curve.

    ``curve``: whether :meth:`evaluate` records points (without it, it does nothing and the clock is the
    plain one). ``points``: ``(training wall s, decisions, greedy return)`` after each iteration.
    """

    def __init__(self, setting: Any, curve: bool) -> None:
        self.setting, self.curve = setting, curve
        self.points: list[tuple[float, int, float]] = []
        self._left_out = np.zeros(2)
        self.t0 = self.now()

    def now(self) -> tuple[float, float]:
        """``(perf_counter, process_time)`` less the evaluations' time so far."""
        return time.perf_counter() - self._left_out[0], time.process_time() - self._left_out[1]

    def evaluate(self, policy: Callable[[Any], Any], decisions: int) -> None:
        """A point of the curve: ``policy``'s greedy return on the evaluation episodes now (not timed)."""
        if not self.curve:
            return
        start, train_s = (time.perf_counter(), time.process_time()), self.now()[0] - self.t0[0]
        ev = run_episodes(policy, self.setting, episodes=EVAL_EPISODES, seed=EVAL_SEED)
        self.points.append((train_s, int(decisions), float(ev.returns.mean())))
        self._left_out += (time.perf_counter() - start[0], time.process_time() - start[1])

    def elapsed(self) -> tuple[float, float]:
        """Training wall and CPU seconds since the clock started."""
        now = self.now()
        return now[0] - self.t0[0], now[1] - self.t0[1]


def time_to(points: list[tuple[float, int, float]], target: float) -> dict[str, float] | None:
    """The first point of a return curve at or above ``target``: its training seconds and decisions (None: none)."""
    for train_s, decisions, ret in points:
        if ret >= target:
            return {"train_s": train_s, "decisions": decisions}
    return None


def _import_file(name: str, path: Path) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise SystemExit(f"--baseline-ppo: cannot import {path}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module                 # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def load_learner(path: Path) -> ModuleType:
    """A copy of an earlier ``rl/ppo.py``, imported from ``path`` as module ``baseline_ppo``.

    Copies of other modules of ``rl`` beside it (``mlp_kernels.py``, ...: the earlier versions of what it imports
    from ``rl``) are imported first, as ``baseline_<name>``, and stand in for ``rl.<name>`` while it is imported.
    """
    import rl

    here = Path(rl.__file__).parent
    stand_ins = {p.stem: _import_file(f"baseline_{p.stem}", p) for p in sorted(path.parent.glob("*.py"))
                 if p != path and (here / p.name).is_file()}
    saved = {name: (sys.modules.get(f"rl.{name}"), rl.__dict__.get(name)) for name in stand_ins}
    try:
        for name, module in stand_ins.items():
            sys.modules[f"rl.{name}"] = module
            rl.__dict__[name] = module
        return _import_file("baseline_ppo", path)
    finally:
        for name, (module, attr) in saved.items():
            for table, key, value in ((sys.modules, f"rl.{name}", module), (rl.__dict__, name, attr)):
                if value is None:
                    table.pop(key, None)
                else:
                    table[key] = value


@contextlib.contextmanager
def simulator_kernel(kernel: str | None) -> Iterator[None]:
    """Simulators built inside run the inner loop ``kernel`` (``rl.kernel.KERNEL_ENV``; None: as configured)."""
    before = os.environ.get(KERNEL_ENV)
    if kernel is not None:
        os.environ[KERNEL_ENV] = kernel
    try:
        yield
    finally:
        if before is None:
            os.environ.pop(KERNEL_ENV, None)
        else:
            os.environ[KERNEL_ENV] = before


def bench_ours(setting: int, steps: int, seed: int, learner: ModuleType = rl.ppo, kernel: str | None = None,
               curve: bool = False, overrides: dict[str, Any] | None = None) -> dict:
    """Our learner (``learner``: the module holding ``DualAgentPPO`` and ``PPOConfig``) on the batched simulator;
    with ``curve`` its greedy return after every iteration (:class:`TrainingClock`); ``overrides``: PPOConfig
    fields changed from the shared hyper-parameters."""
    cfg = learner.PPOConfig(total_steps=steps, torch_threads=1)
    if overrides:
        cfg = learner.PPOConfig.from_dict({**cfg.to_dict(), **overrides}, where="--ours-ppo")
    s = load_setting(setting)
    with simulator_kernel(kernel):
        env = make_env(s, SubjectModel(), cfg.num_envs, rollout_seed(seed, 0))
    sim = Stopwatch().time_steps([env.sim])
    ppo = learner.DualAgentPPO(env.obs_dims, env.n_actions, cfg, seed=seed)
    greedy = lambda obs: ppo.act(obs, greedy=True)      # noqa: E731
    clock = TrainingClock(s, curve)
    last, update_s, marks = None, 0.0, []
    for u in range(cfg.num_updates):
        marks.append(clock.now())
        m = ppo.train_iteration(env, reset_seed=rollout_seed(seed, u))
        update_s += m["time/update_s"]
        last = m["charts/episodic_return"] if m["charts/episodic_return"] is not None else last
        clock.evaluate(greedy, ppo.global_step)
    marks.append(clock.now())
    wall, cpu = clock.elapsed()
    ev = run_episodes(greedy, s, episodes=EVAL_EPISODES, seed=EVAL_SEED)
    return {**timings(ppo.global_step, wall, cpu, sim.seconds, update_s, cfg.num_updates, marks),
            "final_train_return": last, "eval_return": float(ev.returns.mean()),
            "eval_tracking_mse_deg2": float(ev.tracking_mse_deg2.mean()), "curve": clock.points}


def iteration_clock(clock: TrainingClock, policy: Callable[[Any], Any]):
    """An SB3 callback that records ``clock.now()`` at the start of every rollout (``marks``) and, after every
    update, a point of ``clock``'s curve."""
    from stable_baselines3.common.callbacks import BaseCallback

    class IterationClock(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.marks: list[tuple[float, float]] = []

        def _on_rollout_start(self) -> None:
            if self.marks:                                  # after an update
                clock.evaluate(policy, self.model.num_timesteps)
            self.marks.append(clock.now())

        def _on_step(self) -> bool:
            return True

    return IterationClock()


def bench_sb3(setting: int, steps: int, seed: int, batched: bool, curve: bool = False) -> dict:
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor, VecNormalize
    from torch import nn

    from rl.sb3_wrapper import JointRehabEnv, batched_joint_vec_env

    cfg = config(steps)
    s = load_setting(setting)
    if batched:
        venv = batched_joint_vec_env(s, cfg.num_envs, seed=rollout_seed(seed, 0))
        sim = Stopwatch().time_steps([venv.sim])
    else:
        venv = DummyVecEnv([lambda i=i: JointRehabEnv(s, seed=rollout_seed(seed, 0) + i) for i in range(cfg.num_envs)])
        sim = Stopwatch().time_steps([e.sim for e in venv.envs])
    venv = VecNormalize(VecMonitor(venv), norm_obs=True, norm_reward=True, gamma=cfg.gamma)
    model = PPO("MlpPolicy", venv, n_steps=cfg.num_steps, batch_size=cfg.minibatch_size, n_epochs=cfg.update_epochs,
                learning_rate=lambda progress_remaining: cfg.learning_rate * progress_remaining, gamma=cfg.gamma,
                gae_lambda=cfg.gae_lambda, clip_range=cfg.clip_coef, ent_coef=cfg.ent_coef, vf_coef=cfg.vf_coef,
                max_grad_norm=cfg.max_grad_norm, seed=seed, device="cpu", verbose=0,
                policy_kwargs=dict(net_arch=dict(pi=[cfg.hidden_units] * 2, vf=[cfg.hidden_units] * 2),
                                   activation_fn=nn.Tanh))
    train = Stopwatch()
    model.train = train.wrap(model.train)

    def policy(obs):
        x = venv.normalize_obs(np.concatenate([obs["human"], obs["machine"]], axis=1).astype(np.float32))
        a, _ = model.predict(x, deterministic=True)
        return {"human": a[:, 0], "machine": a[:, 1]}

    clock = TrainingClock(s, curve)
    iterations = iteration_clock(clock, policy)
    model.learn(total_timesteps=steps, callback=iterations)
    clock.evaluate(policy, model.num_timesteps)            # after the last update
    wall, cpu = clock.elapsed()
    iterations.marks.append(clock.now())
    recent = [ep["r"] for ep in list(model.ep_info_buffer)[-cfg.num_envs:]]
    venv.training = False
    ev = run_episodes(policy, s, episodes=EVAL_EPISODES, seed=EVAL_SEED)
    updates = -(-int(model.num_timesteps) // (cfg.num_envs * cfg.num_steps))
    return {**timings(int(model.num_timesteps), wall, cpu, sim.seconds, train.seconds, updates, iterations.marks),
            "final_train_return": float(np.mean(recent)) if recent else None, "eval_return": float(ev.returns.mean()),
            "eval_tracking_mse_deg2": float(ev.tracking_mse_deg2.mean()), "curve": clock.points}


LEARNERS = ("ours", "sb3_batched_vecenv", "sb3_dummy_vecenv", "baseline")


def bench_seed(setting: int, steps: int, seed: int, dummy: bool, baseline: tuple[ModuleType, str | None] | None,
               curve: bool = False, overrides: dict[str, Any] | None = None, ours_steps: int | None = None) -> dict:
    """Every learner on one seed, with ours' speed-ups over the others in the same run (and with ``curve`` the
    time each takes to SB3's return); ours trains ``ours_steps`` decisions (None: ``steps``)."""
    run = {"ours": bench_ours(setting, ours_steps or steps, seed, curve=curve, overrides=overrides),
           "sb3_batched_vecenv": bench_sb3(setting, steps, seed, batched=True, curve=curve)}
    if dummy:
        run["sb3_dummy_vecenv"] = bench_sb3(setting, steps, seed, batched=False)
    if baseline is not None:
        run["baseline"] = bench_ours(setting, steps, seed, *baseline)
    ours = run["ours"]
    for key in LEARNERS[1:]:
        if key in run:
            run[f"speedup_vs_{key}"] = ours["decisions_per_s"] / run[key]["decisions_per_s"]
            run[f"cpu_speedup_vs_{key}"] = ours["decisions_per_cpu_s"] / run[key]["decisions_per_cpu_s"]
            run[f"learner_speedup_vs_{key}"] = ((run[key]["learner_s"] / run[key]["env_steps"])
                                                / (ours["learner_s"] / ours["env_steps"]))
            run[f"best_iteration_speedup_vs_{key}"] = (ours["decisions_per_s_best_iteration"]
                                                      / run[key]["decisions_per_s_best_iteration"])
    if curve:
        sb3 = run["sb3_batched_vecenv"]
        target = sb3["curve"][-1][2]                         # SB3's greedy return at its full budget
        reached = {k: time_to(run[k]["curve"], target) for k in ("ours", "sb3_batched_vecenv")}
        run["time_to_return"] = {
            "target_return": target, **reached,
            "ratio": None if reached["ours"] is None else reached["ours"]["train_s"]
            / reached["sb3_batched_vecenv"]["train_s"]}
    return run


def summarise(runs: dict[str, dict]) -> dict:
    """Per learner: means over the seeds it ran on, and the per-seed decisions/s and eval returns."""
    summary: dict[str, Any] = {}
    for learner in LEARNERS:
        rows = {seed: r[learner] for seed, r in runs.items() if learner in r}
        if not rows:
            continue
        summary[learner] = {k: float(np.mean([r[k] for r in rows.values()])) for k in
                            ("decisions_per_s", "decisions_per_cpu_s", "decisions_per_s_best_iteration",
                             "decisions_per_cpu_s_best_iteration", "eval_return", "final_train_return",
                             "eval_tracking_mse_deg2",
                             "sim_s", "update_s", "rollout_overhead_s", "learner_s", "update_s_per_iteration")}
        summary[learner]["eval_return_std"] = float(np.std([r["eval_return"] for r in rows.values()]))
        summary[learner]["seeds"] = len(rows)
        summary[learner]["by_seed"] = {seed: {"decisions_per_s": r["decisions_per_s"], "eval_return": r["eval_return"]}
                                       for seed, r in rows.items()}
    for key in ("speedup_vs_sb3_batched_vecenv", "cpu_speedup_vs_sb3_batched_vecenv",
                "learner_speedup_vs_sb3_batched_vecenv", "best_iteration_speedup_vs_sb3_batched_vecenv",
                "speedup_vs_baseline", "cpu_speedup_vs_baseline", "best_iteration_speedup_vs_baseline"):
        if all(key in r for r in runs.values()):
            summary[f"mean_{key}"] = float(np.mean([r[key] for r in runs.values()]))
    if all("time_to_return" in r for r in runs.values()):
        reached = {seed: r["time_to_return"] for seed, r in runs.items()}
        summary["time_to_return"] = {
            "by_seed": reached,
            "ours_at_most_sb3_in_every_seed": all(t["ratio"] is not None and t["ratio"] <= 1.0
                                                  for t in reached.values())}
    return summary


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=96_000, help="environment steps per learner (default 96000)")
    p.add_argument("--setting", type=int, default=4)
    p.add_argument("--seeds", type=int, nargs="+", default=[0],
                   help="seeds; every learner runs on each, SB3 on DummyVecEnv only on the first (default 0)")
    p.add_argument("--skip-dummy", action="store_true", help="skip SB3 on DummyVecEnv (the slow one)")
    p.add_argument("--curve", action="store_true",
                   help="greedy return after every iteration, and the time each learner takes to SB3's final return")
    p.add_argument("--baseline-ppo", type=Path, help="also run the DualAgentPPO of this copy of an earlier rl/ppo.py")
    p.add_argument("--baseline-kernel", choices=("compiled", "numpy"),
                   help="simulator loop of the baseline learner (default: as configured)")
    p.add_argument("--ours-ppo", type=json.loads, default={}, metavar="JSON",
                   help="our learner's PPOConfig fields changed from the shared ones, "
                        "e.g. '{\"centralised_critic\": true}'")
    p.add_argument("--ours-steps", type=int, metavar="N",
                   help="environment steps of our learner alone (default --steps): with --curve, how far it may "
                        "train to reach SB3's return")
    p.add_argument("--out", type=Path, help="also write the JSON to this file")
    args = p.parse_args()
    torch.set_num_threads(1)
    baseline = None if args.baseline_ppo is None else (load_learner(args.baseline_ppo), args.baseline_kernel)
    out = {"benchmark": "ppo_vs_sb3", "setting": args.setting, "env_steps": args.steps, "seeds": args.seeds,
           "machine": machine(), "load_before": list(os.getloadavg()), "torch_threads": 1,
           "eval_episodes": EVAL_EPISODES, "ours_ppo": args.ours_ppo, "ours_steps": args.ours_steps or args.steps,
           "runs": {}}
    if baseline is not None:
        out["baseline"] = {"ppo": str(args.baseline_ppo), "kernel": args.baseline_kernel}
    for i, seed in enumerate(args.seeds):
        out["runs"][str(seed)] = bench_seed(args.setting, args.steps, seed, dummy=i == 0 and not args.skip_dummy,
                                            baseline=baseline, curve=args.curve, overrides=args.ours_ppo,
                                            ours_steps=args.ours_steps)
    out["summary"] = summarise(out["runs"])
    out["load_after"] = list(os.getloadavg())
    emit(out, args.out)


if __name__ == "__main__":
    main()
