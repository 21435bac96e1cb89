"""The policy network: each agent's actor and critic, their normalisers, and the rollouts' joint evaluation of them.

An actor or a critic is a three-layer MLP ``in -> hidden -> hidden -> out`` (:func:`mlp3`): dense layers
``y = act(x W^T + b)``, the hidden activation ``tanh`` or ``relu`` (:data:`rl.ppo_config.ACTIVATIONS`), none on the
output (the actor's logits, softmax over its discrete actions; the critic's scalar value). Its parameters live in
the ``nn.Linear`` layers of an ``nn.Sequential`` (what is saved, checkpointed and exported) and are read as
:data:`MLPLayers`. It is evaluated two ways:

* in torch (:func:`mlp_forward_t`): the modules' ``forward`` (autograd, float64 checks, the ONNX graph), the
  update's forward pass (its hand-written backward, :mod:`rl.fast_update`) and the rollouts without the compiled
  kernels. Products in torch (MKL); in float32 without a gradient the activation is the compiled kernel's
  (:mod:`rl.mlp_kernels`), otherwise torch's operations on the same function (:func:`activation`);
* compiled (:func:`rl.mlp_kernels.dense_layer`, products included): the rollouts (:class:`RolloutPolicies`), the
  greedy evaluation (:meth:`rl.ppo.DualAgentPPO.act`) and the deployment actor
  (:class:`rl.numpy_policy.NumpyActor`). The three run the same float32 operations in the same order, so an
  actor's logits in deployment are those it was trained with, bit for bit (``tests/test_export.py``).

``tanh`` is one function wherever float32 runs, :func:`rl.mlp_kernels.tanh_f32` (a rational approximation within
3e-7 of the true ``tanh``); in float64 (the reference of the autograd checks) it is the exact ``tanh``.
The torch and the compiled products round differently (float32, 1e-7): the tests hold the two paths equal to that.

Observations are normalised by a running mean and variance (:class:`RunningMeanStd`, frozen into the exported
actors); each critic regresses normalised returns, PopArt (van Hasselt et al. 2016, :class:`PopArtNormalizer`).
"""

from __future__ import annotations

import math
from typing import Mapping

import numpy as np
import torch
from torch import nn

from rl import mlp_kernels
from rl.losses import sample_categorical
from rl.ppo_config import ACTIVATIONS, PPOConfig

#: The ``(weight, bias)`` of each linear layer of an :func:`mlp3`, in order (weights ``(out, in)``)
MLPLayers = tuple[tuple[torch.Tensor, torch.Tensor], ...]


def activation(z: torch.Tensor, name: str) -> torch.Tensor:
    """The hidden activation ``name`` of ``z`` in torch's operations (differentiable, traceable).

    ``tanh`` of float32: :func:`rl.mlp_kernels.tanh_odd` of ``z`` clamped, the compiled kernel's function (rounded
    without its fused multiply-adds); of float64: torch's exact ``tanh``. ``relu``: ``max(z, 0)``.
    """
    if name == "relu":
        return torch.relu(z)
    if z.dtype == torch.float32:
        return mlp_kernels.tanh_odd(z.clamp(-mlp_kernels.TANH_CLAMP, mlp_kernels.TANH_CLAMP))
    return torch.tanh(z)


class Activation(nn.Module):
    """:func:`activation` ``name`` as a layer of an ``nn.Sequential``."""

    def __init__(self, name: str):
        super().__init__()
        if name not in ACTIVATIONS:
            raise ValueError(f"unknown activation {name!r} (expected one of {ACTIVATIONS})")
        self.name = name

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return activation(z, self.name)

    def extra_repr(self) -> str:
        return self.name


def layer_init(layer: nn.Linear, std: float = math.sqrt(2), bias_const: float = 0.0) -> nn.Linear:
    """Orthogonal weights with gain ``std`` and constant bias (CleanRL)."""
    nn.init.orthogonal_(layer.weight, std)
    nn.init.constant_(layer.bias, bias_const)
    return layer


