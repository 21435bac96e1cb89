"""The learner's fast update: a hand-written backward pass through the networks and one fused Adam step for all.

The update does not go through autograd. The gradient of the loss with respect to the logits and values is
written out (:func:`rl.losses.ppo_loss_gradients`) and back-propagated through the two hidden layers by hand
(:func:`rl.networks.mlp_forward_t`, :func:`mlp_backward_t`); ``tests/test_ppo.py`` checks it against autograd of
the reference losses to 1e-9 in float64. During an update both agents' actors and critics live as zero-padded
rows of one :class:`MLPStack` (parameters, gradients and Adam's moments), so that one norm per agent clips them and
one call of torch's fused Adam kernel steps them all (:class:`StackedAdam`); each network still runs its own
products (1,200 x 64 activations stay in the core's cache). The ``nn.Module`` networks remain what is saved,
evaluated and exported: the stack is copied from them and their optimisers at the start of an update and back at
its end.

Two of torch's private entry points are used, both the kernels its public API runs: ``torch._fused_adam_`` (what
``torch.optim.Adam(fused=True).step()`` calls) and ``torch.ops.aten.tanh_backward`` / ``threshold_backward``
(autograd's derivatives of ``tanh`` and ``relu``, the torch path of :func:`activation_backward`).

Layouts: MKL's product for the first layer's weight gradient is faster as ``(x^T g)^T`` than as ``g^T x``.
"""

from __future__ import annotations

import torch
from torch import nn

from rl import mlp_kernels
from rl.networks import MLPLayers

#: A stack of ``k`` :func:`rl.networks.mlp3` networks: ``(w1_t, b1, w2, b2, w3, b3)`` of shapes (k, in, hidden),
#: (k, 1, hidden), (k, hidden, hidden), (k, 1, hidden), (k, out, hidden), (k, out, 1) (first weight transposed)
StackedMLP = tuple[torch.Tensor, ...]


