"""Export the trained actors for deployment: ``dammrl.actors/1`` (numpy) and ONNX.

Only the actors travel: deployment needs the policy, not the critics. Each exported actor
applies the observation normalisation frozen at the end of training, ``(obs - mean) / std``
with ``std = sqrt(var + 1e-8)``, then the three dense layers, and outputs logits; the
deployment runtime takes the most probable action (:meth:`rl.numpy_policy.NumpyActor.act`).

* :func:`actors_file` / :func:`export_actors`: the torch-free JSON file (weights ``(out, in)``
  like ``nn.Linear``), run by :class:`rl.numpy_policy.NumpyActor`.
* :func:`export_onnx`: one ``.onnx`` per agent, input ``obs`` (batch, obs_dim) float32,
  output ``logits`` (batch, n_actions), dynamic batch size.
"""

from __future__ import annotations

import logging
import warnings
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch
from torch import nn

from rl.networks import mlp_layers
from rl.numpy_policy import ActorsFile, NumpyActor
from rl.ppo import DualAgentPPO
from rl.runs import load_trainer
from submodels.errors import InputError
from submodels.io import atomic_path
from submodels.settings import Setting

def numpy_actor(ppo: DualAgentPPO, agent: str) -> NumpyActor:
    """One agent's actor (with its observation normalisation) as a :class:`NumpyActor`."""
    model = ppo.models[agent]
    layers = mlp_layers(model.actor.net)
    acts = (ppo.config.activation,) * (len(layers) - 1) + ("none",)
    weights = tuple(w.double().numpy().copy() for w, _ in layers)
    biases = tuple(b.double().numpy().copy() for _, b in layers)
    if ppo.config.normalize_obs:
        mean = model.obs_rms.mean.detach().numpy().copy()
        std = model.obs_rms.std.detach().numpy().copy()
    else:
        mean, std = np.zeros(model.obs_dim), np.ones(model.obs_dim)
    return NumpyActor(weights, biases, acts, mean, std)


def actors_file(ppo: DualAgentPPO, setting: Setting | Mapping[str, Any], env_config: Any) -> ActorsFile:
    """Both actors plus the setting and environment configuration, as an :class:`ActorsFile`."""
    set_dict = setting.to_dict() if isinstance(setting, Setting) else dict(setting)
    env_dict = env_config.to_dict() if hasattr(env_config, "to_dict") else dict(env_config or {})
    return ActorsFile(actors={a: numpy_actor(ppo, a) for a in ppo.agents}, setting=set_dict, env_config=env_dict)


def export_actors(ppo: DualAgentPPO, path: str | Path, *, setting: Setting | Mapping[str, Any],
                  env_config: Any) -> Path:
    """Write ``dammrl.actors/1`` to ``path`` atomically; returns the path."""
    return actors_file(ppo, setting, env_config).save(path)


class _NormalisedActor(nn.Module):
    """Observation normalisation followed by the actor, as one float32 graph for ONNX."""

    def __init__(self, ppo: DualAgentPPO, agent: str):
        super().__init__()
        model = ppo.models[agent]
        if ppo.config.normalize_obs:
            mean, std = model.obs_rms.mean.float(), model.obs_rms.std.float()
        else:
            mean, std = torch.zeros(model.obs_dim), torch.ones(model.obs_dim)
        self.register_buffer("mean", mean.clone())
        self.register_buffer("std", std.clone())
        self.actor = model.actor

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor((obs - self.mean) / self.std)


def export_onnx(ppo: DualAgentPPO, out_dir: str | Path, *, opset: int = 18) -> dict[str, Path]:
    """Write ``actor_<agent>.onnx`` for each agent into ``out_dir``; returns ``{agent: path}``.

    The graph takes raw observations ``obs`` (float32, (batch, obs_dim)) and returns
    ``logits`` (float32, (batch, n_actions)); the normalisation is inside.
    """

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {}
    batch = torch.export.Dim("batch", min=1)
    onnx_log = logging.getLogger("torch.onnx")
    level = onnx_log.level
    onnx_log.setLevel(logging.ERROR)          # "torchvision is not installed" notes from the op registry
    try:
        for agent in ppo.agents:
            module = _NormalisedActor(ppo, agent).eval()
            example = torch.zeros((2, ppo.models[agent].obs_dim), dtype=torch.float32)
            path = out_dir / f"actor_{agent}.onnx"
            # optimize=False: onnxscript's optimiser takes an addition of a constant within 1e-8 of zero for an
            # addition of zero and drops it, which would drop two coefficients of the float32 tanh
            with atomic_path(path) as tmp, warnings.catch_warnings():
                warnings.simplefilter("ignore", FutureWarning)
                torch.onnx.export(module, (example,), str(tmp), input_names=["obs"], output_names=["logits"],
                                  dynamic_shapes={"obs": {0: batch}}, opset_version=opset, dynamo=True,
                                  external_data=False, verbose=False, optimize=False)
            paths[agent] = path
    finally:
        onnx_log.setLevel(level)
    return paths


def export_run(run_dir: str | Path, out_dir: str | Path | None = None, *, onnx: bool = True) -> dict[str, Path]:
    """Export a finished run's actors (``actors.json`` and, with ``onnx``, the ONNX files).

    Parameters
    ----------
    run_dir : path
        A run directory written by :func:`rl.training.train`.
    out_dir : path, optional
        Where to write (default: ``run_dir``).
    """

    run, ppo = load_trainer(run_dir)
    out_dir = Path(out_dir) if out_dir is not None else Path(run_dir)
    paths = {"actors": export_actors(ppo, out_dir / "actors.json", setting=run.setting_obj(),
                                     env_config=run.env_config_obj())}
    if onnx:
        try:
            paths.update({f"onnx_{a}": p for a, p in export_onnx(ppo, out_dir).items()})
        except ImportError as exc:  # pragma: no cover - onnx is a test extra
            raise InputError(f"ONNX export needs the 'onnx' package ({exc})", path=out_dir) from None
    return paths


__all__ = ["numpy_actor", "actors_file", "export_actors", "export_onnx", "export_run"]