def mlp3(in_dim: int, hidden: int, out_dim: int, activation: str = "tanh", out_std: float = 1.0) -> nn.Sequential:
    """Three-layer MLP ``in -> hidden -> hidden -> out`` with orthogonal initialisation."""
    return nn.Sequential(layer_init(nn.Linear(in_dim, hidden)), Activation(activation),
                         layer_init(nn.Linear(hidden, hidden)), Activation(activation),
                         layer_init(nn.Linear(hidden, out_dim), std=out_std))


def mlp_layers(net: nn.Sequential, detach: bool = True) -> MLPLayers:
    """``(weight, bias)`` of each linear layer of an :func:`mlp3` (detached views of its parameters, or with
    ``detach`` false the parameters themselves)."""
    return tuple((m.weight.detach(), m.bias.detach()) if detach else (m.weight, m.bias)
                 for m in net if isinstance(m, nn.Linear))


def dense_activation(x: torch.Tensor, weight_t: torch.Tensor, bias: torch.Tensor, name: str) -> torch.Tensor:
    """``activation(x weight_t + bias)`` for a hidden layer (``weight_t``: its weight transposed, (in, out)).

    Torch's product, then, where :func:`rl.mlp_kernels.compiled` holds, the compiled activation in place, else
    :func:`activation`.
    """
    fast = mlp_kernels.kernels(name, x, weight_t, bias)
    z = torch.addmm(bias, x, weight_t)
    if fast is None:
        return activation(z, name)
    fast.activate_(z.numpy())
    return z


def mlp_forward_t(layers: MLPLayers, x: torch.Tensor, activation: str
                  ) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
    """An :func:`mlp3` on ``x`` (B, in) in torch: its output *transposed*, (out, B), and what
    :func:`rl.fast_update.mlp_backward_t` needs.

    The layouts are the fast ones of MKL here: the hidden layer's product with its weight transposed into a
    contiguous copy, the output layer's as ``W h^T`` (its transposed output is the layout the loss's gradient
    reads fastest, :func:`rl.losses.ppo_loss_gradients`).
    """
    (w1, b1), (w2, b2), (w3, b3) = layers
    h1 = dense_activation(x, w1.t(), b1, activation)
    h2 = dense_activation(h1, w2.t().contiguous(), b2, activation)
    return torch.addmm(b3[:, None], w3, h2.t()), (x, h1, h2)


def _module_forward(net: nn.Sequential, x: torch.Tensor, activation: str) -> torch.Tensor:
    """:func:`mlp_forward_t` of ``net``'s parameters (differentiable) on ``x`` (..., in): (..., out)."""
    out_t, _ = mlp_forward_t(mlp_layers(net, detach=False), x.reshape(-1, x.shape[-1]), activation)
    return out_t.t().reshape(*x.shape[:-1], out_t.shape[0])


def merge_moments(mean: np.ndarray, var: np.ndarray, count: np.ndarray, x: np.ndarray) -> None:
    """Merge the rows of ``x`` (b, dim) into running ``mean``, ``var`` and ``count`` (in place; parallel formula)."""
    # x.mean(0) and x.var(0) as numpy computes them (the same sums), without its call overhead
    b_count = x.shape[0]
    b_mean = x.sum(0) / b_count
    dev = x - b_mean
    b_var = (dev * dev).sum(0) / b_count
    delta = b_mean - mean
    tot = count + b_count
    m2 = var * count + b_var * b_count + delta ** 2 * count * b_count / tot
    mean += delta * b_count / tot
    var[...] = m2 / tot
    count[...] = tot


