"""Torch-free actor for deployment: a numpy forward pass over an exported actors file.

File format ``dammrl.actors/1`` (JSON; plain numbers only, so loading runs no code)::

    {"schema": "dammrl.actors/1",
     "agents": {
        "human":   {"obs_dim": 5, "n_actions": 5,
                    "obs_mean": [...], "obs_std": [...],          # applied as (obs - mean) / std
                    "layers": [{"weight": [[...]], "bias": [...], "activation": "tanh"},
                               ...,
                               {"weight": [[...]], "bias": [...], "activation": "none"}]},
        "machine": {...}},
     "setting": {a settings-file entry, see submodels.settings},
     "env_config": {...}}

``weight`` has shape ``(out, in)`` (torch's ``nn.Linear`` convention); the last layer gives
the logits. Activations: ``tanh``, ``relu``, ``none``.

The actor runs the training network's float32 arithmetic (:mod:`rl.networks`): the observation normalised in
float64 and rounded to float32, then each layer through :func:`rl.mlp_kernels.dense_layer`, the kernel the
rollouts run, with the one float32 ``tanh`` (:func:`rl.mlp_kernels.tanh_f32`). Its logits are those the actor had
in training on the same observation, bit for bit.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from submodels.errors import InputError
from submodels.io import read_json, require_schema, write_json_atomic

SCHEMA = "dammrl.actors/1"
#: The activations a layer may name (those of :data:`rl.mlp_kernels.LAYER_ACTIVATIONS`)
ACTIVATIONS = ("tanh", "relu", "none")


@dataclass(frozen=True)
class NumpyActor:
    """One agent's actor: normalisation, then dense layers, then logits.

    Attributes
    ----------
    weights : tuple of ndarray, each (out, in)
    biases : tuple of ndarray, each (out,)
    activations : tuple of str
    obs_mean, obs_std : ndarray, (obs_dim,)
    """

    weights: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]
    activations: tuple[str, ...]
    obs_mean: np.ndarray
    obs_std: np.ndarray
    _layers: tuple[tuple[np.ndarray, np.ndarray, str], ...] = dataclasses.field(init=False, repr=False,
                                                                              compare=False)

    def __post_init__(self) -> None:
        # each layer as the kernel takes it: float32, one network, the weight transposed (1, in, out)
        layers = tuple((np.ascontiguousarray(np.asarray(w, dtype=np.float32).T)[None],
                        np.asarray(b, dtype=np.float32)[None], act)
                       for w, b, act in zip(self.weights, self.biases, self.activations))
        object.__setattr__(self, "_layers", layers)

    @property
    def obs_dim(self) -> int:
        return self.weights[0].shape[1]

    @property
    def n_actions(self) -> int:
        return self.weights[-1].shape[0]

    def logits(self, obs: np.ndarray) -> np.ndarray:
        """Logits for ``obs`` of shape (obs_dim,) or (batch, obs_dim): float32 values (as float64 arrays)."""
        from rl.mlp_kernels import dense_layer

        obs = np.asarray(obs, dtype=np.float64)
        x = ((obs - self.obs_mean) / self.obs_std).astype(np.float32).reshape(-1, 1, self.obs_dim)
        for w_t, b, act in self._layers:
            x = dense_layer(x, w_t, b, act)
        return x.reshape(*obs.shape[:-1], self.n_actions).astype(np.float64)

    def probs(self, obs: np.ndarray) -> np.ndarray:
        """Softmax action probabilities."""
        z = self.logits(obs)
        z = z - z.max(axis=-1, keepdims=True)
        e = np.exp(z)
        return e / e.sum(axis=-1, keepdims=True)

    def act(self, obs: np.ndarray) -> np.ndarray | int:
        """Greedy (most probable) action."""
        a = np.argmax(self.logits(obs), axis=-1)
        return int(a) if np.ndim(a) == 0 else a

    def to_dict(self) -> dict[str, Any]:
        return {"obs_dim": self.obs_dim, "n_actions": self.n_actions,
                "obs_mean": self.obs_mean.tolist(), "obs_std": self.obs_std.tolist(),
                "layers": [{"weight": w.tolist(), "bias": b.tolist(), "activation": a}
                           for w, b, a in zip(self.weights, self.biases, self.activations)]}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, where: str, agent: str) -> "NumpyActor":
        field = f"agents.{agent}"

        def arr(value: Any, name: str, ndim: int) -> np.ndarray:
            try:
                a = np.asarray(value, dtype=np.float64)
            except (TypeError, ValueError):
                raise InputError("must be an array of numbers", path=where, column=f"{field}.{name}") from None
            if a.ndim != ndim or not np.all(np.isfinite(a)):
                raise InputError(f"must be a finite {ndim}-D array", path=where, column=f"{field}.{name}")
            return a

        layers = data.get("layers")
        if not isinstance(layers, list) or not layers:
            raise InputError("must be a non-empty list", path=where, column=f"{field}.layers")
        ws, bs, acts = [], [], []
        for i, layer in enumerate(layers):
            w = arr(layer.get("weight"), f"layers[{i}].weight", 2)
            b = arr(layer.get("bias"), f"layers[{i}].bias", 1)
            act = layer.get("activation", "none")
            if act not in ACTIVATIONS:
                raise InputError(f"unknown activation {act!r} (expected {sorted(ACTIVATIONS)})",
                                 path=where, column=f"{field}.layers[{i}].activation")
            if b.shape[0] != w.shape[0] or (ws and w.shape[1] != ws[-1].shape[0]):
                raise InputError("layer shapes do not chain", path=where, column=f"{field}.layers[{i}]")
            ws.append(w), bs.append(b), acts.append(act)
        mean = arr(data.get("obs_mean"), "obs_mean", 1)
        std = arr(data.get("obs_std"), "obs_std", 1)
        if mean.shape[0] != ws[0].shape[1] or std.shape[0] != ws[0].shape[1] or np.any(std <= 0):
            raise InputError("obs_mean/obs_std must match the input size, std > 0", path=where,
                             column=f"{field}.obs_std")
        return cls(tuple(ws), tuple(bs), tuple(acts), mean, std)


@dataclass(frozen=True)
class ActorsFile:
    """Both agents' actors plus the setting and environment configuration they were trained on."""

    actors: Mapping[str, NumpyActor]
    setting: Mapping[str, Any]
    env_config: Mapping[str, Any]

    def save(self, path: str | Path) -> Path:

        return write_json_atomic(path, {"schema": SCHEMA,
                                        "agents": {k: a.to_dict() for k, a in self.actors.items()},
                                        "setting": dict(self.setting), "env_config": dict(self.env_config)})

    @classmethod
    def load(cls, path: str | Path) -> "ActorsFile":
        """Load and validate an actors file (JSON only: no pickle, no code execution)."""

        where = str(path)
        data = read_json(path)
        require_schema(data, SCHEMA, "an actors file", where)
        agents = data.get("agents")
        if not isinstance(agents, Mapping) or not agents:
            raise InputError("'agents' must be a non-empty object", path=where, column="agents")
        actors = {name: NumpyActor.from_dict(spec, where=where, agent=name) for name, spec in agents.items()}
        for actor in actors.values():       # the kernels compiled (or read from numba's cache) now, not in a session
            actor.logits(np.zeros(actor.obs_dim))
        return cls(actors=actors, setting=data.get("setting", {}), env_config=data.get("env_config", {}))
