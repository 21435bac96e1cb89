"""The learner's elementwise float32 work compiled with numba: activations, derivatives, loss gradient, rollout networks.

:mod:`rl.ppo` runs its networks' matrix products in torch (MKL); around them, at the sizes PPO uses
here, the time goes to elementwise passes and to torch's per-call cost:

* an update's hidden activations (1,200 x 64 per layer and network) and their derivatives:
  torch's ``tanh`` is not vectorised on this project's CPUs, and its ``sigmoid`` (the torch path's
  ``tanh(y) = 2 sigmoid(2 y) - 1``) takes about 2.5x the time of the compiled activation here;
* the loss's gradient with respect to the logits and values, two dozen torch calls per agent and
  minibatch: one pass of :func:`_ppo_gradients` here;
* a rollout step's four networks on a few dozen rows, about twenty torch calls, and the sampling:
  one call of :func:`_policy_forward` and one of :func:`_sample_actions` here.

``tanh`` is Eigen's float32 rational approximation (``ptanh_float``, degree 13/6 on ``[-7.9, 7.9]``,
clamped outside; within 3e-7 of the true ``tanh``, ``tests/test_mlp_kernels.py``), written with
multiplies, adds and one IEEE division only, so that the vectorised loop and its scalar remainder round
alike: a value's result never depends on its position in an array or on the batch it came in. The
loops run row by row over the hidden width, so no reduction is reordered.

Which path runs: :func:`enabled` (the simulator's switch, :data:`rl.kernel.KERNEL_ENV`: ``numpy``
selects torch's own operations in the learner too) and float32 arrays; otherwise :mod:`rl.ppo`
runs the same arithmetic in torch (the reference, and the path without numba). The two agree to float32
rounding, not bit for bit.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from rl import kernel as _kernel
from rl.ppo_config import ACTIVATIONS

try:
    import numba
    from numba import float32 as _f32
except ImportError:  # pragma: no cover - exercised by forcing the torch path
    numba = None
    _f32 = np.float32

#: Clamp of the rational ``tanh``: beyond it ``tanh`` is 1 in float32
TANH_CLAMP = 7.90531110763549805
#: numba options of every kernel: FMA contraction only (no reassociation, no approximate division, inf allowed)
_OPTIONS = {"fastmath": {"contract"}, "error_model": "numpy", "nogil": True}


def enabled() -> bool:
    """Whether the learner runs these kernels: numba imports and :data:`rl.kernel.KERNEL_ENV` does not ask for numpy."""
    return numba is not None and (os.environ.get(_kernel.KERNEL_ENV) or "auto").strip().lower() != "numpy"


def tanh_f32(x):
    """``tanh`` of a float32 scalar (Eigen's rational approximation; see the module docstring)."""
    lim = _f32(TANH_CLAMP)
    # (conditional expressions: numba's min/max do not vectorise)
    x = x if x < lim else lim  # noqa: FURB136
    x = x if x > -lim else -lim  # noqa: FURB136
    x2 = x * x
    p = x2 * _f32(-2.76076847742355e-16) + _f32(2.00018790482477e-13)
    p = p * x2 + _f32(-8.60467152213735e-11)
    p = p * x2 + _f32(5.12229709037114e-08)
    p = p * x2 + _f32(1.48572235717979e-05)
    p = p * x2 + _f32(6.37261928875436e-04)
    p = p * x2 + _f32(4.89352455891786e-03)
    q = x2 * _f32(1.19825839466702e-06) + _f32(1.18534705686654e-04)
    q = q * x2 + _f32(2.26843463243900e-03)
    q = q * x2 + _f32(4.89352518554385e-03)
    return (p * x) / q


def _relu(x):
    return x if x > _f32(0.0) else _f32(0.0)  # noqa: FURB136


def _tanh_derivative(y):
    """``tanh``'s derivative from its output ``y``: ``1 - y^2``."""
    return _f32(1.0) - y * y


def _relu_derivative(y):
    """The ReLU's derivative from its output ``y``: 1 where it is positive, else 0."""
    return _f32(1.0) if y > _f32(0.0) else _f32(0.0)


# The kernels below call ``_act`` and ``_deriv``: globals bound per activation by :func:`_specialise` (a
# compile-time constant, so that no branch on the activation stays in a loop and keeps it from vectorising);
# as plain Python they are tanh's.
_act, _deriv = tanh_f32, _tanh_derivative
def _activate(z):
    """The hidden activation of ``z`` (B, H), in place."""
    rows, width = z.shape
    for b in range(rows):
        for j in range(width):
            z[b, j] = _act(z[b, j])


def _activation_backward(g, y, column_sums):
    """``g`` (B, H) times the activation's derivative at output ``y``, in place; ``column_sums`` (H,) its column sums."""
    rows, width = g.shape
    acc = np.zeros(width, dtype=np.float32)
    for b in range(rows):
        for j in range(width):
            v = g[b, j] * _deriv(y[b, j])
            g[b, j] = v
            acc[j] += v
    column_sums[:] = acc


def _policy_forward(x, w1, b1, w2, b2, w3, b3, widths, out):
    """``k`` two-hidden-layer networks on the rows of ``x`` (n, d): ``out`` (k, n, W) their outputs.

    ``w1`` (d, k H) holds every network's first-layer weight (transposed) in its own block of
    columns, ``b1`` (k H,); ``w2`` (k, H, H) and ``w3`` (k, H, W) are transposed (in, out),
    ``b2`` (k, 1, H), ``b3`` (k, 1, W). Network ``m`` has ``widths[m]`` outputs; its columns beyond them
    are ``b3``'s (``-inf``: logits never sampled).
    """
    n, d = x.shape
    k, hidden, width = w3.shape
    h1 = np.empty(k * hidden, dtype=np.float32)
    h2 = np.empty(hidden, dtype=np.float32)
    acc = np.empty(width, dtype=np.float32)
    for b in range(n):
        for j in range(k * hidden):
            h1[j] = b1[j]
        for i in range(d):
            xv = x[b, i]
            for j in range(k * hidden):
                h1[j] += xv * w1[i, j]
        for j in range(k * hidden):
            h1[j] = _act(h1[j])
        for m in range(k):
            for j in range(hidden):
                h2[j] = b2[m, 0, j]
            for i in range(hidden):
                hv = h1[m * hidden + i]
                for j in range(hidden):
                    h2[j] += hv * w2[m, i, j]
            for j in range(hidden):
                h2[j] = _act(h2[j])
            used = widths[m]
            for o in range(width):
                acc[o] = b3[m, 0, o]
            for i in range(hidden):
                hv = h2[i]
                for o in range(used):
                    acc[o] += hv * w3[m, i, o]
            for o in range(width):
                out[m, b, o] = acc[o]


def _sample_actions(logits, u, actions, logprobs):
    """Gumbel-max samples of ``softmax(logits)`` (a, n, W) with uniforms ``u`` (same shape): ``actions`` (a, n)
    and their ``log softmax`` ``logprobs`` (a, n); :func:`rl.ppo.sample_categorical` on the same ``u``."""
    a, n, width = logits.shape
    for m in range(a):
        for b in range(n):
            best, arg, top = -np.inf, 0, -np.inf
            for o in range(width):
                z = logits[m, b, o]
                g = z - np.log(-np.log(max(u[m, b, o], _f32(1e-20))))
                if g > best:
                    best, arg = g, o
                top = max(top, z)
            total = _f32(0.0)
            for o in range(width):
                total += np.exp(logits[m, b, o] - top)
            actions[m, b] = arg
            logprobs[m, b] = logits[m, b, arg] - top - np.log(total)


def _ppo_gradients(logits_t, values, actions, old_logprobs, advantages, returns, old_values, norm_adv, clip, ent_coef,
                   vf_coef, clip_vloss, grad_logits_t, grad_values):
    """:func:`rl.ppo.ppo_loss_gradients` in one pass: ``grad_logits_t`` (W, B) and ``grad_values`` (B,); returns
    the clip fraction. The advantages' mean and (Bessel-corrected) standard deviation accumulate in float64."""
    width, n = logits_t.shape
    mean, scale = 0.0, 1.0
    if norm_adv:
        total = 0.0
        for b in range(n):
            total += advantages[b]
        mean = total / n
        dev = 0.0
        for b in range(n):
            dev += (advantages[b] - mean) ** 2
        scale = 1.0 / (np.sqrt(dev / (n - 1)) + 1e-8)
    clipped, inv_n = 0, _f32(1.0 / n)
    logp, probs = np.empty(width, dtype=np.float32), np.empty(width, dtype=np.float32)
    for b in range(n):
        top = logits_t[0, b]
        for j in range(1, width):
            top = max(top, logits_t[j, b])
        total = _f32(0.0)
        for j in range(width):
            probs[j] = np.exp(logits_t[j, b] - top)
            total += probs[j]
        log_total, inv_total = np.log(total), _f32(1.0) / total
        entropy = _f32(0.0)
        for j in range(width):
            logp[j] = logits_t[j, b] - top - log_total
            probs[j] *= inv_total
            entropy -= probs[j] * logp[j]
        a = actions[b]
        ratio = np.exp(logp[a] - old_logprobs[b])
        adv = _f32((advantages[b] - mean) * scale)
        unclipped = ratio <= 1.0 + clip if adv >= 0.0 else ratio >= 1.0 - clip
        g = -(adv * ratio) if unclipped else _f32(0.0)
        for j in range(width):
            grad_logits_t[j, b] = (probs[j] * (ent_coef * (logp[j] + entropy) - g) + (g if j == a else 0.0)) * inv_n
        clipped += abs(ratio - 1.0) > clip
        diff = values[b] - returns[b]
        if clip_vloss:          # where the clipped term is the larger, its gradient (none where V is outside the clip)
            moved = values[b] - old_values[b]
            clipped_diff = old_values[b] + min(max(moved, -clip), clip) - returns[b]
            if clipped_diff * clipped_diff > diff * diff:
                diff = clipped_diff if -clip <= moved <= clip else _f32(0.0)
        grad_values[b] = diff * (vf_coef * inv_n)
    return clipped / n


def _specialise(func, activation: str):
    """:class:`rl.kernel.Compiled` of ``func`` with ``_act`` / ``_deriv`` bound to ``activation``'s (named apart, so
    that the two specialisations have their own cache entries)."""
    act, deriv = {"tanh": (_tanh, _tanh_deriv), "relu": (_relu_jit, _relu_deriv)}[activation]
    target = _kernel.with_globals(func, {"_act": act, "_deriv": deriv})
    target.__qualname__ = f"{func.__name__}_{activation}"
    return _kernel.Compiled(target, **_OPTIONS)


@dataclass(frozen=True)
class Kernels:
    """The compiled kernels of one hidden activation (:data:`KERNELS`)."""

    activate_: Any
    """``activate_(z)``: the activation of ``z`` (B, H) float32, in place."""
    activation_backward_: Any
    """``activation_backward_(g, y, column_sums)``: ``g`` times the derivative at output ``y``, in place, and
    ``column_sums`` (H,) of the result."""
    policy_forward: Any
    """``policy_forward(x, w1, b1, w2, b2, w3, b3, widths, out)``: :func:`_policy_forward`."""


#: activation name -> :class:`Kernels` (empty without numba)
KERNELS: dict[str, Kernels] = {}
sample_actions = ppo_gradients = None
if numba is not None:
    _jit = numba.njit(inline="always", **_OPTIONS)
    _tanh, _relu_jit, _tanh_deriv, _relu_deriv = (_jit(f) for f in (tanh_f32, _relu, _tanh_derivative,
                                                                    _relu_derivative))
    KERNELS = {a: Kernels(*(_specialise(f, a) for f in (_activate, _activation_backward, _policy_forward)))
               for a in ACTIVATIONS}
    sample_actions = _kernel.Compiled(_sample_actions, **_OPTIONS)
    ppo_gradients = _kernel.Compiled(_ppo_gradients, **_OPTIONS)


def compiled(*tensors: torch.Tensor) -> bool:
    """Whether the learner runs its compiled kernels on ``tensors``: numba imports, :func:`enabled`, all float32."""
    return bool(KERNELS) and enabled() and all(t.dtype == torch.float32 for t in tensors)


def kernels(activation: str, *tensors: torch.Tensor) -> Kernels | None:
    """The compiled kernels of ``activation`` where :func:`compiled` holds for ``tensors``, else None."""
    return KERNELS[activation] if compiled(*tensors) else None


__all__ = ["enabled", "compiled", "kernels", "Kernels", "KERNELS", "TANH_CLAMP", "tanh_f32", "sample_actions",
           "ppo_gradients"]