class RunningMeanStd(nn.Module):
    """Running mean and variance of observations (parallel-update formula); float64 buffers.

    ``normalize(x) = (x - mean) / sqrt(var + eps)``, the form the exported actors apply.
    """

    eps: float = 1e-8

    def __init__(self, dim: int):
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim, dtype=torch.float64))
        self.register_buffer("var", torch.ones(dim, dtype=torch.float64))
        self.register_buffer("count", torch.tensor(1e-4, dtype=torch.float64))

    def update(self, x: torch.Tensor | np.ndarray) -> None:
        """Merge a batch ``x`` of shape (..., dim) into the statistics (numpy, in place on the buffers)."""
        merge_moments(self.mean.numpy(), self.var.numpy(), self.count.numpy(),
                      np.asarray(x, dtype=np.float64).reshape(-1, self.mean.shape[0]))

    @property
    def std(self) -> torch.Tensor:
        return torch.sqrt(self.var + self.eps)

    def normalize(self, x: torch.Tensor | np.ndarray) -> torch.Tensor:
        """``(x - mean) / sqrt(var + eps)`` computed in float64, returned as float32."""
        x = np.asarray(x, dtype=np.float64)
        return torch.from_numpy(((x - self.mean.numpy()) / np.sqrt(self.var.numpy() + self.eps)).astype(np.float32))


class PopArtNormalizer(nn.Module):
    """Running mean/std of a critic's return targets with PopArt's output-preserving update.

    Statistics are a debiased exponential average over updates (decay ``beta``) of the mean
    and the mean square of the targets. :meth:`update` rescales the critic's output layer
    ``(W, b)`` so that ``sigma' (W' h + b') + mu' = sigma (W h + b) + mu`` for every ``h``.
    """

    def __init__(self, beta: float = 0.9):
        super().__init__()
        self.beta = float(beta)
        self.register_buffer("mean", torch.zeros((), dtype=torch.float64))
        self.register_buffer("mean_sq", torch.zeros((), dtype=torch.float64))
        self.register_buffer("debias", torch.zeros((), dtype=torch.float64))

    @property
    def std(self) -> torch.Tensor:
        return torch.sqrt(torch.clamp(self._var(), min=1e-12))

    def _var(self) -> torch.Tensor:
        if self.debias <= 0:
            return torch.ones((), dtype=torch.float64)
        m, sq = self.mean / self.debias, self.mean_sq / self.debias
        return sq - m ** 2

    @property
    def mu(self) -> torch.Tensor:
        return self.mean / self.debias if self.debias > 0 else torch.zeros((), dtype=torch.float64)

    @torch.no_grad()
    def update(self, targets: torch.Tensor | np.ndarray, head: nn.Linear) -> None:
        x = torch.as_tensor(targets, dtype=torch.float64).reshape(-1)
        old_mu, old_std = self.mu.clone(), self.std.clone()
        b = self.beta
        self.mean.copy_(b * self.mean + (1 - b) * x.mean())
        self.mean_sq.copy_(b * self.mean_sq + (1 - b) * (x ** 2).mean())
        self.debias.copy_(b * self.debias + (1 - b))
        new_mu, new_std = self.mu, self.std
        # W' = W sigma / sigma';  b' = (sigma b + mu - mu') / sigma'
        head.weight.mul_((old_std / new_std).to(head.weight.dtype))
        head.bias.copy_(((old_std * head.bias.double() + old_mu - new_mu) / new_std).to(head.bias.dtype))

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return ((x.double() - self.mu) / self.std).to(torch.float32)

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x.double() * self.std + self.mu).to(torch.float32)


class Actor(nn.Module):
    """Actor: normalised observation -> logits over the agent's discrete actions."""

    def __init__(self, obs_dim: int, n_actions: int, hidden: int = 64, activation: str = "tanh"):
        super().__init__()
        self.activation = activation
        self.net = mlp3(obs_dim, hidden, n_actions, activation, out_std=0.01)

    def forward(self, obs_n: torch.Tensor) -> torch.Tensor:
        return _module_forward(self.net, obs_n, self.activation)


class Critic(nn.Module):
    """Critic: normalised observation (own, or both agents' for MAPPO) -> scalar value."""

    def __init__(self, in_dim: int, hidden: int = 64, activation: str = "tanh"):
        super().__init__()
        self.activation = activation
        self.net = mlp3(in_dim, hidden, 1, activation, out_std=1.0)

    def forward(self, obs_n: torch.Tensor) -> torch.Tensor:
        return _module_forward(self.net, obs_n, self.activation).squeeze(-1)


