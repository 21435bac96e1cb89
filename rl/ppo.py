"""Dual-agent PPO (paper eqs. 6-11): the training loop, read top to bottom like CleanRL's ``ppo.py``.

Each agent (``"human"``, ``"machine"``) owns an actor (3-layer MLP, softmax over its discrete actions) and a
critic (3-layer MLP, scalar value), :mod:`rl.networks`. Both learn from the one shared reward of eq. (5):
independent learners, the paper's scheme. ``centralised_critic=True`` feeds each critic the concatenation of both
agents' observations (MAPPO); the actors always see only their own agent's observation, so deployment is unchanged.

One training iteration (:meth:`DualAgentPPO.train_iteration`) is a rollout, then an update:

1. :meth:`~DualAgentPPO.collect`: ``num_steps`` steps of every episode with the current policies
   (:class:`rl.networks.RolloutPolicies`), into a :class:`RolloutBuffer`;
2. :meth:`~DualAgentPPO.update`: GAE advantages and returns (:func:`rl.losses.compute_gae`), then
   ``update_epochs`` epochs of shuffled minibatches, each one gradient step of the loss
   (:func:`rl.losses.ppo_loss_gradients`, back-propagated by :func:`rl.fast_update.mlp_backward_t`) and one Adam
   step (:class:`rl.fast_update.StackedAdam`).

``V(s_{t+1})`` at a time-limit truncation is the critic's value of the *final* observation (the environment's
auto-reset puts it in the step's ``final_obs``): truncation is not a terminal state. ``done_t = term_t or
trunc_t`` only cuts the GAE recursion.

CleanRL details kept: orthogonal initialisation (gain sqrt(2), actor head 0.01, critic head 1), Adam with eps
1e-5, per-minibatch advantage normalisation, global gradient-norm clipping (per agent, over its actor and
critic), linear learning-rate annealing, several epochs of shuffled minibatches, approximate KL
``mean((ratio - 1) - log ratio)`` and clip fraction. Added for this task: running observation normalisation
(stored normalised in the buffer, frozen into the exported actors) and return normalisation for the critics
(PopArt): the rewards of this task span four orders of magnitude between a random and a trained pair (returns of
-1e5 and -1e4 per episode), which a fixed scale cannot follow; every value the code reports
(:meth:`DualAgentPPO.values`, the metrics) is in reward units. Seeded and deterministic on CPU.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Protocol

import numpy as np
import torch

from rl.fast_update import MLPStack, StackedAdam, mlp_backward_t
from rl.losses import AgentBatch, compute_gae, explained_variance, ppo_loss_gradients, sample_categorical
from rl.networks import AgentModel, RolloutPolicies, mlp_forward_t, mlp_layers
from rl.ppo_config import PPOConfig


@dataclass
class BatchedStep:
    """One step of a batched two-agent environment (all arrays have leading size ``n``).

    Attributes
    ----------
    obs : dict of ndarray, each (n, obs_dim)
        Next observations (after auto-reset where an episode ended).
    reward : ndarray, (n,)
        Shared reward.
    terminated, truncated : ndarray of bool, (n,)
    final_obs : dict of ndarray, each (n, obs_dim)
        Last observation of each episode that ended this step (rows of the others unused).
    info : dict
    """

    obs: dict[str, np.ndarray]
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    final_obs: dict[str, np.ndarray]
    info: dict[str, Any] = dataclasses.field(default_factory=dict)


class BatchedEnv(Protocol):
    """What :class:`DualAgentPPO` needs from an environment (see :mod:`rl.training` for the adapter)."""

    num_envs: int
    obs_dims: Mapping[str, int]
    n_actions: Mapping[str, int]

    def reset(self, seed: int | None = None) -> dict[str, np.ndarray]: ...

    def step(self, actions: Mapping[str, np.ndarray]) -> BatchedStep: ...


@dataclass
class RolloutBuffer:
    """One rollout of ``T`` steps over ``n`` episodes, per agent where it differs."""

    obs_n: dict[str, torch.Tensor]          # (T, n, obs_dim) normalised at collection time
    actions: dict[str, torch.Tensor]        # (T, n)
    logprobs: dict[str, torch.Tensor]       # (T, n)
    values: dict[str, np.ndarray]           # (T, n), reward units
    next_values: dict[str, np.ndarray]      # (T, n)
    rewards: np.ndarray                     # (T, n), raw reward units
    terminated: np.ndarray                  # (T, n) bool
    dones: np.ndarray                       # (T, n) bool
    episode_returns: list[float]            # raw returns of episodes finished in this rollout
    episode_lengths: list[int]


class DualAgentPPO:
    """Two PPO learners (human, machine) on one shared reward.

    Parameters
    ----------
    obs_dims, n_actions : mapping agent -> int
        Observation sizes and numbers of discrete actions.
    config : PPOConfig
    seed : int
        Seeds torch (initialisation, action sampling, minibatch shuffling).

    Attributes
    ----------
    models : dict agent -> AgentModel
    optimizers : dict agent -> torch.optim.Adam
    update_index : int
        Updates done so far.
    global_step : int
        Environment steps done so far (summed over parallel episodes).
    """

    def __init__(self, obs_dims: Mapping[str, int], n_actions: Mapping[str, int], config: PPOConfig,
                 seed: int = 0):
        self.agents = tuple(obs_dims)
        self.config = config
        self.seed = int(seed)
        torch.set_num_threads(config.torch_threads)
        torch.manual_seed(self.seed)
        joint = sum(obs_dims.values())
        self.models = {a: AgentModel(obs_dims[a], n_actions[a], joint if config.centralised_critic else obs_dims[a],
                                     config.hidden_units, config.activation, config.value_norm,
                                     config.value_norm_beta) for a in self.agents}
        # each agent's actor then critic parameters: the order of AgentModel.parameters() and of mlp_backward_t
        self._parameters = {a: list(self.models[a].actor.parameters()) + list(self.models[a].critic.parameters())
                            for a in self.agents}
        # every network of the update padded to one input and one output size (see _epochs)
        self._stack_dims = (max(max(m.obs_dim, m.critic_dim) for m in self.models.values()),
                            max(m.n_actions for m in self.models.values()))
        # fused: torch's one-kernel Adam (the same update as the per-tensor default, rounded differently)
        self.optimizers = {a: torch.optim.Adam(self._parameters[a], lr=config.learning_rate, eps=1e-5, fused=True)
                           for a in self.agents}
        self.update_index = 0
        self.global_step = 0
        self._next_obs: dict[str, np.ndarray] | None = None
        self._ep_return: np.ndarray | None = None
        self._ep_length: np.ndarray | None = None

    # -- observation handling -------------------------------------------------------------
    def normalize(self, agent: str, obs: np.ndarray | torch.Tensor) -> torch.Tensor:
        """Normalised observation as the actor sees it (identity when ``normalize_obs`` is off)."""
        if not self.config.normalize_obs:
            return torch.as_tensor(np.asarray(obs, dtype=np.float32))
        return self.models[agent].obs_rms.normalize(obs)

    def critic_input(self, obs_n: Mapping[str, torch.Tensor], agent: str) -> torch.Tensor:
        """Own normalised observation, or every agent's concatenated (centralised critic)."""
        if self.config.centralised_critic:
            return torch.cat([obs_n[a] for a in self.agents], dim=-1)
        return obs_n[agent]

    @torch.inference_mode()
    def values(self, obs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Critics' values of raw observations, in reward units."""
        obs_n = {a: self.normalize(a, obs[a]) for a in self.agents}
        return {a: self.models[a].value(self.critic_input(obs_n, a)).double().numpy() for a in self.agents}

    @torch.inference_mode()
    def act(self, obs: Mapping[str, np.ndarray], greedy: bool = False) -> dict[str, np.ndarray]:
        """Actions for raw observations: sampled, or the most probable with ``greedy``.

        The actors' logits are the rollouts' (:class:`rl.networks.RolloutPolicies`), the arithmetic of the exported
        actors too (:class:`rl.numpy_policy.NumpyActor`); each agent samples from its own (:func:`sample_categorical`).
        """
        policies = RolloutPolicies(self.models, self.config)
        logits, _ = policies(policies.normalize(policies.joint(obs), update=False))
        out = {}
        for i, a in enumerate(self.agents):
            z = logits[i, :, :self.models[a].n_actions]
            out[a] = (torch.argmax(z, dim=-1) if greedy else sample_categorical(z)[0]).numpy()
        return out

    # -- rollout --------------------------------------------------------------------------
    def collect(self, env: BatchedEnv, num_steps: int | None = None, reset_seed: int | None = None) -> RolloutBuffer:
        """Run the current policies for ``num_steps`` steps on ``env``.

        The environment is reset (with ``reset_seed``, else the trainer's seed) on the first
        call and whenever ``reset_seed`` is given. Episodes still running at the end of a
        rollout are bootstrapped from the critic, so a reset before the next rollout acts as a
        time-limit truncation (the default rollout is one whole episode: nothing is cut).
        The steps run under ``torch.inference_mode``; the buffers are made outside it, so the
        update can take gradients through them.
        """
        T = num_steps or self.config.num_steps
        n = env.num_envs
        if self._next_obs is None or reset_seed is not None:
            self._next_obs = env.reset(seed=self.seed if reset_seed is None else reset_seed)
            self._ep_return = np.zeros(n)
            self._ep_length = np.zeros(n, dtype=np.int64)
        policies = RolloutPolicies(self.models, self.config)
        # each buffer is one numpy array over the agents (one write per step); the rollout's fields are views of it
        k, dim = len(self.agents), sum(self.models[a].obs_dim for a in self.agents)
        obs_n, actions, logprobs = (np.zeros((T, n, dim), np.float32), np.zeros((k, T, n), np.int64),
                                    np.zeros((k, T, n), np.float32))
        values, next_values = np.zeros((k, T, n)), np.zeros((k, T, n))
        ro = RolloutBuffer({a: torch.from_numpy(obs_n[:, :, c]) for a, c in zip(self.agents, policies.columns)},
                     dict(zip(self.agents, torch.from_numpy(actions))),
                     dict(zip(self.agents, torch.from_numpy(logprobs))), dict(zip(self.agents, values)),
                     dict(zip(self.agents, next_values)), np.zeros((T, n)), np.zeros((T, n), dtype=bool),
                     np.zeros((T, n), dtype=bool), [], [])
        with torch.inference_mode():
            try:
                self._fill_rollout(env, ro, policies, (obs_n, actions, logprobs, values, next_values))
            finally:
                policies.store()
        return ro

    def _fill_rollout(self, env: BatchedEnv, ro: RolloutBuffer, policies: RolloutPolicies, buffers: tuple) -> None:
        """Step ``env`` with the current policies, writing every step into ``buffers`` (``ro``'s fields' bases)."""
        obs_buf, act_buf, logp_buf, value_buf, next_value_buf = buffers
        n = env.num_envs
        obs = self._next_obs
        x = policies.normalize(policies.joint(obs), update=True)
        logits, v_cur = policies(x)
        for t in range(ro.rewards.shape[0]):
            act_np, logp = policies.sample(logits)
            obs_buf[t], act_buf[:, t], logp_buf[:, t], value_buf[:, t] = x, act_np, logp, v_cur
            step = env.step({a: act_np[i] for i, a in enumerate(self.agents)})
            self.global_step += n
            ro.rewards[t] = step.reward
            ro.terminated[t] = step.terminated
            done = np.logical_or(step.terminated, step.truncated)
            ro.dones[t] = done
            self._ep_return += step.reward
            self._ep_length += 1
            joint = policies.joint(step.obs)
            x = policies.normalize(joint, update=True)
            logits, v_next = policies(x)
            next_value_buf[:, t] = v_next
            if done.any():
                # V(s_{t+1}) of an ended episode is the critic's value of its *final* observation
                # (zeroed in the GAE where it terminated; bootstrapped where it was truncated)
                final = np.where(done[:, None], policies.joint(step.final_obs), joint)
                next_value_buf[:, t] = np.where(done, policies(policies.normalize(final, update=False))[1], v_next)
                for i in np.flatnonzero(done):
                    ro.episode_returns.append(float(self._ep_return[i]))
                    ro.episode_lengths.append(int(self._ep_length[i]))
                self._ep_return[done] = 0.0
                self._ep_length[done] = 0
            obs, v_cur = step.obs, v_next
        self._next_obs = obs

    # -- update ---------------------------------------------------------------------------
    def update(self, ro: RolloutBuffer) -> dict[str, float]:
        """Epochs of minibatch PPO updates of both agents on one rollout; returns metrics.

        The agents step in lockstep (one backward pass over both agents' losses per minibatch;
        their parameters are disjoint, so each gradient is the one its own loss gives). Each
        agent's minibatch permutations are drawn before the epochs, in the order an
        agent-after-agent loop draws them, so the result does not depend on the lockstep. With
        ``target_kl`` an agent's epochs may stop early, which changes how many permutations it
        draws: then the agents update one after the other, each drawing as it goes.
        """
        cfg = self.config
        if cfg.anneal_lr:
            frac = 1.0 - self.update_index / cfg.num_updates
            for opt in self.optimizers.values():
                opt.param_groups[0]["lr"] = max(frac, 0.0) * cfg.learning_rate
        metrics: dict[str, float] = {"charts/learning_rate": self.optimizers[self.agents[0]].param_groups[0]["lr"]}
        batches = {a: self._agent_batch(ro, a) for a in self.agents}
        if cfg.target_kl is None:
            perms = {a: [torch.randperm(ro.rewards.size) for _ in range(cfg.update_epochs)] for a in self.agents}
            metrics.update(self._epochs(batches, perms))
        else:
            for a in self.agents:
                metrics.update(self._epochs({a: batches[a]}, None))
        for a in self.agents:
            ret = batches[a].raw_returns
            metrics[f"losses/{a}/explained_variance"] = explained_variance(ro.values[a].ravel(), ret.ravel())
            metrics[f"values/{a}/mean_value"] = float(np.mean(ro.values[a]))
            metrics[f"values/{a}/mean_return_target"] = float(np.mean(ret))
        self.update_index += 1
        return metrics

    def _agent_batch(self, ro: RolloutBuffer, a: str) -> AgentBatch:
        """One agent's flattened rollout with GAE advantages and (PopArt-normalised) return targets."""
        cfg, m = self.config, self.models[a]
        B = ro.rewards.size
        adv, ret = compute_gae(ro.rewards, ro.values[a], ro.next_values[a], ro.terminated, ro.dones,
                               cfg.gamma, cfg.gae_lambda)
        b_ret = torch.as_tensor(ret.reshape(B), dtype=torch.float64)
        b_val = torch.as_tensor(ro.values[a].reshape(B), dtype=torch.float64)
        if cfg.value_norm:
            # PopArt: move the return statistics, keep the critic's reward-unit outputs
            m.value_norm.update(b_ret, m.critic_head)
            b_ret, b_val = m.value_norm.normalize(b_ret), m.value_norm.normalize(b_val)
        else:
            b_ret, b_val = b_ret.float(), b_val.float()
        critic_obs = (torch.cat([ro.obs_n[x].reshape(B, -1) for x in self.agents], dim=-1)
                      if cfg.centralised_critic else None)
        return AgentBatch(ro.obs_n[a].reshape(B, -1), critic_obs, ro.actions[a].reshape(B), ro.logprobs[a].reshape(B),
                           torch.as_tensor(adv.reshape(B), dtype=torch.float32), b_ret, b_val, ret)

    def _epochs(self, batches: Mapping[str, AgentBatch],
                perms: Mapping[str, list[torch.Tensor]] | None) -> dict[str, float]:
        """``update_epochs`` epochs of minibatch steps of the agents in ``batches``, in lockstep.

        ``perms``: each agent's permutation per epoch; None: draw them epoch by epoch (one agent,
        stopping early when its approximate KL passes ``target_kl``). Returns the loss metrics:
        those of each agent's last minibatch, and the clip fraction over all of them.

        The agents' actors and critics step as one :class:`MLPStack` (rows: the actors, then the critics),
        padded to the sizes of all of this learner's networks, so that an agent's arithmetic is the same
        whether it steps alone or with the other: the parameters and Adam's state are copied into the stack
        here and back into the modules and optimisers at the end (:class:`StackedAdam`).
        """
        cfg = self.config
        agents = tuple(batches)
        clipfracs: dict[str, list[torch.Tensor]] = {a: [] for a in agents}
        stats: dict[str, dict[str, float]] = {}
        n_mb, size = cfg.num_minibatches, cfg.minibatch_size
        models = [self.models[a] for a in agents]
        stack = MLPStack([mlp_layers(m.actor.net) for m in models] + [mlp_layers(m.critic.net) for m in models],
                         *self._stack_dims)
        adam = StackedAdam(stack, [self.optimizers[a] for a in agents], [self._parameters[a] for a in agents])
        try:
            for epoch in range(cfg.update_epochs):
                shuffled = {a: batches[a].take(perms[a][epoch] if perms is not None else
                                               torch.randperm(batches[a].size)) for a in agents}
                # the loss metrics: of the last minibatch of an epoch whose metrics are used (the early stop's
                # test of each epoch, else the last epoch's)
                watch = (perms is None and cfg.target_kl is not None) or epoch == cfg.update_epochs - 1
                for k in range(n_mb):
                    step = self._minibatch_step(adam, {a: shuffled[a].rows(k * size, (k + 1) * size)
                                                       for a in agents}, watch and k == n_mb - 1)
                    for a, (clipfrac, st) in step.items():
                        clipfracs[a].append(clipfrac)
                        if st is not None:
                            stats[a] = st
                if perms is None and cfg.target_kl is not None and stats[agents[0]]["approx_kl"] > cfg.target_kl:
                    break
        finally:
            adam.store()
        out: dict[str, float] = {}
        for a in agents:
            out.update({f"losses/{a}/{k}": v for k, v in stats[a].items()})
            out[f"losses/{a}/clipfrac"] = float(np.mean(torch.stack(clipfracs[a]).double().numpy()))
        return out

    @torch.no_grad()
    def _minibatch_step(self, adam: StackedAdam, minibatches: Mapping[str, AgentBatch], with_stats: bool
                        ) -> dict[str, tuple[torch.Tensor, dict[str, float] | None]]:
        """One gradient step of the agents of ``minibatches`` (``adam``: the stack of their actors, then their
        critics); per agent its clip fraction and (``with_stats``) the loss metrics.

        The loss of :func:`ppo_loss_gradients` through :func:`mlp_forward_t` / :func:`mlp_backward_t`
        (autograd's gradient, computed directly), then each agent's global norm clip over its actor and critic
        and its Adam step (:class:`StackedAdam`).
        """
        cfg, act = self.config, self.config.activation
        n, result = len(minibatches), {}
        for i, (a, mb) in enumerate(minibatches.items()):
            actor, critic = adam.net_layers[i], adam.net_layers[n + i]
            logits_t, saved_actor = mlp_forward_t(actor, mb.obs, act)
            values_t, saved_critic = mlp_forward_t(critic, mb.obs if mb.critic_obs is None else mb.critic_obs, act)
            grad_logits, grad_values, clipfrac, stats = ppo_loss_gradients(logits_t, values_t[0], mb, cfg, with_stats)
            mlp_backward_t(actor, saved_actor, grad_logits, act, out=adam.net_grads[i])
            mlp_backward_t(critic, saved_critic, grad_values[None], act, out=adam.net_grads[n + i])
            result[a] = clipfrac, stats
        adam.clip_and_step(cfg.max_grad_norm)
        return result

    def train_iteration(self, env: BatchedEnv, reset_seed: int | None = None) -> dict[str, float]:
        """Collect one rollout (see :meth:`collect` for ``reset_seed``), update on it; returns metrics."""
        t0 = time.perf_counter()
        ro = self.collect(env, reset_seed=reset_seed)
        t1 = time.perf_counter()
        losses = self.update(ro)
        t2 = time.perf_counter()
        metrics: dict[str, Any] = {"update": self.update_index, "global_step": self.global_step}
        metrics.update({
            "charts/episodic_return": float(np.mean(ro.episode_returns)) if ro.episode_returns else None,
            "charts/episodes": len(ro.episode_returns),
            "charts/rollout_reward_mean": float(np.mean(ro.rewards)),
            "time/rollout_s": t1 - t0, "time/update_s": t2 - t1,
            "charts/sps": ro.rewards.size / max(t2 - t0, 1e-9),
        })
        metrics.update(losses)
        return metrics

    # -- checkpoints ----------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume: networks, optimisers, counters, RNG (tensors and plain values only)."""
        return {"models": {a: self.models[a].state_dict() for a in self.agents},
                "optimizers": {a: self.optimizers[a].state_dict() for a in self.agents},
                "update_index": self.update_index, "global_step": self.global_step, "seed": self.seed,
                "torch_rng": torch.get_rng_state(), "config": self.config.to_dict()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        for a in self.agents:
            self.models[a].load_state_dict(state["models"][a])
            self.optimizers[a].load_state_dict(state["optimizers"][a])
            group = self.optimizers[a].param_groups[0]     # the fused implementation, whatever the checkpoint used
            group["fused"], group["foreach"] = True, None
        self.update_index = int(state["update_index"])
        self.global_step = int(state["global_step"])
        torch.set_rng_state(state["torch_rng"])
        self._next_obs = None  # the environment restarts at a resume (see rl.training)


def run_ppo(env: BatchedEnv, config: PPOConfig, seed: int = 0,
            callback: Callable[[DualAgentPPO, dict[str, float]], None] | None = None) -> DualAgentPPO:
    """Train from scratch for ``config.num_updates`` updates; ``callback(ppo, metrics)`` after each."""
    ppo = DualAgentPPO(env.obs_dims, env.n_actions, config, seed=seed)
    for _ in range(config.num_updates):
        metrics = ppo.train_iteration(env)
        if callback is not None:
            callback(ppo, metrics)
    return ppo


__all__ = ["PPOConfig", "BatchedStep", "BatchedEnv", "RolloutBuffer", "DualAgentPPO", "run_ppo"]
