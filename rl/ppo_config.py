"""The hyper-parameters of dual-agent PPO (:class:`PPOConfig`), without torch.

A training run records its :class:`PPOConfig` in ``RUN/run.json``; reading a run back (reports,
evaluation tables, ``workbench report``) and building the ``workbench train`` options need the
configuration but not the networks, so it lives here, apart from :mod:`rl.ppo` (which imports
torch and re-exports :class:`PPOConfig`).
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import textwrap
from dataclasses import dataclass
from typing import Any, Mapping

from submodels.errors import ConfigError

#: Hidden-layer activations the networks of :mod:`rl.ppo` implement.
ACTIVATIONS = ("tanh", "relu")


@dataclass(frozen=True)
class PPOConfig:
    """Hyper-parameters of dual-agent PPO; each field's docstring is its ``--help`` text."""

    total_steps: int = 300_000
    """Total environment steps to train for, summed over the parallel episodes [decisions]."""
    num_envs: int = 32
    """Episodes simulated in parallel by the batched environment."""
    num_steps: int = 300
    """Rollout length per parallel episode and update [decisions] (300 = one 30 s episode at 10 Hz)."""
    learning_rate: float = 2e-3
    """Adam learning rate of every actor and critic (start value when annealed)."""
    anneal_lr: bool = True
    """Anneal the learning rate linearly to 0 over the updates."""
    gamma: float = 0.99
    """Discount factor gamma of eq. (6) [per decision]."""
    gae_lambda: float = 0.95
    """GAE lambda; 1 is the paper's eq. (6). Default 0.95: lower final return variance here (docs/rl.md)."""
    num_minibatches: int = 8
    """Minibatches per epoch."""
    update_epochs: int = 10
    """Epochs over each rollout."""
    norm_adv: bool = True
    """Normalise advantages per minibatch (zero mean, unit std)."""
    clip_coef: float = 0.2
    """Clip factor epsilon of eq. (10)."""
    clip_vloss: bool = False
    """Clip the value update like the policy (CleanRL option); off is the paper's eq. (8)."""
    ent_coef: float = 0.001
    """Entropy bonus weight alpha (eq. 9, applied as a bonus: loss - alpha K)."""
    vf_coef: float = 0.5
    """Weight of the critic loss eq. (8) in each agent's total loss."""
    max_grad_norm: float = 0.5
    """Global gradient-norm clip per agent (actor and critic together)."""
    target_kl: float | None = None
    """Stop an update's epochs early when the approximate KL exceeds this; None: never."""
    hidden_units: int = 64
    """Hidden units in each of the two hidden layers of every actor and critic."""
    activation: str = "tanh"
    """Hidden-layer activation: 'tanh' or 'relu'."""
    centralised_critic: bool = False
    """Critics see both agents' observations (MAPPO); False: independent learners (paper)."""
    normalize_obs: bool = True
    """Running mean/std normalisation of each agent's observations."""
    value_norm: bool = True
    """Critics regress normalised returns (PopArt: output-preserving running mean/std of the targets)."""
    value_norm_beta: float = 0.9
    """Per-update decay of the return statistics' exponential average (0: this rollout's alone)."""
    torch_threads: int = 1
    """torch intra-op threads (1 or 2 on this project's machines)."""

    def __post_init__(self) -> None:
        def need(cond: bool, name: str, what: str) -> None:
            if not cond:
                raise ConfigError(f"{what}, got {getattr(self, name)!r}", column=f"ppo.{name}")

        for name in ("total_steps", "num_envs", "num_steps", "num_minibatches", "update_epochs",
                     "hidden_units", "torch_threads"):
            v = getattr(self, name)
            need(isinstance(v, int) and not isinstance(v, bool) and v >= 1, name, "must be an integer >= 1")
        need(0 < self.learning_rate < 1, "learning_rate", "must be in (0, 1)")
        need(0 <= self.gamma <= 1, "gamma", "must be in [0, 1]")
        need(0 <= self.gae_lambda <= 1, "gae_lambda", "must be in [0, 1]")
        need(0 < self.clip_coef < 1, "clip_coef", "must be in (0, 1)")
        need(self.ent_coef >= 0, "ent_coef", "must be >= 0")
        need(self.vf_coef > 0, "vf_coef", "must be > 0")
        need(self.max_grad_norm > 0, "max_grad_norm", "must be > 0")
        need(self.activation in ACTIVATIONS, "activation", f"must be one of {sorted(ACTIVATIONS)}")
        need(self.batch_size % self.num_minibatches == 0, "num_minibatches",
             f"must divide num_envs * num_steps = {self.batch_size}")
        need(self.target_kl is None or self.target_kl > 0, "target_kl", "must be > 0 or None")
        need(0 <= self.value_norm_beta < 1, "value_norm_beta", "must be in [0, 1)")

    @property
    def batch_size(self) -> int:
        """Transitions per update and agent: ``num_envs * num_steps``."""
        return self.num_envs * self.num_steps

    @property
    def minibatch_size(self) -> int:
        return self.batch_size // self.num_minibatches

    @property
    def num_updates(self) -> int:
        """Updates needed to reach ``total_steps`` (rounded up)."""
        return max(1, -(-self.total_steps // self.batch_size))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, where: str | None = None) -> "PPOConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        for key in data:
            if key not in known:
                raise ConfigError(f"unknown PPO hyper-parameter (expected one of {sorted(known)})",
                                  path=where, column=f"ppo.{key}")
        try:
            return cls(**dict(data))
        except ConfigError as exc:
            raise ConfigError(exc.reason, path=where, column=exc.column) from None

    @classmethod
    def field_help(cls) -> dict[str, str]:
        """Each field's docstring (the string literal after it), for ``--help``."""
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
        body = tree.body[0].body
        out: dict[str, str] = {}
        for node, nxt in zip(body, body[1:]):
            if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                    and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)):
                out[node.target.id] = " ".join(str(nxt.value.value).split())
        return out


__all__ = ["PPOConfig", "ACTIVATIONS"]