class AgentModel(nn.Module):
    """One agent: observation normaliser, actor, critic and the critic's return normaliser.

    ``critic(x)`` is in normalised units; :meth:`value` is in reward units.
    """

    def __init__(self, obs_dim: int, n_actions: int, critic_dim: int, hidden: int = 64, activation: str = "tanh",
                 value_norm: bool = True, value_norm_beta: float = 0.9):
        super().__init__()
        self.obs_dim, self.n_actions, self.critic_dim = obs_dim, n_actions, critic_dim
        self.use_value_norm = value_norm
        self.obs_rms = RunningMeanStd(obs_dim)
        self.actor = Actor(obs_dim, n_actions, hidden, activation)
        self.critic = Critic(critic_dim, hidden, activation)
        self.value_norm = PopArtNormalizer(value_norm_beta)

    @property
    def critic_head(self) -> nn.Linear:
        return self.critic.net[-1]

    def value(self, critic_obs_n: torch.Tensor) -> torch.Tensor:
        """Critic value in reward units."""
        v = self.critic(critic_obs_n)
        return self.value_norm.denormalize(v) if self.use_value_norm else v

    def value_scale(self) -> tuple[float, float]:
        """``(mu, sigma)`` that take the critic's output to reward units (``(0, 1)`` without value normalisation)."""
        return (float(self.value_norm.mu), float(self.value_norm.std)) if self.use_value_norm else (0.0, 1.0)


