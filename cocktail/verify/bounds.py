"""Sound bounds on a feed-forward controller over input boxes: interval bound propagation and CROWN.

Networks are sequences of ``nn.Linear`` and ``ReLU`` / ``Tanh`` / ``Sigmoid`` layers (:func:`cocktail.nets.as_layers`
turns a project controller into one). Everything is batched over ``K`` boxes and computed in float64.

auto_LiRPA implements the same relaxations, but its PyPI release does not run on current torch; these networks are
small enough that a direct implementation (backward linear relaxation, Zhang et al. 2018) is short.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

ACTIVATIONS = (nn.ReLU, nn.Tanh, nn.Sigmoid)


def forward(layers: list[nn.Module], x: torch.Tensor) -> torch.Tensor:
    for layer in layers:
        x = layer(x)
    return x


def ibp(layers: list[nn.Module], lo: torch.Tensor, hi: torch.Tensor,
        pre_activation: list | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Interval bound propagation: elementwise bounds of the output over the boxes ``[lo, hi]`` ([K, n]).
    ``pre_activation``, if given, receives ``(layer, lo, hi)`` at the input of every activation layer."""
    for layer in layers:
        if isinstance(layer, nn.Linear):
            c, r = (lo + hi) / 2, (hi - lo) / 2
            c = c @ layer.weight.T + layer.bias
            r = r @ layer.weight.abs().T
            lo, hi = c - r, c + r
        else:  # monotone activations
            if pre_activation is not None:
                pre_activation.append((layer, lo, hi))
            lo, hi = layer(lo), layer(hi)
    return lo, hi


@dataclass
class LinearBounds:
    """``A_l x + b_l <= f(x) <= A_u x + b_u`` for every x in the box; A: [K, m, n], b: [K, m]."""

    A_l: torch.Tensor
    b_l: torch.Tensor
    A_u: torch.Tensor
    b_u: torch.Tensor

    def concretize(self, lo: torch.Tensor, hi: torch.Tensor, over=None) -> tuple[torch.Tensor, torch.Tensor]:
        """The bounds' extremes over the boxes, or over ``over`` (a zonotope, :class:`~cocktail.affine.Affine`
        [K, n], inside the boxes): ``A c + b +- (|A G| 1 + |A| r)``, tighter when the set is thin and tilted."""
        if over is not None:
            def centre_spread(A):
                spread = (A @ over.G).abs().sum(-1) + (A.abs() @ over.r.unsqueeze(-1)).squeeze(-1)
                return (A @ over.c.unsqueeze(-1)).squeeze(-1), spread
            c_l, s_l = centre_spread(self.A_l)
            # one map for both bounds (a linear prefix: a first layer's pre-activations): its spread once, which is
            # most of a certified proof's time on a one-hidden-layer network
            c_u, s_u = (c_l, s_l) if self.A_u is self.A_l else centre_spread(self.A_u)
            return c_l + self.b_l - s_l, c_u + self.b_u + s_u
        c, r = ((lo + hi) / 2).unsqueeze(-1), ((hi - lo) / 2).unsqueeze(-1)
        lower = (self.A_l @ c - self.A_l.abs() @ r).squeeze(-1) + self.b_l
        upper = (self.A_u @ c + self.A_u.abs() @ r).squeeze(-1) + self.b_u
        return lower, upper


def _s_shaped_relaxation(f, df, inverse_df, l, u):
    """Sound lines ``k x + c_l <= f(x) <= k x + c_u`` on [l, u] for tanh / sigmoid: the secant slope, with the
    exact extreme intercepts of ``f(x) - k x`` (at the endpoints or where f'(x) = k)."""
    width = u - l
    mid = (l + u) / 2
    k = torch.where(width > 1e-9, (f(u) - f(l)) / width.clamp_min(1e-12), df(mid))
    x_star = inverse_df(k)  # f' is even and unimodal: f'(x) = k at x = +-x_star
    candidates = torch.stack([l, u, x_star.clamp(l, u), (-x_star).clamp(l, u)])
    g = f(candidates) - k * candidates
    eps = 1e-12
    return k, g.min(0).values - eps, k, g.max(0).values + eps


