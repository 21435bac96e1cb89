"""Tests of rl.ppo: GAE and losses against hand-computed values, the entropy sign, truncation
bootstrapping, the CleanRL details, determinism, and learning a small game with a known optimum."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch

from rl.fast_update import MLPStack, StackedAdam, mlp_backward_t
from rl.losses import (AgentBatch, approx_kl, categorical_entropy, clipped_surrogate_loss, compute_gae, critic_loss,
                       explained_variance, ppo_loss, ppo_loss_gradients)
from rl.networks import AgentModel, PopArtNormalizer, RolloutPolicies, RunningMeanStd, mlp3, mlp_forward_t, mlp_layers
from rl.ppo import BatchedStep, DualAgentPPO, PPOConfig, run_ppo
from submodels.errors import ConfigError


# ------------------------------------------------------------------------------------------
# Small batched two-agent environments with known answers
# ------------------------------------------------------------------------------------------
class CoordinationGame:
    """Contextual cooperative game: a cue ``s`` in {0, 1, 2} is drawn every step.

    The human sees ``one_hot(s)`` (3), the machine ``one_hot(s % 2)`` plus a constant (3).
    Shared reward 1 when ``a_human == s`` and ``a_machine == s % 2``, else 0. Episodes are
    truncated after ``length`` steps, so the optimum episode return is ``length``; a random
    pair gets ``length / 10`` on average.
    """

    def __init__(self, num_envs: int = 16, length: int = 8):
        self.num_envs, self.length = num_envs, length
        self.obs_dims = {"human": 3, "machine": 3}
        self.n_actions = {"human": 5, "machine": 2}

    def _obs(self):
        s = self.cue
        return {"human": np.eye(3)[s], "machine": np.concatenate([np.eye(2)[s % 2], np.ones((len(s), 1))], 1)}

    def reset(self, seed=None):
        self.rng = np.random.default_rng(seed)
        self.t = np.zeros(self.num_envs, dtype=int)
        self.cue = self.rng.integers(0, 3, self.num_envs)
        return self._obs()

    def step(self, actions):
        r = ((actions["human"] == self.cue) & (actions["machine"] == self.cue % 2)).astype(float)
        self.t += 1
        trunc = self.t >= self.length
        self.cue = self.rng.integers(0, 3, self.num_envs)
        final = self._obs()
        self.t[trunc] = 0
        return BatchedStep(self._obs(), r, np.zeros(self.num_envs, bool), trunc, final)


class ConstantReward:
    """Reward 1 every step, a constant observation, episodes end after ``length`` steps.

    ``terminal=False``: the end is a time-limit truncation, and the value of the (only)
    observation is the fixed point of ``V = 1 + gamma V``, i.e. ``1 / (1 - gamma)``.
    ``terminal=True``: the end is terminal, and the best constant estimate is the mean over
    the visited steps of ``(1 - gamma^k) / (1 - gamma)``, ``k = length .. 1`` remaining steps
    (4.138 for gamma 0.9, length 10).
    """

    def __init__(self, num_envs: int = 8, length: int = 10, terminal: bool = False):
        self.num_envs, self.length, self.terminal = num_envs, length, terminal
        self.obs_dims = {"human": 1, "machine": 1}
        self.n_actions = {"human": 2, "machine": 2}

    def reset(self, seed=None):
        self.t = np.zeros(self.num_envs, dtype=int)
        return {a: np.zeros((self.num_envs, 1)) for a in self.obs_dims}

    def step(self, actions):
        self.t += 1
        end = self.t >= self.length
        self.t[end] = 0
        obs = {a: np.zeros((self.num_envs, 1)) for a in self.obs_dims}
        none = np.zeros(self.num_envs, bool)
        return BatchedStep(obs, np.ones(self.num_envs), end if self.terminal else none,
                           none if self.terminal else end, obs)


class MarkedFinal:
    """Truncates after 3 steps; the final observation (2.0) differs from every other one (0.0)."""

    num_envs = 2
    obs_dims = {"human": 1, "machine": 1}
    n_actions = {"human": 2, "machine": 2}

    def reset(self, seed=None):
        self.t = 0
        return {a: np.zeros((2, 1)) for a in self.obs_dims}

    def step(self, actions):
        self.t += 1
        trunc = np.full(2, self.t % 3 == 0)
        obs = {a: np.zeros((2, 1)) for a in self.obs_dims}
        final = {a: np.full((2, 1), 2.0 if trunc[0] else 0.0) for a in self.obs_dims}
        return BatchedStep(obs, np.zeros(2), np.zeros(2, bool), trunc, final)


def small_config(**kw) -> PPOConfig:
    base = dict(total_steps=16 * 8 * 25, num_envs=16, num_steps=8, num_minibatches=4, update_epochs=4,
                learning_rate=3e-3, ent_coef=0.01, hidden_units=32)
    base.update(kw)
    return PPOConfig(**base)


# ------------------------------------------------------------------------------------------
# GAE, eqs. (6)-(7)
# ------------------------------------------------------------------------------------------
R3 = np.array([[1.0], [2.0], [3.0]])
V3 = np.array([[0.5], [1.0], [1.5]])
NV3 = np.array([[1.0], [1.5], [2.0]])     # V(s_{t+1}); the last is the bootstrap at the buffer end
F3 = np.zeros((3, 1), dtype=bool)


def test_gae_lambda_one_is_the_papers_eq6_by_hand():
    # deltas: 1 + .9*1 - .5 = 1.4;  2 + .9*1.5 - 1 = 2.35;  3 + .9*2 - 1.5 = 3.3
    # Q_2 = 3.3;  Q_1 = 2.35 + .9*3.3 = 5.32;  Q_0 = 1.4 + .9*5.32 = 6.188
    adv, ret = compute_gae(R3, V3, NV3, F3, F3, gamma=0.9, gae_lambda=1.0)
    np.testing.assert_allclose(adv[:, 0], [6.188, 5.32, 3.3], rtol=0, atol=1e-12)
    np.testing.assert_allclose(ret[:, 0], [6.688, 6.32, 4.8], rtol=0, atol=1e-12)   # eq. (7): R = Q + V


def test_gae_lambda_half_by_hand():
    # gamma lambda = .45:  A_2 = 3.3;  A_1 = 2.35 + .45*3.3 = 3.835;  A_0 = 1.4 + .45*3.835 = 3.12575
    adv, _ = compute_gae(R3, V3, NV3, F3, F3, gamma=0.9, gae_lambda=0.5)
    np.testing.assert_allclose(adv[:, 0], [3.12575, 3.835, 3.3], rtol=0, atol=1e-12)


def test_gae_equals_eq6_sum_on_random_data():
    rng = np.random.default_rng(3)
    T, n, g = 7, 4, 0.97
    r, v, nv = rng.normal(size=(T, n)), rng.normal(size=(T, n)), rng.normal(size=(T, n))
    adv, _ = compute_gae(r, v, nv, np.zeros((T, n), bool), np.zeros((T, n), bool), gamma=g, gae_lambda=1.0)
    delta = r + g * nv - v
    q = np.array([[sum(g ** (i - t) * delta[i, j] for i in range(t, T)) for j in range(n)] for t in range(T)])
    np.testing.assert_allclose(adv, q, atol=1e-12)


def test_gae_termination_drops_the_bootstrap_and_cuts_the_trace():
    term = np.array([[False], [True], [False]])
    # delta_1 = 2 - 1 = 1 (no V(s_2)), A_1 = 1, A_0 = 1.4 + .9*1 = 2.3, A_2 = 3.3
    adv, _ = compute_gae(R3, V3, NV3, term, term, gamma=0.9, gae_lambda=1.0)
    np.testing.assert_allclose(adv[:, 0], [2.3, 1.0, 3.3], atol=1e-12)


def test_gae_truncation_bootstraps_from_the_final_value_and_cuts_the_trace():
    trunc = np.array([[False], [True], [False]])
    # next_values[1] = V(final obs) = 1.5: delta_1 = 2 + .9*1.5 - 1 = 2.35, A_1 = 2.35 (A_2 not added)
    adv, _ = compute_gae(R3, V3, NV3, F3, trunc, gamma=0.9, gae_lambda=1.0)
    np.testing.assert_allclose(adv[:, 0], [1.4 + 0.9 * 2.35, 2.35, 3.3], atol=1e-12)


def test_gae_shape_mismatch_is_an_error():
    with pytest.raises(ValueError, match="one shape"):
        compute_gae(R3, V3, NV3[:2], F3, F3, 0.9, 1.0)


# ------------------------------------------------------------------------------------------
# Losses, eqs. (8)-(11)
# ------------------------------------------------------------------------------------------
def test_clipped_surrogate_by_hand():
    # ratios 1.5, 0.5, 1.0, 0.5 with A = 1, 1, -2, -1 and eps = 0.2:
    # -min(1.5, 1.2) = -1.2; -min(.5, .8) = -.5; -min(-2, -2) = 2; -min(-.5, -.8) = .8
    new = torch.log(torch.tensor([1.5, 0.5, 1.0, 0.5]))
    adv = torch.tensor([1.0, 1.0, -2.0, -1.0])
    loss = clipped_surrogate_loss(new, torch.zeros(4), adv, clip_coef=0.2)
    assert loss.item() == pytest.approx((-1.2 - 0.5 + 2.0 + 0.8) / 4, abs=1e-6)


def test_clipped_surrogate_has_no_gradient_beyond_the_clip():
    new = torch.log(torch.tensor([1.5])).requires_grad_()
    clipped_surrogate_loss(new, torch.zeros(1), torch.tensor([1.0]), 0.2).backward()
    assert new.grad.item() == 0.0


def test_critic_loss_eq8_by_hand():
    # 1/(2B) sum (R - V)^2 = ((2-1)^2 + (4-2)^2) / 4 = 1.25
    assert critic_loss(torch.tensor([1.0, 2.0]), torch.tensor([2.0, 4.0])).item() == pytest.approx(1.25)
    # clipped: V_old = 2, V = 3, eps = .2 -> V_clip = 2.2; max((4-3)^2, (4-2.2)^2) = 3.24; / 2
    v = critic_loss(torch.tensor([3.0]), torch.tensor([4.0]), torch.tensor([2.0]), 0.2)
    assert v.item() == pytest.approx(1.62, abs=1e-6)


def test_entropy_eq11_by_hand():
    assert categorical_entropy(torch.zeros(4)).item() == pytest.approx(math.log(4), abs=1e-6)
    p = torch.tensor([0.5, 0.25, 0.25])
    assert categorical_entropy(torch.log(p)).item() == pytest.approx(0.5 * math.log(2) + 0.5 * math.log(4), abs=1e-6)


def test_entropy_enters_as_a_bonus_not_the_papers_printed_sign():
    # pg 1, critic 2, entropy .5, alpha .1, c_v .5: 1 - .05 + 1 = 1.95 (eq. 9 as printed would give 2.05)
    total = ppo_loss(torch.tensor(1.0), torch.tensor(2.0), torch.tensor([0.5]), ent_coef=0.1, vf_coef=0.5)
    assert total.item() == pytest.approx(1.95)
    # one gradient step on the loss raises the entropy; the printed sign (+ alpha K) would lower it
    def step(sign: float) -> float:
        logits = torch.tensor([3.0, 0.0, -1.0], requires_grad=True)
        k = categorical_entropy(logits)
        loss = ppo_loss(torch.tensor(0.0), torch.tensor(0.0), k, 0.1, 0.5) if sign > 0 else 0.1 * k
        loss.backward()
        with torch.no_grad():
            return categorical_entropy(logits - 1.0 * logits.grad).item() - k.item()

    assert step(+1) > 0 > step(-1)


def test_explained_variance_and_approx_kl_by_hand():
    # var([1,2,3]) = 2/3, var([0,0,-1]) = 2/9 -> 1 - 1/3
    assert explained_variance(np.array([1.0, 2.0, 4.0]), np.array([1.0, 2.0, 3.0])) == pytest.approx(2 / 3)
    assert math.isnan(explained_variance(np.ones(3), np.ones(3)))
    # ((1 - 1) - 0 + (2 - 1) - ln 2) / 2
    kl = approx_kl(torch.tensor([0.0, math.log(2.0)])).item()
    assert kl == pytest.approx((1 - math.log(2)) / 2, abs=1e-7)


# ------------------------------------------------------------------------------------------
# Networks and normalisers
# ------------------------------------------------------------------------------------------
def test_mlp3_orthogonal_init_and_shape():
    torch.manual_seed(0)
    net = mlp3(5, 64, 3, out_std=0.01)
    linears = [m for m in net if isinstance(m, torch.nn.Linear)]
    assert [tuple(m.weight.shape) for m in linears] == [(64, 5), (64, 64), (3, 64)]
    w1 = linears[1].weight.detach()
    torch.testing.assert_close(w1.T @ w1, 2.0 * torch.eye(64), atol=1e-4, rtol=0)   # gain sqrt(2)
    w3 = linears[2].weight.detach()
    torch.testing.assert_close(w3 @ w3.T, 1e-4 * torch.eye(3), atol=1e-8, rtol=0)   # gain 0.01
    assert all(float(m.bias.detach().abs().max()) == 0.0 for m in linears)


def test_running_mean_std_matches_numpy():
    rng = np.random.default_rng(0)
    a, b = rng.normal(3.0, 2.0, (50, 2)), rng.normal(-1.0, 0.5, (70, 2))
    rms = RunningMeanStd(2)
    rms.update(torch.as_tensor(a))
    rms.update(torch.as_tensor(b))
    both = np.concatenate([a, b])
    np.testing.assert_allclose(rms.mean.numpy(), both.mean(0), rtol=1e-5)
    np.testing.assert_allclose(rms.var.numpy(), both.var(0), rtol=1e-5)


def test_popart_statistics_by_hand_and_outputs_preserved():
    torch.manual_seed(0)
    head = torch.nn.Linear(4, 1)
    pop = PopArtNormalizer(beta=0.5)
    h = torch.randn(6, 4)
    pop.update(torch.tensor([1.0, 3.0]), head)           # first batch: mean 2, std 1
    assert pop.mu.item() == pytest.approx(2.0) and pop.std.item() == pytest.approx(1.0)
    before = pop.denormalize(head(h).squeeze(-1)).detach()
    pop.update(torch.tensor([5.0, 7.0]), head)
    # debiased EMA: mean (.25*2 + .5*6)/.75 = 4.6667, mean square (.25*5 + .5*37)/.75 = 26.333
    assert pop.mu.item() == pytest.approx(14 / 3)
    assert pop.std.item() == pytest.approx(math.sqrt(79 / 3 - (14 / 3) ** 2))
    after = pop.denormalize(head(h).squeeze(-1)).detach()
    torch.testing.assert_close(after, before, atol=1e-5, rtol=1e-6)


def test_config_validation_names_the_field():
    with pytest.raises(ConfigError, match="num_minibatches"):
        PPOConfig(num_envs=3, num_steps=5, num_minibatches=4)
    with pytest.raises(ConfigError, match="gae_lambda"):
        PPOConfig(gae_lambda=1.5)
    with pytest.raises(ConfigError, match="ppo.bogus"):
        PPOConfig.from_dict({"bogus": 1})
    help_ = PPOConfig.field_help()
    assert "paper" in help_["gae_lambda"] and set(help_) == set(PPOConfig().to_dict())


# ------------------------------------------------------------------------------------------
# The trainer
# ------------------------------------------------------------------------------------------
def test_collect_bootstraps_truncation_from_the_final_observation():
    env = MarkedFinal()
    ppo = DualAgentPPO(env.obs_dims, env.n_actions, PPOConfig(num_envs=2, num_steps=3, num_minibatches=1,
                                                             normalize_obs=False), seed=0)
    ro = ppo.collect(env)
    assert ro.dones[2].all() and not ro.terminated.any()
    v_final = ppo.values({a: np.full((2, 1), 2.0) for a in env.obs_dims})
    v_reset = ppo.values({a: np.zeros((2, 1)) for a in env.obs_dims})
    for a in env.obs_dims:      # (the rollout's joint network and the modules round differently in float32)
        np.testing.assert_allclose(ro.next_values[a][2], v_final[a], rtol=1e-6, atol=1e-6)    # V(final), not V(reset)
        assert not np.allclose(v_final[a], v_reset[a], rtol=1e-6, atol=1e-4)
        np.testing.assert_allclose(ro.next_values[a][0], v_reset[a], rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("terminal", [False, True], ids=["truncated", "terminated"])
def test_critic_learns_the_bootstrapped_value_of_a_time_limit(terminal):
    gamma, length = 0.9, 10
    env = ConstantReward(num_envs=8, length=length, terminal=terminal)
    # lambda = 1 (the paper's eq. 6): the critic's fixed point is the Monte Carlo one below
    cfg = PPOConfig(total_steps=8 * 20 * 30, num_envs=8, num_steps=20, num_minibatches=2, update_epochs=8,
                    gamma=gamma, gae_lambda=1.0, learning_rate=3e-3, anneal_lr=False, hidden_units=16)
    ppo = run_ppo(env, cfg, seed=0)
    v = ppo.values({a: np.zeros((1, 1)) for a in env.obs_dims})
    truncated_value = 1 / (1 - gamma)                                                          # 10
    terminal_value = np.mean([(1 - gamma ** k) / (1 - gamma) for k in range(1, length + 1)])   # 4.1381
    assert terminal_value == pytest.approx(4.1381, abs=1e-4)
    expected = terminal_value if terminal else truncated_value
    for a in env.obs_dims:
        assert v[a][0] == pytest.approx(expected, rel=0.02), (a, v[a][0], expected)


def test_cleanrl_details_adam_eps_and_lr_annealing():
    env = CoordinationGame(num_envs=4, length=4)
    cfg = PPOConfig(total_steps=4 * 4 * 4, num_envs=4, num_steps=4, num_minibatches=2, learning_rate=1e-3)
    ppo = DualAgentPPO(env.obs_dims, env.n_actions, cfg, seed=0)
    assert all(opt.param_groups[0]["eps"] == 1e-5 for opt in ppo.optimizers.values())
    lrs = [ppo.train_iteration(env)["charts/learning_rate"] for _ in range(cfg.num_updates)]
    np.testing.assert_allclose(lrs, [1e-3, 0.75e-3, 0.5e-3, 0.25e-3])             # (1 - k/N) lr


def test_metrics_are_namespaced_per_agent():
    env = CoordinationGame(num_envs=4, length=4)
    ppo = DualAgentPPO(env.obs_dims, env.n_actions, small_config(num_envs=4, num_steps=4, num_minibatches=2), seed=0)
    m = ppo.train_iteration(env)
    for a in ("human", "machine"):
        for k in ("pg_loss", "v_loss", "entropy", "approx_kl", "clipfrac", "explained_variance"):
            assert f"losses/{a}/{k}" in m
    assert m["charts/episodes"] == 4 and m["global_step"] == 16


def test_seeded_runs_are_deterministic():
    def weights(seed):
        env = CoordinationGame(num_envs=8, length=4)
        ppo = run_ppo(env, small_config(total_steps=8 * 8 * 3, num_envs=8), seed=seed)
        return torch.cat([p.detach().flatten() for m in ppo.models.values() for p in m.parameters()])

    a, b, c = weights(1), weights(1), weights(2)
    assert torch.equal(a, b)
    assert not torch.equal(a, c)


def test_state_dict_round_trip_through_weights_only_load(tmp_path):
    env = CoordinationGame(num_envs=4, length=4)
    cfg = small_config(num_envs=4, num_steps=4, num_minibatches=2)
    ppo = DualAgentPPO(env.obs_dims, env.n_actions, cfg, seed=0)
    ppo.train_iteration(env)
    torch.save(ppo.state_dict(), tmp_path / "c.pt")
    other = DualAgentPPO(env.obs_dims, env.n_actions, cfg, seed=5)
    other.load_state_dict(torch.load(tmp_path / "c.pt", weights_only=True))
    obs = env.reset(seed=0)
    for a in env.obs_dims:
        np.testing.assert_array_equal(ppo.values(obs)[a], other.values(obs)[a])
    assert other.update_index == 1 and other.global_step == 16


@pytest.mark.parametrize("centralised", [False, True], ids=["independent", "centralised-critic"])
def test_learns_the_coordination_game_optimum(centralised):
    """Known optimum: return = episode length (8); random pair: 0.8."""
    env = CoordinationGame(num_envs=16, length=8)
    ppo = run_ppo(env, small_config(centralised_critic=centralised), seed=0)
    assert ppo.models["human"].critic.net[0].in_features == (6 if centralised else 3)
    test_env = CoordinationGame(num_envs=64, length=8)
    obs, ret = test_env.reset(seed=99), np.zeros(64)
    for _ in range(8):
        step = test_env.step(ppo.act(obs, greedy=True))
        ret += step.reward
        obs = step.obs
    assert ret.mean() >= 0.95 * 8, ret.mean()


# ------------------------------------------------------------------------------------------
# The faster learner (issue 14): what it changed, and that learning did not
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("activation, norm_adv, clip_vloss", [("tanh", True, False), ("relu", False, True),
                                                              ("tanh", True, True)])
def test_hand_written_gradients_equal_autograd_of_the_loss_functions(activation, norm_adv, clip_vloss):
    """The learner's step (mlp_forward_t, ppo_loss_gradients, mlp_backward_t) gives autograd's gradient of
    ppo_loss(clipped_surrogate_loss, critic_loss, categorical_entropy) through the nn.Module networks (float64)."""
    torch.manual_seed(0)
    cfg = PPOConfig(activation=activation, norm_adv=norm_adv, clip_vloss=clip_vloss, ent_coef=0.05, vf_coef=0.7)
    model = AgentModel(4, 5, 4, hidden=16, activation=activation).double()
    n = 256
    obs = torch.randn(n, 4, dtype=torch.float64)
    actions = torch.randint(0, 5, (n,))
    with torch.no_grad():
        logp_now = torch.log_softmax(model.actor(obs), -1).gather(-1, actions[:, None]).squeeze(-1)
        old_values = model.critic(obs) + 0.5 * torch.randn(n, dtype=torch.float64)
    old_logp = logp_now + 0.4 * torch.randn(n, dtype=torch.float64)     # ratios on both sides of the clip
    adv = 2.0 * torch.randn(n, dtype=torch.float64) + 0.3
    returns = torch.randn(n, dtype=torch.float64)
    batch = AgentBatch(obs, None, actions, old_logp, adv, returns, old_values)
    params = list(model.actor.parameters()) + list(model.critic.parameters())

    logits, values = model.actor(obs), model.critic(obs)
    a = (adv - adv.mean()) / (adv.std() + 1e-8) if norm_adv else adv
    new_logp = torch.log_softmax(logits, -1).gather(-1, actions[:, None]).squeeze(-1)
    pg = clipped_surrogate_loss(new_logp, old_logp, a, cfg.clip_coef)
    v_loss = critic_loss(values, returns, old_values if clip_vloss else None, cfg.clip_coef if clip_vloss else None)
    want = torch.autograd.grad(ppo_loss(pg, v_loss, categorical_entropy(logits), cfg.ent_coef, cfg.vf_coef), params)

    actor, critic = mlp_layers(model.actor.net), mlp_layers(model.critic.net)
    logits_t, saved_actor = mlp_forward_t(actor, obs, activation)
    values_t, saved_critic = mlp_forward_t(critic, obs, activation)
    g_logits, g_values, clipfrac, stats = ppo_loss_gradients(logits_t, values_t[0], batch, cfg, with_stats=True)
    got = mlp_backward_t(actor, saved_actor, g_logits, activation) + mlp_backward_t(critic, saved_critic,
                                                                                   g_values[None], activation)
    assert 0.1 < float(clipfrac) < 0.9                                  # both branches of the clip are exercised
    for p, w, g in zip(params, want, got):
        assert g.shape == p.shape
        torch.testing.assert_close(g, w, rtol=1e-9, atol=1e-12)
    assert stats["pg_loss"] == pytest.approx(pg.item(), rel=1e-12) and stats["v_loss"] == pytest.approx(v_loss.item())
    assert stats["entropy"] == pytest.approx(categorical_entropy(logits).mean().item())


@pytest.mark.parametrize("centralised, activation", [(False, "tanh"), (True, "relu")])
def test_rollout_policies_equal_each_agents_modules(centralised, activation):
    """The rollouts' joint network gives each agent's normalisation, actor logits and critic value."""
    env = CoordinationGame(num_envs=16)
    cfg = small_config(centralised_critic=centralised, activation=activation)
    ppo = DualAgentPPO(env.obs_dims, env.n_actions, cfg, seed=3)
    rng = np.random.default_rng(0)
    for m in ppo.models.values():                                         # statistics and value scale away from 0, 1
        m.obs_rms.update(rng.normal(1.0, 3.0, size=(50, m.obs_dim)))
        m.value_norm.update(torch.as_tensor(rng.normal(-40.0, 9.0, size=200)), m.critic_head)
    obs = {a: rng.normal(size=(16, d)) for a, d in env.obs_dims.items()}
    policies = RolloutPolicies(ppo.models, cfg)
    x = policies.normalize(policies.joint(obs), update=False)
    logits, values = policies(x)
    want_values = ppo.values(obs)
    with torch.no_grad():
        for i, a in enumerate(ppo.agents):
            np.testing.assert_allclose(x[:, policies.columns[i]], ppo.normalize(a, obs[a]).numpy(), atol=1e-6)
            want = ppo.models[a].actor(ppo.normalize(a, obs[a])).numpy()
            np.testing.assert_allclose(logits[i, :, :env.n_actions[a]].numpy(), want, rtol=0, atol=1e-5)
            assert torch.isneginf(logits[i, :, env.n_actions[a]:]).all()                # padding: never sampled
            # float32 outputs times sigma ~ 9, plus mu ~ -40: rounding ~ 1e-5 in reward units
            np.testing.assert_allclose(values[i], want_values[a], rtol=0, atol=1e-4)
    batch = {a: rng.normal(size=(16, d)) for a, d in env.obs_dims.items()}
    want_rms = {a: copy.deepcopy(ppo.models[a].obs_rms) for a in ppo.agents}
    policies.normalize(policies.joint(batch), update=True)
    policies.store()
    for a in ppo.agents:                                     # the joint update is RunningMeanStd.update, bit for bit
        want_rms[a].update(batch[a])
        for key in ("mean", "var", "count"):
            np.testing.assert_array_equal(getattr(ppo.models[a].obs_rms, key).numpy(),
                                          getattr(want_rms[a], key).numpy())


def test_lockstep_update_equals_the_agent_after_agent_loop():
    """Both agents step in lockstep; with the permutations drawn up front the result is bit for bit that of
    updating one agent after the other (each drawing its permutations as it goes, as with ``target_kl``)."""
    env = CoordinationGame(num_envs=8, length=4)
    cfg = small_config(num_envs=8, num_steps=8, num_minibatches=2, update_epochs=3)
    a, b = (DualAgentPPO(env.obs_dims, env.n_actions, cfg, seed=4) for _ in range(2))
    torch.manual_seed(11)
    ro = a.collect(env)
    state = copy.deepcopy(a.state_dict())
    metrics = a.update(ro)
    b.load_state_dict(state)
    sequential = {}
    for agent in b.agents:
        sequential.update(b._epochs({agent: b._agent_batch(ro, agent)}, None))
    for agent in a.agents:
        for x, y in zip(a.models[agent].state_dict().values(), b.models[agent].state_dict().values()):
            assert torch.equal(x, y)
    assert {k: metrics[k] for k in sequential} == sequential
    assert b.update_index == 0 and a.update_index == 1


@pytest.mark.parametrize("target_kl, epochs_run", [(1e-12, 1), (None, 3)], ids=["early-stop", "all-epochs"])
def test_target_kl_stops_each_agents_epochs_early(target_kl, epochs_run):
    """With ``target_kl`` each agent updates on its own and stops after the epoch whose last minibatch's
    approximate KL passes it (here after the first: any step moves the policy by more than 1e-12); its Adam
    step count says how many minibatch steps it took. Without, every agent runs every epoch."""
    env = CoordinationGame(num_envs=8, length=4)
    cfg = small_config(num_envs=8, num_steps=8, num_minibatches=2, update_epochs=3, target_kl=target_kl)
    ppo = DualAgentPPO(env.obs_dims, env.n_actions, cfg, seed=0)
    m = ppo.train_iteration(env)
    for a in ppo.agents:
        assert {float(s["step"]) for s in ppo.optimizers[a].state.values()} == {2.0 * epochs_run}
        assert len(ppo.optimizers[a].state) == 12 and m[f"losses/{a}/approx_kl"] > 1e-12


@pytest.mark.parametrize("written_with", [{"foreach": None}, {"foreach": True}], ids=["per-tensor", "multi-tensor"])
def test_adam_stays_fused_after_loading_a_checkpoint_of_another_implementation(written_with):
    env = CoordinationGame(num_envs=4, length=4)
    cfg = small_config(num_envs=4, num_steps=4, num_minibatches=2)
    ppo = DualAgentPPO(env.obs_dims, env.n_actions, cfg, seed=0)
    ppo.train_iteration(env)
    state = ppo.state_dict()
    for opt in state["optimizers"].values():                      # as written before issue 14, or after its first part
        opt["param_groups"][0].update(fused=None, **written_with)
    other = DualAgentPPO(env.obs_dims, env.n_actions, cfg, seed=0)
    other.load_state_dict(state)
    assert all(o.param_groups[0]["fused"] is True and not o.param_groups[0]["foreach"]
               for o in other.optimizers.values())
    other.train_iteration(env)
    assert other.update_index == 2


@pytest.mark.parametrize("max_grad_norm", [math.inf, 0.05], ids=["unclipped", "clipped"])
def test_the_learners_stacked_adam_is_clip_grad_norm_and_torchs_fused_adam(max_grad_norm):
    """StackedAdam (both agents' networks as zero-padded rows of one stack, one norm per agent, one fused Adam
    call) against nn.utils.clip_grad_norm_ and each agent's own torch.optim.Adam(fused=True).step(), over three
    steps from a fresh state, to float32 rounding: the same fused kernel, but it runs its vectorised loop
    over a stacked row where it runs its scalar tail over a small tensor alone (they round differently), and
    each agent's norm is combined from its networks' norms, not summed over one flat buffer. The padding
    stays zero, and the optimisers end up holding the state torch's step would have made."""
    torch.manual_seed(0)
    ours = [AgentModel(3, 5, 3, hidden=16), AgentModel(4, 2, 4, hidden=16)]
    ref = copy.deepcopy(ours)
    params = [[list(m.actor.parameters()) + list(m.critic.parameters()) for m in models] for models in (ours, ref)]
    opts = [[torch.optim.Adam(ps, lr=1e-2, eps=1e-5, fused=True) for ps in agent_params] for agent_params in params]
    for _ in range(3):
        grads = [[torch.randn_like(p) for p in ps] for ps in params[0]]
        stack = MLPStack([mlp_layers(m.actor.net) for m in ours] + [mlp_layers(m.critic.net) for m in ours], 4, 5)
        adam = StackedAdam(stack, opts[0], params[0])
        for j in range(4):                                 # rows: the actors, then the critics
            for view, g in zip(adam.net_grads[j], grads[j % 2][6 * (j // 2):]):
                view.copy_(g)
        adam.clip_and_step(max_grad_norm)
        adam.store()
        again = MLPStack([mlp_layers(m.actor.net) for m in ours] + [mlp_layers(m.critic.net) for m in ours], 4, 5)
        assert torch.equal(adam.stack.flat, again.flat)    # the padded entries are still zero
        for ps, gs, opt in zip(params[1], grads, opts[1]):
            for p, g in zip(ps, gs):
                p.grad = g.clone()
            torch.nn.utils.clip_grad_norm_(ps, max_grad_norm)
            opt.step()
    for opt_ours, opt_ref in zip(*opts):
        s_ours, s_ref = opt_ours.state_dict(), opt_ref.state_dict()
        assert s_ours["state"].keys() == s_ref["state"].keys()
        for k, st in s_ref["state"].items():
            assert s_ours["state"][k]["step"].dtype == st["step"].dtype and float(s_ours["state"][k]["step"]) == 3.0
            for key in ("exp_avg", "exp_avg_sq"):
                torch.testing.assert_close(s_ours["state"][k][key], st[key], rtol=1e-5, atol=0)   # (a few float32 ulps)
    for p, q in zip(*([p for ps in agent_params for p in ps] for agent_params in params)):
        torch.testing.assert_close(p, q, rtol=1e-6, atol=1e-8)      # (atol: lr 1e-2 times 1e-6)


# Reference for the learning-equivalence test: mean training return over the first 12 updates on the
# coordination game (small_config, 16 episodes of 8 steps), measured with the learner as it was before
# issue 14 (agent-after-agent updates, per-tensor Adam), seeds 0-15. A change that keeps the float order
# repeats it exactly; one that does not must stay within seed noise of it.
REFERENCE_MEAN_RETURN_12_UPDATES = 4.448
REFERENCE_SEED_STD = 0.340


@pytest.mark.slow
def test_learning_curve_equals_the_reference_learners_within_seed_noise():
    """Equal returns at equal steps (issue 14): seeds 0-5 average within 3 standard errors of the reference."""
    def mean_return(seed):
        env = CoordinationGame(num_envs=16, length=8)
        ppo = DualAgentPPO(env.obs_dims, env.n_actions, small_config(total_steps=16 * 8 * 12), seed=seed)
        return np.mean([ppo.train_iteration(env)["charts/episodic_return"] for _ in range(12)])

    seeds = range(6)
    got = np.mean([mean_return(s) for s in seeds])
    tolerance = 3 * REFERENCE_SEED_STD / math.sqrt(len(seeds))
    assert abs(got - REFERENCE_MEAN_RETURN_12_UPDATES) < tolerance, (got, REFERENCE_MEAN_RETURN_12_UPDATES, tolerance)