class RolloutPolicies:
    """Every agent's observation normaliser, actor and critic as one network, for the rollouts.

    A rollout step evaluates all of them on a few dozen rows, where the per-call cost, not the arithmetic, is
    the price; so the agents' observations are normalised as one joint row (the same per-entry arithmetic as
    :class:`RunningMeanStd`, written back to the agents' statistics by :meth:`store`) and the ``k`` actors and
    critics run as one stack of networks through :func:`rl.mlp_kernels.dense_layer`: a first layer on the joint
    observation with each network's weights in its own block of columns (zero elsewhere: a product with a zero
    weight adds an exact zero, so each network's sum is the one it takes over its own inputs alone), then each
    network's hidden and output layers. Actors' logits are padded to a common width with ``-inf`` (a zero weight
    on a ``-inf`` bias). Without the compiled kernels (:func:`rl.mlp_kernels.enabled`), each network runs
    :func:`mlp_forward_t`. Built from the current parameters at the start of a rollout (they move only in updates).

    Parameters
    ----------
    models : mapping agent -> AgentModel
    config : PPOConfig
    """

    def __init__(self, models: Mapping[str, AgentModel], config: PPOConfig):
        self.agents = tuple(models)
        self.models = [models[a] for a in self.agents]
        self.activation, self.normalize_obs = config.activation, config.normalize_obs
        dims = [m.obs_dim for m in self.models]
        edges = np.cumsum([0] + dims)
        self.columns = [slice(int(lo), int(hi)) for lo, hi in zip(edges[:-1], edges[1:])]
        self.inputs = self.columns + [slice(0, int(edges[-1])) if config.centralised_critic else c
                                      for c in self.columns]
        self.nets = [mlp_layers(m.actor.net) for m in self.models] + [mlp_layers(m.critic.net) for m in self.models]
        k, hidden = len(self.nets), config.hidden_units
        self.width = max(m.n_actions for m in self.models)
        w1, b1 = np.zeros((1, int(edges[-1]), k * hidden), np.float32), np.zeros((1, k * hidden), np.float32)
        w2, b2 = np.zeros((k, hidden, hidden), np.float32), np.zeros((k, hidden), np.float32)
        w3, b3 = np.zeros((k, hidden, self.width), np.float32), np.zeros((k, self.width), np.float32)
        b3[:len(self.models)] = -np.inf
        for j, (((v1, c1), (v2, c2), (v3, c3)), rows) in enumerate(zip(self.nets, self.inputs)):
            block = slice(j * hidden, (j + 1) * hidden)
            w1[0, rows, block], b1[0, block] = v1.t().numpy(), c1.numpy()
            w2[j], b2[j] = v2.t().numpy(), c2.numpy()
            w3[j, :, :v3.shape[0]], b3[j, :v3.shape[0]] = v3.t().numpy(), c3.numpy()
        self.stack = (w1, b1), (w2, b2), (w3, b3)
        scale = np.array([m.value_scale() for m in self.models])
        self.value_mu, self.value_sigma = scale[:, :1], scale[:, 1:]
        self.mean = np.concatenate([m.obs_rms.mean.numpy() for m in self.models])
        self.var = np.concatenate([m.obs_rms.var.numpy() for m in self.models])
        self.count = np.concatenate([np.full(d, float(m.obs_rms.count)) for d, m in zip(dims, self.models)])

    def joint(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        """The agents' observations side by side, (n, sum of obs_dim)."""
        return np.concatenate([np.asarray(obs[a], dtype=np.float64) for a in self.agents], axis=1)

    def normalize(self, x: np.ndarray, update: bool) -> np.ndarray:
        """Joint raw observations -> normalised, float32; first merged into the statistics with ``update``."""
        if not self.normalize_obs:
            return x.astype(np.float32)
        if update:
            merge_moments(self.mean, self.var, self.count, x)
        return ((x - self.mean) / np.sqrt(self.var + RunningMeanStd.eps)).astype(np.float32)

    def __call__(self, x_n: np.ndarray) -> tuple[torch.Tensor, np.ndarray]:
        """Actors' logits (n_agents, n, width) and critics' values in reward units (n_agents, n) of ``x_n``
        (normalised joint observations, :meth:`normalize`)."""
        a, n = len(self.models), x_n.shape[0]
        if mlp_kernels.kernels(self.activation) is not None:
            (w1, b1), (w2, b2), (w3, b3) = self.stack
            h = mlp_kernels.dense_layer(x_n[:, None, :], w1, b1, self.activation).reshape(n, len(self.nets), -1)
            out = mlp_kernels.dense_layer(mlp_kernels.dense_layer(h, w2, b2, self.activation), w3, b3, "none")
            logits, values = torch.from_numpy(np.ascontiguousarray(out[:, :a].transpose(1, 0, 2))), out[:, a:, 0].T
        else:
            x = torch.from_numpy(x_n)
            outs = [mlp_forward_t(net, x[:, rows], self.activation)[0] for net, rows in zip(self.nets, self.inputs)]
            logits = torch.full((a, n, self.width), -torch.inf)
            for i, out_t in enumerate(outs[:a]):
                logits[i, :, :out_t.shape[0]] = out_t.t()
            values = torch.stack([out_t[0] for out_t in outs[a:]]).numpy()
        return logits, values.astype(np.float64) * self.value_sigma + self.value_mu

    def sample(self, logits: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        """:func:`sample_categorical` of the actors' ``logits`` (:meth:`__call__`): actions and their log
        probabilities, (n_agents, n) each (one compiled call with :func:`rl.mlp_kernels.enabled`, on the same
        uniforms from torch's RNG)."""
        if not mlp_kernels.compiled(logits):
            action, logp = sample_categorical(logits)
            return action.numpy(), logp.numpy()
        u = torch.rand(logits.shape).numpy()
        actions, logprobs = np.empty(logits.shape[:2], dtype=np.int64), np.empty(logits.shape[:2], dtype=np.float32)
        mlp_kernels.sample_actions(logits.numpy(), u, actions, logprobs)
        return actions, logprobs

    def store(self) -> None:
        """Write the observation statistics back to each agent's :class:`RunningMeanStd`."""
        for m, cols in zip(self.models, self.columns):
            m.obs_rms.mean.copy_(torch.from_numpy(self.mean[cols]))
            m.obs_rms.var.copy_(torch.from_numpy(self.var[cols]))
            m.obs_rms.count.fill_(float(self.count[cols.start]))


__all__ = ["MLPLayers", "activation", "Activation", "layer_init", "mlp3", "mlp_layers", "dense_activation",
           "mlp_forward_t", "merge_moments", "RunningMeanStd", "PopArtNormalizer", "Actor", "Critic", "AgentModel",
           "RolloutPolicies"]