def relaxation(layer: nn.Module, l: torch.Tensor, u: torch.Tensor, parallel: bool = False):
    """Per-neuron ``(a_l, c_l, a_u, c_u)`` with ``a_l x + c_l <= act(x) <= a_u x + c_u`` on ``[l, u]``.

    ``parallel``: an unstable ReLU's lower line gets the upper line's slope (DeepZ's relaxation) instead of CROWN's
    adaptive 0 or 1, so the gap between the lines is a constant, ``-slope * l``, between 1/2 and 1 times the
    widest gap of CROWN's lines."""
    if isinstance(layer, nn.ReLU):
        active, inactive = l >= 0, u <= 0
        unstable = ~(active | inactive)
        slope = torch.where(unstable, u / (u - l).clamp_min(1e-12), active.to(l.dtype))
        c_u = torch.where(unstable, -slope * l, torch.zeros_like(l))
        if parallel:
            return slope, torch.zeros_like(l), slope, c_u
        a_l = torch.where(unstable, (u >= -l).to(l.dtype), active.to(l.dtype))  # CROWN's adaptive lower slope
        return a_l, torch.zeros_like(l), slope, c_u
    if isinstance(layer, nn.Tanh):
        return _s_shaped_relaxation(
            torch.tanh, lambda x: 1 - torch.tanh(x) ** 2,
            lambda k: torch.atanh(torch.sqrt((1 - k).clamp(0, 1 - 1e-15))), l, u)
    if isinstance(layer, nn.Sigmoid):
        def inverse(k):
            s = (1 + torch.sqrt((1 - 4 * k).clamp(0, 1))) / 2
            s = s.clamp(0.5, 1 - 1e-15)
            return torch.log(s / (1 - s))
        return _s_shaped_relaxation(torch.sigmoid, lambda x: torch.sigmoid(x) * (1 - torch.sigmoid(x)), inverse, l, u)
    raise TypeError(f"no relaxation for {layer!r}")


def _backward(layers, pre_bounds, out_dim: int, batch: int, dtype, parallel: bool = False) -> LinearBounds:
    act_index = len(pre_bounds)
    layers = list(layers)
    if isinstance(layers[-1], nn.Linear):  # start from its weights (not from I and one [K, m, m] product: a third
        last = layers.pop()                # of the certified verifier's time on 2x64 networks)
        W, b = last.weight.to(dtype), last.bias.to(dtype)
        A_u = A_l = W.expand(batch, *W.shape)
        b_u = b_l = b.expand(batch, out_dim)
        if (len(layers) > 1 and isinstance(layers[-1], ACTIVATIONS) and isinstance(layers[-2], nn.Linear)
                and layers[-2].in_features < W.shape[0]):
            # the activation behind a weight every box shares, with the linear layer before it in one product per
            # sign, W+- @ (slope x W_prev) [K, m, d], never W x slope [K, m, h]: a hidden layer's pre-activation
            # bounds of a 2x64 network otherwise build [K, 64, 64] per step
            act, prev = layers.pop(), layers.pop()
            act_index -= 1
            a_l, c_l, a_u, c_u = relaxation(act, *pre_bounds[act_index], parallel)  # [K, h]
            W_pos, W_neg = W.clamp(min=0), W.clamp(max=0)
            W_prev, b_prev = prev.weight.to(dtype), prev.bias.to(dtype)

            def through(up, down):  # the bounds with slope ``up`` where W >= 0 and ``down`` where W < 0
                A = W_pos @ (up.unsqueeze(-1) * W_prev) + W_neg @ (down.unsqueeze(-1) * W_prev)
                return A, (up * b_prev) @ W_pos.T + (down * b_prev) @ W_neg.T

            (A_u, shift_u), (A_l, shift_l) = through(a_u, a_l), through(a_l, a_u)
            b_u = b + c_u @ W_pos.T + c_l @ W_neg.T + shift_u
            b_l = b + c_l @ W_pos.T + c_u @ W_neg.T + shift_l
    else:
        A_u = A_l = torch.eye(out_dim, dtype=dtype).expand(batch, out_dim, out_dim)
        b_u = b_l = torch.zeros(batch, out_dim, dtype=dtype)
    for layer in reversed(layers):
        if isinstance(layer, nn.Linear):
            b_u = b_u + A_u @ layer.bias
            b_l = b_l + A_l @ layer.bias
            A_u, A_l = A_u @ layer.weight, A_l @ layer.weight
        else:
            act_index -= 1
            l, u = pre_bounds[act_index]
            a_l, c_l, a_u, c_u = (x.unsqueeze(-2) for x in relaxation(layer, l, u, parallel))  # [K, 1, h]
            # the upper bound takes each neuron's upper line where its coefficient is >= 0, its lower line elsewhere
            up, down = A_u >= 0, A_l >= 0
            b_u = b_u + (A_u * torch.where(up, c_u, c_l)).sum(-1)
            b_l = b_l + (A_l * torch.where(down, c_l, c_u)).sum(-1)
            A_u, A_l = A_u * torch.where(up, a_u, a_l), A_l * torch.where(down, a_l, a_u)
    return LinearBounds(A_l, b_l, A_u, b_u)


