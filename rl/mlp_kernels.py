"""The policy network's float32 arithmetic, compiled with numba: the activation, the dense layer, and the learner's
elementwise passes (the activations' derivatives, the loss's gradient, the sampling).

The network (:mod:`rl.networks`) is a chain of dense layers ``y = act(x W^T + b)``. Its float32 arithmetic is
defined here, once, as plain Python on scalars that numba compiles:

* :func:`tanh_f32`, the one ``tanh`` of every float32 path: Eigen's float32 rational approximation
  (``ptanh_float``, degree 13/6 on ``[-7.9, 7.9]``, clamped outside; within 3e-7 of the true ``tanh``,
  ``tests/test_mlp_kernels.py``). Its odd polynomial quotient, :func:`tanh_odd`, is written with multiplies, adds
  and one IEEE division only, and runs on numba scalars, numpy arrays and torch tensors alike (the torch path
  and the ONNX graph of :mod:`rl.networks` call it on tensors);
* :func:`_dense`, a dense layer over a stack of networks: ``out[r, m] = act(b[m] + sum_i x[r, m, i] w_t[m, i])``,
  the sum taken in the order of ``i``. The rollouts (every agent's actor and critic at once, :mod:`rl.networks`)
  and the deployment actor (:class:`rl.numpy_policy.NumpyActor`) both run it, so an actor's logits are the same
  bits in training and in deployment.

The kernels are compiled with floating-point contraction (a multiply and the add that follows it become one
fused multiply-add, rounded once) and without reassociation: no sum is reordered, and the vectorised loop and its
scalar remainder round alike (a value's result never depends on its position in an array or on the batch it came
in). The same source run uncompiled (where numba is missing, :func:`dense_layer`), numpy or torch round each
multiply and add on its own, within a float32 rounding of the compiled results.

Which path the learner runs: :func:`enabled` (the simulator's switch, :data:`rl.kernel.KERNEL_ENV`: ``numpy``
selects torch's own operations in the learner too) and float32 arrays; otherwise :mod:`rl.networks` runs the same
network in torch (the reference, and the path without numba). The two agree to float32 rounding (the matrix
products differ), not bit for bit.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np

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


def tanh_odd(x):
    """Eigen's rational ``tanh`` of ``x`` within ``[-TANH_CLAMP, TANH_CLAMP]`` (float32 scalars, arrays or tensors)."""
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


def tanh_f32(x):
    """``tanh`` of a float32 scalar: :func:`tanh_odd` of ``x`` clamped to ``[-TANH_CLAMP, TANH_CLAMP]``."""
    lim = _f32(TANH_CLAMP)
    # (conditional expressions: numba's min/max do not vectorise)
    x = x if x < lim else lim  # noqa: FURB136
    x = x if x > -lim else -lim  # noqa: FURB136
    return tanh_odd(x)


def _identity(x):
    return x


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
    """``g`` (B, H) times the activation's derivative at output ``y``, in place; ``column_sums`` (H,) its column
    sums."""
    rows, width = g.shape
    acc = np.zeros(width, dtype=np.float32)
    for b in range(rows):
        for j in range(width):
            v = g[b, j] * _deriv(y[b, j])
            g[b, j] = v
            acc[j] += v
    column_sums[:] = acc


def _dense(x, w_t, b, out):
    """The dense layer of ``k`` networks on ``n`` rows: ``out[r, m] = act(b[m] + sum_i x[r, m, i] w_t[m, i])``.

    ``x`` (n, k, d_in), ``w_t`` (k, d_in, d_out) (the weights transposed), ``b`` (k, d_out), ``out`` (n, k, d_out);
    the sum runs over ``i`` in order, from the bias.
    """
    n, k, d_in = x.shape
    d_out = w_t.shape[2]
    acc = np.empty(d_out, dtype=np.float32)
    for r in range(n):
        for m in range(k):
            for j in range(d_out):
                acc[j] = b[m, j]
            for i in range(d_in):
                xv = x[r, m, i]
                for j in range(d_out):
                    acc[j] += xv * w_t[m, i, j]
            for j in range(d_out):
                out[r, m, j] = _act(acc[j])


