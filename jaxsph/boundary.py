"""Boundaries per axis (SPEC.md section 8): periodic, reflecting walls, open (vacuum).

A boundary specification gives each axis either ``"periodic"`` or a pair ``(lo, hi)`` of
``"wall"`` / ``"open"``; the shorthands ``"walls"`` and ``"open"`` mean the same kind on both
sides. It is normalised to a tuple of pairs (``("periodic", "periodic")`` for a periodic
axis), so that :class:`~jaxsph.state.Physics` stays hashable.

Geometry in the box frame, axis k with side ``L = box[k]``:

- periodic: positions live in ``[0, L)``; displacements take the minimum image
  (``jax_md.space.periodic_displacement``).
- wall: a reflecting plane at ``x = 0`` (lo) or ``x = L`` (hi). Particles stay on the inner
  side; mirror ghosts (see :mod:`jaxsph.pairs`) supply the wall's pressure.
- open: nothing beyond the particles (vacuum); positions are unbounded on that side.

The displacement and shift built here act on arrays of any leading shape ``[..., dim]``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np
from jax import Array

from ._host import device_array
from ._jaxmd import space

SIDE_KINDS = ("wall", "open")
AXIS_ALIASES = {"periodic": ("periodic", "periodic"), "walls": ("wall", "wall"),
                "wall": ("wall", "wall"), "open": ("open", "open")}

Boundary = tuple[tuple[str, str], ...]


def normalize_boundary(spec, dim: int) -> Boundary:
    """The boundary ``spec`` as one ``(lo, hi)`` pair per axis; ValueError if malformed.

    ``spec`` may be None (periodic everywhere), one string for every axis
    (``"periodic"``, ``"walls"``, ``"open"``), or a sequence with one entry per axis, each a
    string or a ``(lo, hi)`` pair of ``"wall"`` / ``"open"``.
    """
    if spec is None:
        return (("periodic", "periodic"),) * dim
    if isinstance(spec, str):
        spec = (spec,) * dim
    spec = tuple(spec)
    if len(spec) != dim:
        raise ValueError(f"boundary has {len(spec)} entries but dim = {dim}: {spec!r}")
    out = []
    for axis, entry in enumerate(spec):
        if isinstance(entry, str):
            key = entry.strip().lower()
            if key not in AXIS_ALIASES:
                raise ValueError(f"boundary of axis {axis} must be one of "
                                 f"{sorted(AXIS_ALIASES)} or a (lo, hi) pair of 'wall'/'open', "
                                 f"got {entry!r}")
            out.append(AXIS_ALIASES[key])
            continue
        pair = tuple(str(s).strip().lower() for s in entry)
        if pair == ("periodic", "periodic"):
            out.append(pair)
            continue
        if len(pair) != 2 or any(s not in SIDE_KINDS for s in pair):
            raise ValueError(f"boundary of axis {axis} as a pair must be (lo, hi) with each of "
                             f"{SIDE_KINDS}, got {entry!r}")
        out.append(pair)
    return tuple(out)


def periodic_axes(boundary: Boundary) -> tuple[bool, ...]:
    return tuple(b[0] == "periodic" for b in boundary)


@dataclass(frozen=True)
class Wall:
    """A reflecting plane: ``axis``, ``side`` (0 = lo at x = 0, 1 = hi at x = L), ``plane``."""

    axis: int
    side: int
    plane: float


def walls_of(boundary: Boundary, box: Sequence[float]) -> tuple[Wall, ...]:
    out = []
    for axis, pair in enumerate(boundary):
        for side, kind in enumerate(pair):
            if kind == "wall":
                out.append(Wall(axis, side, 0.0 if side == 0 else float(box[axis])))
    return tuple(out)


def wall_images(boundary: Boundary, box: Sequence[float]) -> tuple[tuple[Wall, ...], ...]:
    """Every mirror image: each non-empty choice of at most one wall per axis.

    One wall gives the plain mirror ghost; two (three) walls on different axes give the
    corner (edge) ghosts, the images reflected in each of them.
    """
    per_axis = []
    for axis in range(len(boundary)):
        ws = [w for w in walls_of(boundary, box) if w.axis == axis]
        per_axis.append([None] + ws)
    images = []
    for combo in np.ndindex(*[len(c) for c in per_axis]):
        chosen = tuple(per_axis[a][i] for a, i in enumerate(combo) if i > 0)
        if chosen:
            images.append(chosen)
    return tuple(images)


def _like(v: Array, x: Array) -> Array:
    """``v [dim]`` shaped to broadcast against ``x [..., dim]`` under strict rank promotion."""
    return jnp.reshape(v, (1,) * (x.ndim - 1) + (-1,))


def make_displacement(box: Sequence[float], boundary: Boundary, dtype) -> Callable:
    """``displacement(r_a [..., dim], r_b [..., dim]) -> r_a - r_b`` (minimum image where periodic).

    Uses ``jax_md.space.periodic_displacement`` on the periodic axes; open and wall axes take
    the plain difference.
    """
    side = device_array(box, dtype)
    per = periodic_axes(boundary)
    mask = device_array(per)

    def displacement(ra: Array, rb: Array) -> Array:
        d = ra - rb
        if not any(per):
            return d
        wrapped = space.periodic_displacement(_like(side, d), d)
        return wrapped if all(per) else jnp.where(_like(mask, d), wrapped, d)

    return displacement


def make_shift(box: Sequence[float], boundary: Boundary, dtype) -> Callable:
    """``shift(R [n, dim], dR [n, dim])``: move and wrap the periodic axes back into ``[0, L)``."""
    side = device_array(box, dtype)
    per = periodic_axes(boundary)
    mask = device_array(per)

    def shift(position: Array, dr: Array) -> Array:
        moved = position + dr
        if not any(per):
            return moved
        wrapped = jnp.mod(moved, _like(side, moved))
        return wrapped if all(per) else jnp.where(_like(mask, moved), wrapped, moved)

    return shift


def outside_walls(position: Array, box: Sequence[float], boundary: Boundary) -> Array:
    """``[n]`` True where a particle is beyond a wall plane (it crossed the wall)."""
    bad = jnp.zeros(position.shape[0], bool)
    for w in walls_of(boundary, box):
        x = position[:, w.axis]
        bad = bad | ((x < w.plane) if w.side == 0 else (x > w.plane))
    return bad


def check_positions(pos: np.ndarray, box: Sequence[float], boundary: Boundary,
                    where: str = "particles") -> None:
    """Host check that every position is admissible for its axis's boundary (ValueError)."""
    for k, (lo, hi) in enumerate(boundary):
        x = pos[:, k]
        if lo == "periodic":
            bad = (x < 0) | (x >= box[k])
            rule = f"[0, {box[k]})"
        else:
            bad = np.zeros(x.shape, bool)
            if lo == "wall":
                bad |= x < 0
            if hi == "wall":
                bad |= x > box[k]
            rule = {("wall", "wall"): f"[0, {box[k]}] (walls)",
                    ("wall", "open"): "[0, inf) (wall at 0)",
                    ("open", "wall"): f"(-inf, {box[k]}] (wall at {box[k]})",
                    ("open", "open"): "(-inf, inf)"}[(lo, hi)]
        if bad.any():
            i = int(np.argmax(bad))
            raise ValueError(f"{where}: particle {i} is outside the box: position[{k}] = "
                             f"{x[i]} not in {rule}")