def hidden_bounds(layers: list[nn.Module], lo: torch.Tensor, hi: torch.Tensor,
                  over=None) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Pre-activation bounds of every activation layer, each computed by CROWN on the prefix network (over the
    boxes, or over the zonotope ``over``)."""
    pre_bounds = []
    for i, layer in enumerate(layers):
        if isinstance(layer, ACTIVATIONS):
            prefix = layers[:i]
            bounds = _backward(prefix, pre_bounds, prefix[-1].out_features, lo.shape[0], lo.dtype)
            pre_bounds.append(_relu_range(bounds, lo, hi, over) if isinstance(layer, nn.ReLU) and over is not None
                              else bounds.concretize(lo, hi, over))
    return pre_bounds


def _relu_range(bounds: LinearBounds, lo: torch.Tensor, hi: torch.Tensor, over) -> tuple[torch.Tensor, torch.Tensor]:
    """A ReLU layer's pre-activation bounds over the zonotope ``over`` for the neurons its boxes [lo, hi] leave
    unstable, over the boxes for the rest. The relaxation is the same as with the zonotope's bounds everywhere: a
    neuron the box proves stable is stable on the zonotope inside it, and a stable ReLU's lines are exact whatever
    its range. The boxes' bounds cost [K, h, n], the zonotope's [K, h, generators]: a network whose neurons are stable
    where the sets go (an LQR-started kappa*) is bounded at the cost of a box."""
    l, u = bounds.concretize(lo, hi)
    unstable = ((l < 0) & (u > 0)).any(0)  # neurons unstable in some box: those columns for every box
    if unstable.any():
        A_l = bounds.A_l[:, unstable]
        A_u = A_l if bounds.A_u is bounds.A_l else bounds.A_u[:, unstable]
        part = LinearBounds(A_l, bounds.b_l[:, unstable], A_u, bounds.b_u[:, unstable])
        l[:, unstable], u[:, unstable] = part.concretize(lo, hi, over)
    return l, u


def crown(layers: list[nn.Module], lo: torch.Tensor, hi: torch.Tensor, over=None, parallel: bool = False) -> LinearBounds:
    """CROWN: linear lower and upper bounds of the network over each box ``[lo, hi]`` ([K, n], float64). With
    ``over`` (a zonotope inside the boxes), the neurons are relaxed on the pre-activation ranges the zonotope
    allows, and the bounds hold on the zonotope only: a thin, tilted closed-loop set then has fewer unstable ReLUs."""
    lo, hi = lo.double(), hi.double()
    out_dim = next(x.out_features for x in reversed(layers) if isinstance(x, nn.Linear))
    return _backward(layers, hidden_bounds(layers, lo, hi, over), out_dim, lo.shape[0], lo.dtype, parallel)