def _sample_actions(logits, u, actions, logprobs):
    """Gumbel-max samples of ``softmax(logits)`` (a, n, W) with uniforms ``u`` (same shape): ``actions`` (a, n)
    and their ``log softmax`` ``logprobs`` (a, n); :func:`rl.losses.sample_categorical` on the same ``u``."""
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
    """:func:`rl.losses.ppo_loss_gradients` in one pass: ``grad_logits_t`` (W, B) and ``grad_values`` (B,); returns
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


#: A layer's activation name -> its scalar function and derivative (from the output); ``none``: the output layer
_SCALAR = {"tanh": (tanh_f32, _tanh_derivative), "relu": (_relu, _relu_derivative), "none": (_identity, None)}
#: The activations of a layer of a ``dammrl.actors/1`` file and of :data:`DENSE`
LAYER_ACTIVATIONS = tuple(_SCALAR)


def _specialise(func, activation: str, compile_: bool = True):
    """``func`` with ``_act`` / ``_deriv`` bound to ``activation``'s: a :class:`rl.kernel.Compiled` (named apart, so
    that the specialisations have their own cache entries), or with ``compile_`` false the Python function."""
    if not compile_:
        act, deriv = _SCALAR[activation]
        return _kernel.with_globals(func, {"_act": act, "_deriv": deriv})
    act, deriv = _JITTED[activation]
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
    dense_: Any
    """``dense_(x, w_t, b, out)``: the dense layer :func:`_dense` with this activation."""


#: activation name -> :class:`Kernels` (empty without numba)
KERNELS: dict[str, Kernels] = {}
#: layer activation name (:data:`LAYER_ACTIVATIONS`) -> :func:`_dense` with it, compiled (uncompiled without numba)
DENSE: dict[str, Any] = {a: _specialise(_dense, a, compile_=False) for a in LAYER_ACTIVATIONS}
sample_actions = ppo_gradients = None
if numba is not None:
    _jit = numba.njit(inline="always", **_OPTIONS)
    _tanh_odd = _jit(tanh_odd)
    _JITTED = {a: (_jit(_kernel.with_globals(act, {"tanh_odd": _tanh_odd})), deriv and _jit(deriv))
               for a, (act, deriv) in _SCALAR.items()}
    KERNELS = {a: Kernels(*(_specialise(f, a) for f in (_activate, _activation_backward, _dense)))
               for a in ACTIVATIONS}
    DENSE = {a: KERNELS[a].dense_ if a in KERNELS else _specialise(_dense, a) for a in LAYER_ACTIVATIONS}
    sample_actions = _kernel.Compiled(_sample_actions, **_OPTIONS)
    ppo_gradients = _kernel.Compiled(_ppo_gradients, **_OPTIONS)


def dense_layer(x: np.ndarray, w_t: np.ndarray, b: np.ndarray, activation: str) -> np.ndarray:
    """:func:`_dense` of float32 ``x`` (n, k, d_in), ``w_t`` (k, d_in, d_out), ``b`` (k, d_out): a new (n, k, d_out).

    Compiled where numba imports (whatever :func:`enabled` says: this is the network's float32 forward, which
    the deployment actor runs without torch), else the same Python source run uncompiled (slowly, and without the
    fused multiply-adds: within float32 rounding of the compiled result).
    """
    out = np.empty((x.shape[0], w_t.shape[0], w_t.shape[2]), dtype=np.float32)
    DENSE[activation](x, w_t, b, out)
    return out


def compiled(*tensors: Any) -> bool:
    """Whether the learner runs its compiled kernels on the torch ``tensors``: numba imports, :func:`enabled`, all
    float32 and none needing a gradient (autograd and tracing run torch's operations)."""
    import torch

    return bool(KERNELS) and enabled() and all(t.dtype == torch.float32 and not t.requires_grad for t in tensors)


def kernels(activation: str, *tensors: Any) -> Kernels | None:
    """The compiled kernels of ``activation`` where :func:`compiled` holds for ``tensors``, else None."""
    return KERNELS[activation] if compiled(*tensors) else None


__all__ = ["enabled", "compiled", "kernels", "Kernels", "KERNELS", "DENSE", "LAYER_ACTIVATIONS", "TANH_CLAMP",
           "tanh_f32", "tanh_odd", "dense_layer", "sample_actions", "ppo_gradients"]
