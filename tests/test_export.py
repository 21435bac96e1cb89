"""Tests of rl.export: the torch-free actors file and ONNX reproduce the torch actors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rl import mlp_kernels
from rl.export import actors_file, export_onnx, numpy_actor
from rl.networks import RolloutPolicies
from rl.numpy_policy import ActorsFile
from rl.ppo import DualAgentPPO, PPOConfig
from submodels.settings import load_setting

OBS = {"human": 5, "machine": 6}
ACTS = {"human": 5, "machine": 2}
SCALE = {"human": np.array([15.0, 5.0, 1.0, 2.0, 10.0]), "machine": np.array([15.0, 15.0, 5.0, 100.0, 1.0, 10.0])}


def trained_like(activation: str = "tanh", normalize_obs: bool = True, seed: int = 0) -> DualAgentPPO:
    """A pair with non-trivial weights and observation statistics (as after training)."""
    ppo = DualAgentPPO(OBS, ACTS, PPOConfig(activation=activation, normalize_obs=normalize_obs), seed=seed)
    gen = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    for a, m in ppo.models.items():
        with torch.no_grad():   # orthogonal init, perturbed; a head giving logits of a few units
            for p in m.actor.parameters():
                p.add_(0.05 * torch.randn(p.shape, generator=gen))
            m.actor.net[-1].weight.copy_(0.3 * torch.randn(m.actor.net[-1].weight.shape, generator=gen))
        m.obs_rms.update(torch.as_tensor(rng.normal(3.0, 1.0, (200, OBS[a])) * SCALE[a]))
    return ppo


def raw_obs(agent: str, n: int, seed: int = 1) -> np.ndarray:
    return np.random.default_rng(seed).normal(0.0, 1.0, (n, OBS[agent])) * SCALE[agent] * 2


@pytest.mark.parametrize("activation,normalize_obs", [("tanh", True), ("relu", True), ("tanh", False)])
def test_numpy_forward_equals_torch(activation, normalize_obs):
    ppo = trained_like(activation, normalize_obs)
    for agent in OBS:
        x = raw_obs(agent, 64)
        actor = numpy_actor(ppo, agent)
        with torch.no_grad():
            xn = ppo.normalize(agent, x)
            logits32 = ppo.models[agent].actor(xn).numpy()
            logits64 = ppo.models[agent].actor.double()(
                (torch.as_tensor(x) - (ppo.models[agent].obs_rms.mean if normalize_obs else 0.0))
                / (ppo.models[agent].obs_rms.std if normalize_obs else 1.0)).numpy()
            ppo.models[agent].actor.float()
        assert np.abs(logits32).max() > 1.0                      # a real test, not near-zero logits
        # the deployed net is float32 (the training network's arithmetic, bit for bit: the test below); against
        # torch's forward pass in float64 (the exact tanh) it rounds at ~1e-7 relative per operation, ~1e-6 on
        # logits of a few units after normalisation and 64-term sums, plus the float32 tanh's 3e-7
        np.testing.assert_allclose(actor.logits(x), logits64, rtol=0, atol=1e-5)
        np.testing.assert_allclose(actor.probs(x), torch.softmax(torch.as_tensor(logits64), -1).numpy(),
                                   rtol=0, atol=1e-6)
        # torch's own float32 inference rounds its products differently; the deployed net agrees to that precision
        np.testing.assert_allclose(actor.logits(x), logits32, rtol=0, atol=1e-5)
        top2 = np.sort(logits32, axis=1)[:, -2:]
        clear = top2[:, 1] - top2[:, 0] > 1e-4
        np.testing.assert_array_equal(actor.act(x)[clear], np.argmax(logits32, axis=1)[clear])


@pytest.mark.skipif(not mlp_kernels.enabled(), reason="the learner runs torch's operations (DAMMRL_SIM_KERNEL=numpy "
                                                      "or no numba): its float32 products are not the kernel's")
@pytest.mark.parametrize("activation,normalize_obs", [("tanh", True), ("relu", True), ("tanh", False)])
def test_deployment_actor_is_the_training_actor_bit_for_bit(tmp_path, activation, normalize_obs):
    """The exported actor, read back from its file, gives the logits the training rollouts computed for the same raw
    observations (:class:`rl.networks.RolloutPolicies`, every agent's networks in one joint stack) to the last bit,
    row by row as well as in a batch; greedy evaluation (:meth:`DualAgentPPO.act`) picks the deployed actions."""
    ppo = trained_like(activation, normalize_obs)
    path = actors_file(ppo, load_setting(4), {}).save(tmp_path / "actors.json")
    deployed = ActorsFile.load(path).actors
    obs = {agent: raw_obs(agent, 300, seed=7) for agent in OBS}
    policies = RolloutPolicies(ppo.models, ppo.config)
    logits, _ = policies(policies.normalize(policies.joint(obs), update=False))
    greedy = ppo.act(obs, greedy=True)
    for i, agent in enumerate(ppo.agents):
        training = logits[i, :, :ACTS[agent]].numpy()
        got = deployed[agent].logits(obs[agent])
        assert training.dtype == np.float32 and np.abs(training).max() > 1.0
        np.testing.assert_array_equal(got, training)
        for row in (0, 131, 299):
            np.testing.assert_array_equal(deployed[agent].logits(obs[agent][row]), training[row])
        np.testing.assert_array_equal(deployed[agent].act(obs[agent]), greedy[agent])


def test_actors_file_round_trip(tmp_path):
    ppo = trained_like()
    path = actors_file(ppo, load_setting(4), {"episode_s": 30.0}).save(tmp_path / "actors.json")
    loaded = ActorsFile.load(path)
    assert loaded.setting["number"] == 4 and loaded.env_config == {"episode_s": 30.0}
    for agent in OBS:
        x = raw_obs(agent, 16)
        np.testing.assert_array_equal(loaded.actors[agent].logits(x), numpy_actor(ppo, agent).logits(x))
        assert loaded.actors[agent].n_actions == ACTS[agent] and loaded.actors[agent].obs_dim == OBS[agent]


@pytest.mark.slow
def test_onnx_export_runs_in_onnxruntime(tmp_path):
    ort = pytest.importorskip("onnxruntime")
    ppo = trained_like()
    paths = export_onnx(ppo, tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["actor_human.onnx", "actor_machine.onnx"]  # one file each
    for agent, path in paths.items():
        sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        assert [i.name for i in sess.get_inputs()] == ["obs"]
        for n in (1, 37):
            x = raw_obs(agent, n).astype(np.float32)
            (logits,) = sess.run(["logits"], {"obs": x})
            with torch.no_grad():
                want = ppo.models[agent].actor(ppo.normalize(agent, x)).numpy()
            assert logits.shape == (n, ACTS[agent])
            np.testing.assert_allclose(logits, want, rtol=0, atol=1e-5)
            np.testing.assert_array_equal(np.argmax(logits, 1), np.argmax(want, 1))
