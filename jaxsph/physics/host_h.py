"""The initial smoothing-length solve on the host (numpy), for small systems.

A scene's h is only a guess, and :func:`jaxsph.prepare` solves it to ``h_tol`` before the
first list is sized. On the device that solve is a program of its own, which a cold process
compiles before anything runs (Sod: 0.7 s of its 7 s), and its list is sized at the guessed
h, so a second list is allocated at the solved one. Here the same Newton iteration
(:func:`~jaxsph.physics.density.newton_step`) runs in numpy over the pairs a host search
finds (:func:`jaxsph.neighbors._host_pairs`, with the mirror ghosts of reflecting walls):
nothing compiles, and one list is allocated, at the solved h.

The sums are those of :func:`jaxsph.physics.density.solve_smoothing_length` (own-h, the
particle itself included, the ghosts of :mod:`jaxsph.pairs` beside walls), summed in
another order: the solved h agrees with the device's to round-off, not bit for bit.

:data:`HOST_PAIRS` bounds the systems solved here: numpy's pass over the pairs costs several
times the compiled one's, so that large systems keep the device's solve. Measured on this
project's 2-core machine (``prepare`` in one process, the guess 1.3x the solved h; the
device's time with its program compiled, and with it already in memory):

========================  ===========  ==========  ======================
system                    pairs (est)  host        device: cold / loaded
========================  ===========  ==========  ======================
1-D line, 1000            6.6e3        0.009 s     0.44 s / 0.010 s
2-D lattice, 32^2         2.5e4        0.06 s      0.52 s / 0.035 s
2-D lattice, 64^2         9.9e4        0.23 s      0.76 s / 0.13 s
3-D lattice, 16^3         3.7e5        1.08 s      1.31 s / 0.66 s
========================  ===========  ==========  ======================
"""

from __future__ import annotations

import math

import numpy as np

from ..boundary import wall_images
from ..neighbors import _host_displacement, _host_pairs, _host_wrap
from ..state import Physics
from .density import newton_step, target_density

# Systems with up to about this many pairs within the listing reach are solved on the host
# (the table above: there a warm process loses at most about 0.1 s, a cold one gains 0.5 s).
HOST_PAIRS = 150_000


def expected_pairs(physics: Physics, n: int, reach_over_h: float) -> float:
    """About how many pairs a lattice of ``n`` particles with ``h = eta_h dx`` has within
    ``reach_over_h * h`` of each (a ball of that radius in units of the spacing)."""
    d = physics.dim
    ball = math.pi ** (d / 2) / math.gamma(d / 2 + 1)
    return n * ball * (reach_over_h * float(physics.eta_h)) ** d


def _rows(physics: Physics, pos: np.ndarray, mass: np.ndarray, reach: np.ndarray):
    """``(a, r, m_b)``: every neighbour b and mirror ghost of a within ``reach[a]`` of a."""
    n = pos.shape[0]
    a, b = _host_pairs(physics, pos, reach)
    r = np.sqrt(np.sum(_host_displacement(physics, pos, a, b) ** 2, axis=1))
    keep = r < reach[a]
    rows, dist, mb = [a[keep]], [r[keep]], [mass[b[keep]]]
    images = wall_images(physics.boundary, physics.box)
    if images:
        # Every ghost within a's support is the ghost of a listed neighbour or of a itself
        # (see jaxsph.pairs): the pairs and the particles themselves, mirrored.
        ga = np.concatenate([a, np.arange(n, dtype=a.dtype)])
        gb = np.concatenate([b, np.arange(n, dtype=b.dtype)])
        for image in images:
            xb = pos[gb].copy()
            for w in image:
                xb[:, w.axis] = 2.0 * w.plane - xb[:, w.axis]
            r = np.sqrt(np.sum(_host_wrap(physics, pos[ga] - xb) ** 2, axis=1))
            keep = r < reach[ga]
            rows.append(ga[keep])
            dist.append(r[keep])
            mb.append(mass[gb[keep]])
    return np.concatenate(rows), np.concatenate(dist), np.concatenate(mb)


def solve_h_host(physics: Physics, position, mass, h0, reach_over_h: float,
                 iterations: int = 50, rebuilds: int = 20) -> tuple[np.ndarray, float]:
    """``(h, residual)``: the own-h solve ``rho_sum(h_a) = m_a (eta_h / h_a)^d`` from ``h0``,
    in float64 on the host, and its max relative residual.

    The pairs are found within ``reach_over_h * h`` (the list's reach) and found again
    wherever a Newton step takes a particle's support past them. The Newton steps stop
    when no h moves by more than a relative 1e-13 (or after ``iterations``).

    Raises:
        ValueError: the solve needed more than ``rebuilds`` searches.
    """
    kernel, dim = physics.kernel_obj, physics.dim
    pos = np.asarray(position, np.float64)
    mass = np.asarray(mass, np.float64)
    h = np.asarray(h0, np.float64).copy()
    n = h.size
    zero = np.zeros(n)

    def sums(h, a, r, mb):
        w0, dw0 = kernel.w_and_dw_dh(zero, h, dim)
        w, dw = kernel.w_and_dw_dh(r, h[a], dim)
        return (mass * w0 + np.bincount(a, mb * w, n),
                mass * dw0 + np.bincount(a, mb * dw, n))

    for _ in range(rebuilds):
        reach = reach_over_h * h
        a, r, mb = _rows(physics, pos, mass, reach)
        inside = True
        for _ in range(iterations):
            h_new = newton_step(h, *sums(h, a, r, mb), mass, physics, np)
            moved = float(np.max(np.abs(h_new - h) / h))
            h = h_new
            if np.any(kernel.support * h > reach):
                inside = False  # some support reaches past the pairs found: search again
                break
            if moved <= 1e-13:
                break
        if inside:
            rho, _ = sums(h, a, r, mb)
            target = target_density(h, mass, physics)
            return h, float(np.max(np.abs(rho - target) / rho))
    raise ValueError(f"the initial smoothing-length solve needed more than {rebuilds} "
                     f"neighbour searches (h keeps growing: check masses and positions)")
