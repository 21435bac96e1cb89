"""Dual-agent reinforcement learning: the batched simulator, the PettingZoo and gymnasium interfaces,
rewards, PPO, runs, evaluation and the paper's tables.

The notebook API: every name of ``__all__`` is importable from ``rl`` (``from rl import train,
evaluate_run, BatchedRehabSim``) and is imported from its module on first use, so ``import rl``
costs nothing and needs no torch; the torch-backed names (:func:`train`, :class:`DualAgentPPO`,
:func:`export_run`, ...) need the ``[train]`` extra when used, and the environments
(:func:`parallel_env`, :class:`RehabVectorEnv`) PettingZoo/gymnasium, in the same extra.

``rl.train`` and ``rl.reproduce`` are the functions :func:`rl.training.train` and
:func:`rl.reproduction.reproduce`, defined in the modules :mod:`rl.training` and :mod:`rl.reproduction`.

Modules
-------
* :mod:`rl.simulator`: :class:`BatchedRehabSim` (the whole signal chain for many episodes);
* :mod:`rl.env_config`: :class:`EnvConfig`, the reference trajectory, the observations' names;
* :mod:`rl.decisions`: :class:`DecisionTracker` (decision-rate windows, observations, reward; shared with deployment);
* :mod:`rl.chain`: the decision period's servo loop, written once (numpy and compiled);
* :mod:`rl.kernel`, :mod:`rl.kernel_bindings`: that loop compiled (numba) and the simulator's arrays as its records;
* :mod:`rl.rewards`: eqs. (1)-(5);
* :mod:`rl.env`: the PettingZoo ``ParallelEnv`` (:class:`RehabParallelEnv`, :func:`parallel_env`);
* :mod:`rl.vector_env`: the batched simulator as a gymnasium ``VectorEnv`` (:class:`RehabVectorEnv`);
* :mod:`rl.sb3_wrapper`: the joint gymnasium ``Env`` and an SB3 ``VecEnv`` (benchmarks);
* :mod:`rl.ppo_config`, :mod:`rl.ppo`: dual-agent PPO (:class:`PPOConfig`, :class:`DualAgentPPO`, the loop);
  :mod:`rl.losses` (its losses and their gradient), :mod:`rl.networks` (the actor and critic networks),
  :mod:`rl.fast_update` (the hand-written backward pass and the fused Adam step), :mod:`rl.mlp_kernels`
  (the networks' compiled float32 arithmetic);
* :mod:`rl.training`, :mod:`rl.runs`: training runs on disk (:func:`train`, :class:`TrainingRun`);
* :mod:`rl.rollout`, :mod:`rl.evaluate`: the one rollout and the evaluation of a run;
* :mod:`rl.export`, :mod:`rl.numpy_policy`: torch-free actors (``dammrl.actors/1``) and ONNX;
* :mod:`rl.jobs`: the one job runner (local processes or Ray);
* :mod:`rl.tables`, :mod:`rl.reproduction`: the paper's Tables 2 and 3.
"""

from submodels.lazy import lazy_exports

_SOURCES = {
    # the simulator and the environments
    "EnvConfig": "rl.env_config", "BatchedRehabSim": "rl.simulator", "DecisionTracker": "rl.decisions",
    "reference_angle_deg": "rl.env_config", "HUMAN_OBS_NAMES": "rl.env_config", "MACHINE_OBS_NAMES": "rl.env_config",
    "RehabParallelEnv": "rl.env", "parallel_env": "rl.env",
    "RehabVectorEnv": "rl.vector_env",
    "JointRehabEnv": "rl.sb3_wrapper",
    # rewards
    "tracking_penalty": "rl.rewards", "comfort_penalty": "rl.rewards", "effort_reward": "rl.rewards",
    "machine_reward": "rl.rewards", "combined_reward": "rl.rewards",
    # training
    "PPOConfig": "rl.ppo_config", "DualAgentPPO": "rl.ppo", "train": "rl.training", "TrainOptions": "rl.training",
    "TrainingRun": "rl.runs", "MetricsLog": "rl.runs", "load_trainer": "rl.runs", "read_metrics": "rl.runs",
    # policies, rollouts, evaluation
    "NumpyActor": "rl.numpy_policy", "ActorsFile": "rl.numpy_policy",
    "Policy": "rl.rollout", "Rollout": "rl.rollout", "actors_policy": "rl.rollout", "actors_rollout": "rl.rollout",
    "greedy_trace": "rl.rollout",
    "Evaluation": "rl.evaluate", "EpisodeStats": "rl.evaluate", "evaluate_run": "rl.evaluate",
    "evaluate_trainer": "rl.evaluate", "run_episodes": "rl.evaluate", "compare_policies": "rl.evaluate",
    "baseline_policies": "rl.evaluate", "fixed_policy": "rl.evaluate", "random_policy": "rl.evaluate",
    "ppo_policy": "rl.evaluate",
    # export
    "export_run": "rl.export", "export_actors": "rl.export", "export_onnx": "rl.export",
    # batch jobs, the paper's tables
    "Job": "rl.jobs", "TrainPart": "rl.jobs", "EvaluatePart": "rl.jobs", "TracePart": "rl.jobs",
    "run_jobs": "rl.jobs",
    "TablesResult": "rl.tables", "reproduce": "rl.reproduction",
}

__all__ = list(_SOURCES)

lazy_exports(__name__, _SOURCES)
