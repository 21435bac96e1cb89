"""The learner's compiled float32 kernels (rl.mlp_kernels) against exact values and torch's own operations."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rl import kernel as sim_kernel
from rl import mlp_kernels
from rl.fast_update import activation_backward, mlp_backward_t
from rl.losses import (AgentBatch, categorical_entropy, clipped_surrogate_loss, critic_loss, ppo_loss,
                       ppo_loss_gradients, sample_categorical)
from rl.networks import AgentModel, RolloutPolicies, dense_activation, mlp_forward_t, mlp_layers
from rl.ppo import DualAgentPPO, PPOConfig

pytestmark = pytest.mark.skipif(mlp_kernels.numba is None, reason="numba is not installed")


@pytest.fixture
def torch_ops(monkeypatch):
    """Within the test: the learner's torch reference operations (the simulator's switch set to numpy)."""
    def use(on: bool) -> None:
        if on:
            monkeypatch.setenv(sim_kernel.KERNEL_ENV, "numpy")
        else:
            monkeypatch.delenv(sim_kernel.KERNEL_ENV, raising=False)
    return use


def test_the_switch_selects_torchs_operations(torch_ops):
    torch_ops(False)
    assert mlp_kernels.enabled() and mlp_kernels.kernels("tanh", torch.zeros(2)) is mlp_kernels.KERNELS["tanh"]
    assert mlp_kernels.kernels("relu", torch.zeros(2, dtype=torch.float64)) is None       # float64: torch
    torch_ops(True)
    assert not mlp_kernels.enabled() and mlp_kernels.kernels("tanh", torch.zeros(2)) is None


def test_tanh_within_3e7_of_the_true_value_odd_and_constant_beyond_its_clamp():
    x = np.concatenate([np.linspace(0.0, 12.0, 100_001), [1e-30, 1e-6, mlp_kernels.TANH_CLAMP, 40.0]]).astype(np.float32)
    got = np.stack([x, -x])
    mlp_kernels.KERNELS["tanh"].activate_(got)
    err = np.abs(got.astype(np.float64) - np.tanh(np.stack([x, -x]).astype(np.float64)))
    assert err.max() < 3e-7
    np.testing.assert_array_equal(got[0], -got[1])                       # odd, exactly
    assert got[0, 0] == 0.0 and got[0, -4] == pytest.approx(1e-30, rel=1e-6) and got[0, -1] == got[0, -2]


def test_relu_and_both_derivatives_exactly():
    rng = np.random.default_rng(0)
    z = rng.normal(size=(37, 24)).astype(np.float32)
    got = z.copy()
    mlp_kernels.KERNELS["relu"].activate_(got)
    np.testing.assert_array_equal(got, np.maximum(z, 0.0))
    g = rng.normal(size=z.shape).astype(np.float32)
    for activation, y, want in (("relu", got, np.where(got > 0, g, 0.0)),
                                ("tanh", np.tanh(z), g * (np.float32(1.0) - np.tanh(z) ** 2))):
        out, sums = g.copy(), np.empty(z.shape[1], dtype=np.float32)
        mlp_kernels.KERNELS[activation].activation_backward_(out, y, sums)
        np.testing.assert_allclose(out, want, rtol=0, atol=1e-6)
        np.testing.assert_allclose(sums, want.sum(0), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("activation", ["tanh", "relu"])
def test_a_rows_result_does_not_depend_on_its_batch(activation):
    """Each row rounds alike whatever the batch around it (no position-dependent vector remainder)."""
    rng = np.random.default_rng(1)
    z = (3.0 * rng.normal(size=(9, 70))).astype(np.float32)          # 70: a width with a vector remainder
    whole = z.copy()
    mlp_kernels.KERNELS[activation].activate_(whole)
    for i in range(z.shape[0]):
        row = z[i:i + 1].copy()
        mlp_kernels.KERNELS[activation].activate_(row)
        np.testing.assert_array_equal(row[0], whole[i])


@pytest.mark.parametrize("activation", ["tanh", "relu"])
def test_hidden_layer_forward_and_backward_equal_torchs_operations(activation, torch_ops):
    torch.manual_seed(2)
    net = torch.nn.Sequential(torch.nn.Linear(6, 64), torch.nn.Tanh(), torch.nn.Linear(64, 64), torch.nn.Tanh(),
                              torch.nn.Linear(64, 5))
    layers, x, grad_out = mlp_layers(net), torch.randn(300, 6), 0.1 * torch.randn(5, 300)
    results = []
    for torch_path in (False, True):
        torch_ops(torch_path)
        out, saved = mlp_forward_t(layers, x, activation)
        results.append((out, *saved[1:], *mlp_backward_t(layers, saved, grad_out, activation)))
    for fast, ref in zip(*results):
        torch.testing.assert_close(fast, ref, rtol=1e-5, atol=1e-5)
    torch_ops(False)
    h = dense_activation(x, layers[0][0].t(), layers[0][1], activation)
    sums = torch.empty(64)
    g = activation_backward(torch.ones(300, 64), h, activation, sums)
    torch.testing.assert_close(sums, g.sum(0))


@pytest.mark.parametrize("norm_adv, clip_vloss", [(True, False), (False, True)])
def test_loss_gradient_kernel_equals_float64_autograd(norm_adv, clip_vloss):
    """The compiled :func:`ppo_loss_gradients` (float32) against autograd of the loss functions in float64."""
    torch.manual_seed(3)
    cfg = PPOConfig(norm_adv=norm_adv, clip_vloss=clip_vloss, ent_coef=0.05, vf_coef=0.7)
    n = 500
    logits, values = torch.randn(n, 5, dtype=torch.float64), torch.randn(n, dtype=torch.float64)
    actions = torch.randint(0, 5, (n,))
    old_logp = torch.log_softmax(logits, -1).gather(-1, actions[:, None])[:, 0] + 0.4 * torch.randn(n, dtype=torch.float64)
    old_values, adv, returns = values + 0.5 * torch.randn(n, dtype=torch.float64), 2.0 * torch.randn(n) + 0.3, torch.randn(n)
    z, v = logits.clone().requires_grad_(), values.clone().requires_grad_()
    a = (adv - adv.mean()) / (adv.std() + 1e-8) if norm_adv else adv
    new_logp = torch.log_softmax(z, -1).gather(-1, actions[:, None])[:, 0]
    loss = ppo_loss(clipped_surrogate_loss(new_logp, old_logp, a, cfg.clip_coef),
                    critic_loss(v, returns, old_values if clip_vloss else None, cfg.clip_coef if clip_vloss else None),
                    categorical_entropy(z), cfg.ent_coef, cfg.vf_coef)
    want_z, want_v = torch.autograd.grad(loss, (z, v))
    f32 = AgentBatch(torch.zeros(n, 1), None, actions, old_logp.float(), adv.float(), returns.float(),
                      old_values.float())
    g_z, g_v, clipfrac, stats = ppo_loss_gradients(logits.float().t().contiguous(), values.float(), f32, cfg)
    assert stats is None and 0.1 < float(clipfrac) < 0.9
    torch.testing.assert_close(g_z.t().double(), want_z, rtol=1e-4, atol=1e-7)
    torch.testing.assert_close(g_v.double(), want_v, rtol=1e-4, atol=1e-7)
    ratio = (new_logp.detach() - old_logp).exp()
    assert float(clipfrac) == pytest.approx(float(((ratio - 1).abs() > cfg.clip_coef).double().mean()), abs=1e-6)


@pytest.mark.parametrize("centralised, activation", [(False, "tanh"), (True, "relu")])
def test_rollout_policies_and_sampling_equal_torchs_operations(centralised, activation, torch_ops):
    """The rollouts' compiled joint network and Gumbel-max sampling against torch's, on the same uniforms."""
    cfg = PPOConfig(num_envs=8, num_steps=8, num_minibatches=2, hidden_units=32, activation=activation,
                    centralised_critic=centralised)
    ppo = DualAgentPPO({"human": 5, "machine": 6}, {"human": 5, "machine": 2}, cfg, seed=4)
    rng = np.random.default_rng(5)
    obs = {"human": rng.normal(size=(40, 5)), "machine": rng.normal(size=(40, 6))}
    results = []
    for torch_path in (False, True):
        torch_ops(torch_path)
        policies = RolloutPolicies(ppo.models, cfg)
        logits, values = policies(policies.normalize(policies.joint(obs), update=False))
        torch.manual_seed(6)
        results.append((logits, values, *policies.sample(logits)))
    (fast_logits, fast_values, fast_actions, fast_logp), (logits, values, actions, logp) = results
    np.testing.assert_allclose(fast_logits[:, :, :2].numpy(), logits[:, :, :2].numpy(), rtol=0, atol=1e-5)
    assert torch.isneginf(fast_logits[1, :, 2:]).all()                     # the machine's padding: never sampled
    np.testing.assert_allclose(fast_values, values, rtol=0, atol=1e-4)
    np.testing.assert_array_equal(fast_actions, actions)
    np.testing.assert_allclose(fast_logp, logp, rtol=0, atol=1e-5)
    torch.manual_seed(6)
    want_actions, _ = sample_categorical(logits)                  # the reference sampler itself
    np.testing.assert_array_equal(actions, want_actions.numpy())
    assert actions[1].max() <= 1 and len(np.unique(actions[0])) > 2


def test_float64_networks_take_torchs_path():
    """The learner's float64 use (the autograd check of tests/test_ppo.py) never reaches the float32 kernels."""
    model = AgentModel(3, 4, 3, hidden=8).double()
    x = torch.randn(10, 3, dtype=torch.float64)
    out, _ = mlp_forward_t(mlp_layers(model.actor.net), x, "tanh")
    assert out.dtype == torch.float64
    torch.testing.assert_close(out.t(), model.actor.net(x), rtol=1e-12, atol=1e-12)


def test_without_numba_the_learner_trains_on_torchs_operations(monkeypatch):
    """No compiled kernels (numba missing): every path falls back to torch, and training runs."""
    monkeypatch.setattr(mlp_kernels, "KERNELS", {})
    for name in ("ppo_gradients", "sample_actions"):
        monkeypatch.setattr(mlp_kernels, name, None)     # would fail if called
    assert not mlp_kernels.compiled(torch.zeros(1)) and mlp_kernels.kernels("tanh", torch.zeros(1)) is None
    from test_ppo import CoordinationGame, small_config        # (tests dir on sys.path)
    env = CoordinationGame(num_envs=16)
    ppo = DualAgentPPO(env.obs_dims, env.n_actions, small_config(), seed=1)
    metrics = ppo.train_iteration(env)
    assert np.isfinite(metrics["losses/human/pg_loss"]) and metrics["charts/episodes"] > 0
