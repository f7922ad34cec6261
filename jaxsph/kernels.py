"""Smoothing kernels (SPEC.md section 1).

Every kernel has the same interface: ``w(r, h, dim)`` is the kernel value,
``dw_dr_over_r(r, h, dim)`` is ``(1/r) dW/dr`` (finite at r = 0, so that
``grad_a W = r_ab * dw_dr_over_r`` is exactly zero there, gradients included) and
``dw_dh(r, h, dim)`` is the derivative with respect to h at fixed r (used by the
adaptive-h solve and the grad-h correction). ``support`` is the support radius in
units of h. All functions take arrays of any shape (``r`` and ``h`` broadcast), are
pure and jit/vmap-able. Given host values only (numpy arrays and numbers) they compute in
numpy, with no program to compile (the initial h solve and the lattice sums of the set-up
run there); anything else (jax arrays, tracers) goes through ``jax.numpy``.

The kernels are written as ``W = sigma_d / h^d f(q)`` with ``q = r / h``:

- ``M4``: Monaghan's cubic spline, support 2h.
- ``M6``: the quintic spline, support 3h.
- ``WendlandC2``: the Wendland C2 function, support 2h (the 1-D variant in 1-D).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array


def _xp(x):
    """numpy for a host value (a numpy array or a number), else ``jax.numpy``."""
    return jnp if isinstance(x, (jax.Array, jax.core.Tracer)) else np


def _clip0(x):
    """``max(x, 0)``, as ``jnp.clip(x, 0.0)`` gives it (and numpy's clip on the host)."""
    return _xp(x).clip(x, 0.0, None)


def _safe_div(num: Array, den: Array, limit: Array | float) -> Array:
    """num / den with the value ``limit`` where den == 0, NaN-free in gradients too."""
    xp = _xp(den)
    ok = den > 0
    safe = xp.where(ok, den, 1.0)
    return xp.where(ok, num / safe, limit)


@dataclass(frozen=True)
class Kernel:
    """Base class: subclasses define ``support``, ``sigma``, ``_f``, ``_df``, ``_df_over_q``."""

    name: str = "base"
    support: float = 2.0

    def sigma(self, dim: int) -> float:
        raise NotImplementedError

    def _f(self, q: Array, dim: int) -> Array:
        raise NotImplementedError

    def _df(self, q: Array, dim: int) -> Array:
        """df/dq."""
        raise NotImplementedError

    def _df_over_q(self, q: Array, dim: int) -> Array:
        """(1/q) df/dq, finite at q = 0."""
        raise NotImplementedError

    def w(self, r: Array, h: Array, dim: int) -> Array:
        """Kernel value W(r, h) in ``dim`` dimensions. [shape of r, h broadcast]."""
        q = r / h
        return self.sigma(dim) / h**dim * self._f(q, dim)

    def dw_dr_over_r(self, r: Array, h: Array, dim: int) -> Array:
        """(1/r) dW/dr; multiply by r_ab for grad_a W. Finite (and zero-gradient safe) at r=0."""
        q = r / h
        return self.sigma(dim) / h ** (dim + 2) * self._df_over_q(q, dim)

    def dw_dr(self, r: Array, h: Array, dim: int) -> Array:
        """dW/dr."""
        q = r / h
        return self.sigma(dim) / h ** (dim + 1) * self._df(q, dim)

    def w_and_dw_dh(self, r: Array, h: Array, dim: int) -> tuple[Array, Array]:
        """``(W, dW/dh)`` from one evaluation of f and f' (the host's h solve; equal to
        :meth:`w` and :meth:`dw_dh` to round-off)."""
        q = r / h
        scale = self.sigma(dim) / h**dim
        f = self._f(q, dim)
        return scale * f, -scale / h * (dim * f + q * self._df(q, dim))

    def dw_dh(self, r: Array, h: Array, dim: int) -> Array:
        """dW/dh at fixed r: -(sigma/h^(d+1)) (d f(q) + q f'(q))."""
        q = r / h
        return -self.sigma(dim) / h ** (dim + 1) * (dim * self._f(q, dim) + q * self._df(q, dim))


@dataclass(frozen=True)
class M4(Kernel):
    """Monaghan M4 cubic spline (SPEC.md section 1)."""

    name: str = "m4"
    support: float = 2.0

    def sigma(self, dim: int) -> float:
        return {1: 2.0 / 3.0, 2: 10.0 / (7.0 * math.pi), 3: 1.0 / math.pi}[dim]

    def _f(self, q, dim):
        inner = 1.0 - 1.5 * q**2 + 0.75 * q**3
        outer = 0.25 * _clip0(2.0 - q) ** 3
        return _xp(q).where(q < 1.0, inner, outer)

    def _df(self, q, dim):
        inner = -3.0 * q + 2.25 * q**2
        outer = -0.75 * _clip0(2.0 - q) ** 2
        return _xp(q).where(q < 1.0, inner, outer)

    def _df_over_q(self, q, dim):
        inner = -3.0 + 2.25 * q
        outer = -0.75 * _safe_div(_clip0(2.0 - q) ** 2, q, 0.0)
        return _xp(q).where(q < 1.0, inner, outer)


@dataclass(frozen=True)
class M6(Kernel):
    """Quintic M6 spline, support 3h: f = (3-q)^5 - 6(2-q)^5 + 15(1-q)^5 (truncated)."""

    name: str = "m6"
    support: float = 3.0

    def sigma(self, dim: int) -> float:
        return {1: 1.0 / 120.0, 2: 7.0 / (478.0 * math.pi), 3: 1.0 / (120.0 * math.pi)}[dim]

    def _f(self, q, dim):
        a, b, c = (_clip0(s - q) for s in (3.0, 2.0, 1.0))
        return a**5 - 6.0 * b**5 + 15.0 * c**5

    def _df(self, q, dim):
        a, b, c = (_clip0(s - q) for s in (3.0, 2.0, 1.0))
        return -5.0 * a**4 + 30.0 * b**4 - 75.0 * c**4

    def _df_over_q(self, q, dim):
        # f'(q) = -120 q + O(q^3) near 0 (f''(0) = -120); the polynomial form keeps
        # q < 1 free of cancellation, the outer pieces have q >= 1.
        inner = -120.0 + 120.0 * q**2 - 50.0 * q**3  # exact f'(q)/q for q < 1
        outer = _safe_div(self._df(q, dim), q, -120.0)
        return _xp(q).where(q < 1.0, inner, outer)


@dataclass(frozen=True)
class WendlandC2(Kernel):
    """Wendland C2, support 2h: (1-q/2)^4 (1+2q) in 2-D/3-D, (1-q/2)^3 (1+3q/2) in 1-D."""

    name: str = "wendland_c2"
    support: float = 2.0

    def sigma(self, dim: int) -> float:
        return {1: 5.0 / 8.0, 2: 7.0 / (4.0 * math.pi), 3: 21.0 / (16.0 * math.pi)}[dim]

    def _f(self, q, dim):
        s = _clip0(1.0 - 0.5 * q)
        if dim == 1:
            return s**3 * (1.0 + 1.5 * q)
        return s**4 * (1.0 + 2.0 * q)

    def _df(self, q, dim):
        s = _clip0(1.0 - 0.5 * q)
        if dim == 1:
            return -3.0 * q * s**2
        return -5.0 * q * s**3

    def _df_over_q(self, q, dim):
        s = _clip0(1.0 - 0.5 * q)
        if dim == 1:
            return -3.0 * s**2
        return -5.0 * s**3


KERNELS: dict[str, Kernel] = {k.name: k for k in (M4(), M6(), WendlandC2())}


def get_kernel(name: str) -> Kernel:
    """Look up a kernel by name ("m4", "m6", "wendland_c2")."""
    try:
        return KERNELS[name]
    except KeyError:
        raise ValueError(f"unknown kernel {name!r}; choose one of {sorted(KERNELS)}") from None
