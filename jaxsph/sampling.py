"""The members of an ensemble: which values of the varied keys each one takes.

A varied key is written ``KEY=LO:HI`` (a range), ``KEY=LO:HI:N`` (a range of N grid
points) or ``KEY=V1,V2,...`` (the values themselves). Three ways to sample them:

- ``grid``: every combination of the keys' grid points (``itertools.product`` order, the
  last key fastest). Each range needs its point count, or the members are spread evenly:
  ``M`` members over ``K`` keys give ``M**(1/K)`` points per key, which must be a whole
  number.
- ``uniform``: each member draws each key uniformly in its range (seeded).
- ``lhs``: a Latin hypercube (seeded): each key's range is cut into ``M`` equal strata,
  every stratum holds exactly one member (at a uniform point inside it), and the strata of
  the keys are paired by independent random permutations.

Value lists (``V1,V2,...``) are only for ``grid``.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

SAMPLINGS = ("grid", "uniform", "lhs")


@dataclass(frozen=True)
class Vary:
    """One varied key: a range ``lo..hi`` (with ``points`` grid points, or None) or an
    explicit tuple of ``values``."""

    key: str
    lo: float | None = None
    hi: float | None = None
    points: int | None = None
    values: tuple | None = None

    def grid(self, count: int) -> list[float]:
        if self.values is not None:
            return list(self.values)
        return np.linspace(self.lo, self.hi, count).tolist()


def _number(key: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"--vary {key}: {text!r} is not a number") from None
    if not np.isfinite(value):
        raise ValueError(f"--vary {key}: {text!r} is not finite")
    return value


def parse_vary(spec: str | tuple | Vary, key: str | None = None) -> Vary:
    """A :class:`Vary` from ``"KEY=LO:HI[:N]"``, ``"KEY=V1,V2"``, or (with ``key``) from a
    ``(lo, hi)`` tuple, a ``(lo, hi, n)`` tuple or a list of values."""
    if isinstance(spec, Vary):
        return spec
    if key is None:
        if not isinstance(spec, str) or "=" not in spec:
            raise ValueError(f"--vary expects KEY=LO:HI, KEY=LO:HI:N or KEY=V1,V2,..., "
                             f"got {spec!r}")
        key, text = (s.strip() for s in spec.split("=", 1))
        key = key.replace("-", "_")
        if not key:
            raise ValueError(f"--vary expects KEY=LO:HI, got {spec!r}")
        if ":" in text:
            parts = text.split(":")
            if len(parts) not in (2, 3):
                raise ValueError(f"--vary {key}: expected LO:HI or LO:HI:N, got {text!r}")
            lo, hi = _number(key, parts[0]), _number(key, parts[1])
            points = None
            if len(parts) == 3:
                points = int(_number(key, parts[2]))
            return _checked(Vary(key, lo, hi, points))
        values = tuple(_number(key, t) for t in text.split(",") if t.strip())
        return _checked(Vary(key, values=values))
    if isinstance(spec, tuple) and len(spec) in (2, 3):
        lo, hi = float(spec[0]), float(spec[1])
        points = int(spec[2]) if len(spec) == 3 else None
        return _checked(Vary(key, lo, hi, points))
    values = tuple(float(v) for v in np.atleast_1d(spec))
    return _checked(Vary(key, values=values))


def _checked(v: Vary) -> Vary:
    if v.values is not None:
        if not v.values:
            raise ValueError(f"--vary {v.key}: no values given")
        return v
    if not v.hi > v.lo:
        raise ValueError(f"--vary {v.key}: the range {v.lo:g}:{v.hi:g} must have LO < HI")
    if v.points is not None and v.points < 1:
        raise ValueError(f"--vary {v.key}: the point count must be >= 1, got {v.points}")
    return v


def sample_members(vary: list[Vary], members: int | None, sampling: str = "grid",
                   seed: int = 0) -> list[dict[str, float]]:
    """Each member's values of the varied keys (a list of dicts, one per member).

    ``members`` may be None for ``grid`` with every key's points given (their product).
    """
    if sampling not in SAMPLINGS:
        raise ValueError(f"sampling must be one of {', '.join(SAMPLINGS)}, got {sampling!r}")
    keys = [v.key for v in vary]
    dup = sorted({k for k in keys if keys.count(k) > 1})
    if dup:
        raise ValueError(f"--vary names {', '.join(dup)} more than once")
    if members is not None and members < 1:
        raise ValueError(f"members must be >= 1, got {members}")
    if not vary:
        if members is None:
            raise ValueError("give the number of members (nothing is varied)")
        return [{} for _ in range(members)]
    if sampling == "grid":
        counts = [len(v.values) if v.values is not None else v.points for v in vary]
        if all(c is not None for c in counts):
            total = int(np.prod(counts))
            if members is not None and members != total:
                raise ValueError(f"grid sampling: the keys' points give {total} members, but "
                                 f"members = {members}")
        else:
            if members is None:
                raise ValueError("grid sampling: give the number of members or each range's "
                                 "point count (KEY=LO:HI:N)")
            fixed = int(np.prod([c for c in counts if c is not None]))
            free = sum(c is None for c in counts)
            per = round((members / fixed) ** (1.0 / free))
            if fixed * per**free != members:
                raise ValueError(f"grid sampling: {members} members cannot be spread evenly "
                                 f"over {len(vary)} keys; give each range's point count "
                                 f"(KEY=LO:HI:N) or use --sampling uniform or lhs")
            counts = [c if c is not None else per for c in counts]
        axes = [v.grid(c) for v, c in zip(vary, counts, strict=True)]
        return [dict(zip(keys, combo, strict=True)) for combo in itertools.product(*axes)]
    lists = [v.key for v in vary if v.values is not None]
    if lists:
        raise ValueError(f"{sampling} sampling needs ranges (KEY=LO:HI), not value lists: "
                         f"{', '.join(lists)}")
    if members is None:
        raise ValueError(f"{sampling} sampling: give the number of members")
    lo = np.array([v.lo for v in vary])
    hi = np.array([v.hi for v in vary])
    rng = np.random.default_rng(seed)
    if sampling == "uniform":
        unit = rng.random((members, len(vary)))
    else:
        unit = np.stack([(rng.permutation(members) + rng.random(members)) / members
                         for _ in vary], axis=1)
    values = lo + (hi - lo) * unit
    return [dict(zip(keys, row.tolist(), strict=True)) for row in values]