class MLPStack:
    """``k`` :func:`rl.networks.mlp3` networks with one hidden width, their parameters as rows of one zero-padded
    tensor.

    Network ``j``'s parameters are row ``j`` of :attr:`flat` (k, P), in the layout of :data:`StackedMLP`
    (first weight transposed), padded with zeros to the largest input and output size of the stack;
    :meth:`net_layers` gives a network's unpadded parts as :data:`MLPLayers` views. Gradients and optimiser
    state laid out alike (:meth:`views`) let one norm and one fused Adam call treat all the networks. Every
    row is laid out and aligned alike whatever ``k``, so a network's arithmetic does not depend on what it is
    stacked with.

    Parameters
    ----------
    nets : sequence of MLPLayers
        The networks (:func:`rl.networks.mlp_layers`); copied in.
    in_dim, out_dim : int, optional
        Padded sizes (default: the largest of ``nets``).
    """

    def __init__(self, nets: list[MLPLayers] | tuple[MLPLayers, ...], in_dim: int | None = None,
                 out_dim: int | None = None):
        self.in_dims = [int(layers[0][0].shape[1]) for layers in nets]
        self.out_dims = [int(layers[2][0].shape[0]) for layers in nets]
        hidden, dtype = int(nets[0][0][0].shape[0]), nets[0][0][0].dtype
        self.in_dim, self.out_dim = in_dim or max(self.in_dims), out_dim or max(self.out_dims)
        self.shapes = ((self.in_dim, hidden), (1, hidden), (hidden, hidden), (1, hidden), (self.out_dim, hidden),
                       (self.out_dim, 1))
        # each row a whole number of 64-byte lines: every row is aligned alike (vectorised kernels split an
        # unaligned row differently, which would make a network's rounding depend on its row)
        size = sum(a * b for a, b in self.shapes)
        self.flat = torch.zeros((len(nets), -(-size // 16) * 16), dtype=dtype)
        self.layers = self.views(self.flat)
        for j, layers in enumerate(nets):
            for view, p in zip(self.net_views(self.layers, j), (w for layer in layers for w in layer)):
                view.copy_(p)

    def __len__(self) -> int:
        return self.flat.shape[0]

    def views(self, flat: torch.Tensor) -> StackedMLP:
        """``flat`` (k, P) as a :data:`StackedMLP` (:attr:`flat`, or a gradient or optimiser state laid out like it)."""
        sizes = [a * b for a, b in self.shapes]
        parts = flat[:, :sum(sizes)].split(sizes, dim=1)
        return tuple(part.view(-1, *shape) for part, shape in zip(parts, self.shapes))

    def net_views(self, stacked: StackedMLP, j: int) -> list[torch.Tensor]:
        """Network ``j``'s entries of ``stacked``, unpadded, shaped like its parameters (``parameters()`` order)."""
        w1_t, b1, w2, b2, w3, b3 = stacked
        i, o = self.in_dims[j], self.out_dims[j]
        return [w1_t[j, :i].t(), b1[j, 0], w2[j], b2[j, 0], w3[j, :o], b3[j, :o, 0]]

    def net_layers(self, stacked: StackedMLP, j: int) -> MLPLayers:
        """:meth:`net_views` as :data:`MLPLayers` (the arguments of :func:`rl.networks.mlp_forward_t` and
        :func:`mlp_backward_t`)."""
        w1, b1, w2, b2, w3, b3 = self.net_views(stacked, j)
        return (w1, b1), (w2, b2), (w3, b3)


def activation_backward(grad_out: torch.Tensor, out: torch.Tensor, activation: str,
                        column_sums: torch.Tensor | None = None) -> torch.Tensor:
    """Gradient at a hidden layer's pre-activation from the one at its output ``out`` (``grad_out`` may be overwritten).

    ``g (1 - tanh^2)``, or ``g`` where the ReLU's output is positive, else 0: float32 with
    :func:`rl.mlp_kernels.enabled`, the compiled kernel in place; otherwise torch's own derivative
    kernels (those autograd runs). ``column_sums``: where to write the result's sums over the rows
    (the layer's bias gradient), if given.
    """
    fast = mlp_kernels.kernels(activation, grad_out)
    if fast is not None:
        sums = torch.empty(grad_out.shape[1]) if column_sums is None else column_sums
        fast.activation_backward_(grad_out.numpy(), out.numpy(), sums.numpy())
        return grad_out
    if activation == "tanh":
        grad = torch.ops.aten.tanh_backward(grad_out, out)
    else:
        grad = torch.ops.aten.threshold_backward(grad_out, out, 0.0)
    if column_sums is not None:
        torch.sum(grad, 0, out=column_sums)
    return grad


def mlp_backward_t(layers: MLPLayers, saved: tuple[torch.Tensor, ...], grad_out_t: torch.Tensor,
                   activation: str, out: list[torch.Tensor] | None = None) -> list[torch.Tensor]:
    """Gradients of an :func:`rl.networks.mlp3`'s parameters (``parameters()`` order) from its output's,
    ``grad_out_t`` (out, B).

    ``out``: tensors of the parameters' shapes to write them into (returned; e.g. :meth:`MLPStack.net_views`
    of a gradient buffer); default new ones.
    """
    w2, w3 = layers[1][0], layers[2][0]
    x, h1, h2 = saved
    if out is None:
        out = [torch.empty_like(w) for layer in layers for w in layer]
    g2 = activation_backward(torch.mm(grad_out_t.t(), w3), h2, activation, out[3])
    g1 = activation_backward(torch.mm(g2, w2), h1, activation, out[1])
    out[0].copy_(torch.mm(x.t(), g1).t())          # (an ``out=`` of the transpose would take the slow layout)
    torch.mm(g2.t(), h1, out=out[2])
    torch.mm(grad_out_t, h2, out=out[4])
    torch.sum(grad_out_t, 1, out=out[5])
    return out


class StackedAdam:
    """The agents' ``torch.optim.Adam`` (fused) steps on an :class:`MLPStack` of their actors then critics.

    Holds the gradients and Adam's moments laid out like the stack's parameters (the moments and step
    counts copied in from each optimiser's state, or zero before its first step, as torch creates them).
    :meth:`clip_and_step` is ``clip_grad_norm_`` over each agent's parameters followed by its optimiser's
    ``step()``: torch's fused Adam kernel, the one ``step()`` runs, called once over all the networks' rows
    (each agent's rows with its step count). :meth:`store` writes the parameters and the state back.

    Parameters
    ----------
    stack : MLPStack
        Rows ``0 .. n-1``: the agents' actors; ``n .. 2n-1``: their critics.
    optimizers : list of torch.optim.Adam
        Each agent's (fused, plain Adam; one hyper-parameter set for all).
    parameters : list of list of nn.Parameter
        Each agent's actor then critic parameters, the optimiser's order.
    """

    def __init__(self, stack: MLPStack, optimizers: list[torch.optim.Adam], parameters: list[list[nn.Parameter]]):
        n = len(optimizers)
        self.stack, self.optimizers, self.parameters = stack, optimizers, parameters
        groups = [opt.param_groups[0] for opt in optimizers]
        hyper = {(g["lr"], *g["betas"], g["eps"], g["weight_decay"]) for g in groups}
        if len(hyper) > 1 or any(g["amsgrad"] or g["maximize"] or not g["fused"] or g["capturable"] for g in groups):
            raise ValueError("the stacked update needs one plain fused Adam configuration for every agent")
        self.group = groups[0]
        self.grad_flat = torch.zeros_like(stack.flat)
        self.grads = stack.views(self.grad_flat)
        self.moments = {key: torch.zeros_like(stack.flat) for key in ("exp_avg", "exp_avg_sq")}
        self.steps = []
        for i, opt in enumerate(optimizers):
            states = [opt.state.get(p) for p in parameters[i]]
            self.steps.append(states[0]["step"].clone() if all(states) else torch.zeros((), dtype=torch.float32))
            if all(states):
                for key, flat in self.moments.items():
                    for j in (i, n + i):
                        for view, state in zip(stack.net_views(stack.views(flat), j), states[6 * (j // n):]):
                            view.copy_(state[key])
        self.net_steps = [self.steps[j % n] for j in range(len(stack))]
        # each network's parameters and gradients as views (made once: the steps update them in place), and the rows
        self.net_layers = [stack.net_layers(stack.layers, j) for j in range(len(stack))]
        self.net_grads = [stack.net_views(self.grads, j) for j in range(len(stack))]
        self.rows = [list(flat.unbind(0)) for flat in (stack.flat, self.grad_flat, self.moments["exp_avg"],
                                                       self.moments["exp_avg_sq"])]

    def clip_and_step(self, max_grad_norm: float) -> None:
        """Clip each agent's gradient (:attr:`grads`) to global norm ``max_grad_norm``, then Adam-step the stack."""
        # nn.utils.clip_grad_norm_ per agent: each network's norm (a row each), then each agent's actor's and
        # critic's combined elementwise, so that an agent's arithmetic does not depend on the stack
        n = len(self.optimizers)
        net_norm = torch.linalg.vector_norm(self.grad_flat, dim=1)
        coef = torch.clamp(max_grad_norm / (torch.hypot(net_norm[:n], net_norm[n:]) + 1e-6), max=1.0)
        self.grad_flat.view(2, n, -1).mul_(coef[None, :, None])
        torch._foreach_add_(self.steps, 1)
        g = self.group
        torch._fused_adam_(*self.rows, [], self.net_steps, amsgrad=False, lr=g["lr"], beta1=g["betas"][0],
                           beta2=g["betas"][1], weight_decay=g["weight_decay"], eps=g["eps"], maximize=False)

    @torch.no_grad()
    def store(self) -> None:
        """Write the parameters into the modules and the moments and step counts into the optimisers' states."""
        stack, n = self.stack, len(self.optimizers)
        moments = {key: stack.views(flat) for key, flat in self.moments.items()}
        for j in range(len(stack)):
            i = j % n
            params, opt = self.parameters[i][6 * (j // n): 6 * (j // n) + 6], self.optimizers[i]
            for k, (p, w) in enumerate(zip(params, stack.net_views(stack.layers, j))):
                p.copy_(w)
                state = opt.state[p]
                if not state:                                   # the first step: the state torch's would create
                    state.update(step=torch.zeros((), dtype=torch.float32), exp_avg=torch.zeros_like(p),
                                 exp_avg_sq=torch.zeros_like(p))
                state["step"].copy_(self.steps[i])
                for key, m in moments.items():
                    state[key].copy_(stack.net_views(m, j)[k])


__all__ = ["StackedMLP", "MLPStack", "activation_backward", "mlp_backward_t", "StackedAdam"]
