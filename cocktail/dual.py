"""Dual numbers ``v + d eps`` (eps^2 = 0) over tensors or affine forms: forward-mode derivatives of a plant's own
right-hand side, with no symbolic model of it.

:mod:`cocktail.systems.ode` uses them for the time derivatives of an ODE's state along its flow (Lie derivatives):
with ``x = Dual(s, f(s))``, ``f(x).d = J_f(s) f(s) = s''``; nesting (a Dual whose parts are Duals) gives ``s'''``.
The parts may be :class:`~cocktail.affine.Affine` forms, so the derivatives are enclosed over a whole set.
Only smooth operations have a derivative here: ``abs`` and ``clamp`` raise :class:`~cocktail.affine.NotEnclosable`.

Examples:
    >>> x = Dual(torch.tensor(0.5), torch.tensor(1.0))
    >>> y = torch.sin(x) * x  # d/dx (x sin x) = sin x + x cos x
    >>> round(float(y.d), 6) == round(float(torch.sin(x.v) + x.v * torch.cos(x.v)), 6)
    True
"""

from __future__ import annotations

import torch

from cocktail.affine import Affine, NotEnclosable


def _zero(v):
    if isinstance(v, Dual):
        return Dual(_zero(v.v), None)
    if isinstance(v, Affine):
        return Affine(torch.zeros_like(v.c), torch.zeros_like(v.G), torch.zeros_like(v.r))
    return torch.zeros_like(torch.as_tensor(v))


def _sum(a, b):
    return b if a is None else a if b is None else a + b


def _times(a, b):
    """a * b where either may be None (zero)."""
    return None if a is None or b is None else a * b


class Dual:
    """A value ``v`` and its derivative ``d`` (None: zero) along one direction."""

    def __init__(self, v, d=None):
        self.v, self.d = v, d

    def __getattr__(self, name: str):  # x.sin(), x.pow(2): as the torch functions, like Affine's
        fn = None if name.startswith("_") else getattr(torch, name, None)
        if not callable(fn):
            raise AttributeError(f"'Dual' object has no attribute {name!r}")
        return lambda *args, **kwargs: fn(self, *args, **kwargs)

    def __add__(self, o):
        return Dual(self.v + o.v, _sum(self.d, o.d)) if isinstance(o, Dual) else Dual(self.v + o, self.d)

    def __radd__(self, o):
        return Dual(o + self.v, self.d)

    def __neg__(self):
        return Dual(-self.v, None if self.d is None else -self.d)

    def __sub__(self, o):
        return self + (-o)

    def __rsub__(self, o):
        return (-self) + o

    def __mul__(self, o):
        if isinstance(o, Dual):
            return Dual(self.v * o.v, _sum(_times(self.d, o.v), _times(self.v, o.d)))
        return Dual(self.v * o, _times(self.d, o))

    def __rmul__(self, o):
        return Dual(o * self.v, _times(o, self.d))

    def __truediv__(self, o):
        if isinstance(o, Dual):  # (a / b)' = (a' - (a / b) b') / b
            q = self.v / o.v
            d = _sum(self.d, None if o.d is None else -(q * o.d))
            return Dual(q, None if d is None else d / o.v)
        return Dual(self.v / o, None if self.d is None else self.d / o)

    def __rtruediv__(self, o):  # (o / x)' = -(o / x) x' / x
        q = o / self.v
        return Dual(q, None if self.d is None else -(q * self.d) / self.v)

    def __pow__(self, k):
        if not (isinstance(k, int) or (isinstance(k, float) and k.is_integer())) or k < 0:
            raise NotEnclosable(f"Dual supports non-negative integer powers only, got {k!r}")
        k = int(k)
        if k == 0:
            return Dual(self.v**0, None)
        return Dual(self.v**k, _times(k * self.v ** (k - 1), self.d))

    def unbind(self, dim: int = -1):
        vs = self.v.unbind(dim)
        ds = (None,) * len(vs) if self.d is None else self.d.unbind(dim)
        return tuple(Dual(v, d) for v, d in zip(vs, ds))

    def __getitem__(self, key):
        return Dual(self.v[key], None if self.d is None else self.d[key])

    @classmethod
    def __torch_function__(cls, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        x = args[0] if args else None
        if func is torch.stack:
            parts = [p if isinstance(p, Dual) else Dual(p) for p in args[0]]
            dim = kwargs.get("dim", args[1] if len(args) > 1 else 0)
            if all(p.d is None for p in parts):
                return Dual(torch.stack([p.v for p in parts], dim=dim))
            return Dual(torch.stack([p.v for p in parts], dim=dim),
                        torch.stack([p.d if p.d is not None else _zero(p.v) for p in parts], dim=dim))
        if func is torch.sin:
            return Dual(torch.sin(x.v), _times(torch.cos(x.v), x.d))
        if func is torch.cos:
            return Dual(torch.cos(x.v), _times(-torch.sin(x.v), x.d))
        if func is torch.tanh:
            t = torch.tanh(x.v)
            return Dual(t, _times(1 - t * t, x.d))
        if func is torch.square:
            return x**2
        if func is torch.pow and isinstance(x, Dual):
            return x ** args[1]
        operators = {torch.add: "__add__", torch.sub: "__sub__", torch.mul: "__mul__", torch.div: "__truediv__",
                     torch.neg: "__neg__"}
        if func in operators and isinstance(x, Dual) and not kwargs:
            return getattr(x, operators[func])(*args[1:])
        raise NotEnclosable(f"{getattr(func, '__name__', func)} has no derivative here (not smooth, or not "
                            "supported): the flow enclosure falls back to first order")
