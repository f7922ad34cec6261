"""The stability map: the extreme cases of issue 8 and what each one does.

Every case is a 1-D run of a registered scene (shock tubes of :mod:`jaxsph.scenes.sod`, with
its exact Riemann reference, and the periodic sound wave for long runs). :func:`run_case`
runs one in float64 or float32 and returns its *outcome*: either it ran to the end, with its
relative L1 errors against the exact solution and its conservation, or it stopped with the
driver's cause (``nonfinite``, ``negative_energy``, ``dt_collapse``, ``penetration``,
``h_solve``, ...) and the step it stopped at. ``tests/test_extremes.py`` runs the fast cases
and holds each to the bounds stated in :data:`BOUNDS`; ``benchmarks/stability_map.py`` runs
them all and draws the map.

Families (each a sweep of one number):

- ``pressure``: Sod's densities (1, 0.125) at rest, pressure ratio ``p_L / p_R`` of 1e2 to
  1e10 (``p_L = 1``).
- ``collide`` / ``recede``: equal states (rho = p = 1, c = 1.18) meeting (``v_L = +M c``,
  ``v_R = -M c``) or parting at Mach 10, 100 and 1000. The mirrored box holds the opposite
  interface too, outside the compared region. The parting streams run to a quarter of the
  reference's time, while gas is still left in the region.
- ``contact``: a contact at rest, equal pressure (1), density ratio 1e2 to 1e4, equal spacing
  (the masses differ by the ratio), compared with the exact (unchanging) state at t = 0.05.
- ``near_vacuum``: parting streams at a fraction ``f`` of the vacuum limit ``u_R - u_L = 2 (c_L
  + c_R) / (gamma - 1)``; ``f >= 1`` opens a vacuum between them (Toro 4.6.3). Like the
  parting streams they run to a quarter of the reference's time, while gas is left in the
  region.
- ``cold``: colliding streams (``v = +-1``) of nearly cold gas, ``e / (v^2/2)`` from 1e-2 to
  1e-10 (Mach up to 2e5).
- ``cfl``: Sod with the Courant factor ``C`` (and the force factor ``0.25/0.3 C``) from 0.05
  to past the stable limit.
- ``long``: 10^5 fixed steps (the Courant step of the undisturbed gas at ``C``) of an inviscid
  sound wave (amplitude 1e-4, 64 particles, 1-D), with the energy drift; no L1 error is
  taken (over 500 periods the wave's phase error dominates any comparison).

The relative L1 errors are ``mean |q - q_ref| / mean |q_ref|`` over the particles in the
scene's region (``v``: over the largest |v_ref|, or the largest sound speed if the gas is at
rest).
"""

from __future__ import annotations

import math
import time as _time
from dataclasses import dataclass, field

import numpy as np

from .driver import SimulationError
from .io.hdf5 import check_finite
from .scenes import make_scene

GAMMA = 1.4
C_UNIT = math.sqrt(GAMMA)  # sound speed of rho = p = 1
VACUUM_LIMIT = 4.0 * C_UNIT / (GAMMA - 1.0)  # u_R - u_L that opens a vacuum (equal states)
LONG_STEPS = 100_000


@dataclass(frozen=True)
class Case:
    """One case of the map: ``scene`` with ``values`` (scene parameters, physics options and
    run options, as for :func:`jaxsph.run`), run to ``t_end`` (None: ``t_fraction`` of the
    time its reference holds in the region, capped at the scene's end time)."""

    family: str
    label: str  # the swept number, as printed
    x: float  # the swept number, for the map's axis
    scene: str = "sod"
    values: dict = field(default_factory=dict)
    t_end: float | None = None
    reference: str = "tube"  # "tube" (valid until waves meet), "static" (holds for ever), None
    t_fraction: float = 0.8  # of the time the reference holds, where t_end is None
    fast: bool = False  # in the default test run

    @property
    def name(self) -> str:
        return f"{self.family} {self.label}"


def _tube(**kw):
    return dict(rho_left=1.0, v_left=0.0, p_left=1.0, rho_right=1.0, v_right=0.0,
                p_right=1.0) | kw


def cases() -> list[Case]:
    """Every case of the map, in the order of the table."""
    out = []
    for k, r in enumerate((1e2, 1e4, 1e6, 1e8, 1e10)):
        out.append(Case("pressure", f"1e{round(math.log10(r))}", r,
                        values=_tube(rho_right=0.125, p_right=1.0 / r), fast=k in (0, 4)))
    for m in (10, 100, 1000):
        out.append(Case("collide", f"M{m}", m, values=_tube(v_left=m * C_UNIT,
                                                            v_right=-m * C_UNIT),
                        fast=m == 1000))
    for m in (10, 100, 1000):
        out.append(Case("recede", f"M{m}", m, values=_tube(v_left=-m * C_UNIT,
                                                           v_right=m * C_UNIT),
                        t_fraction=0.25, fast=m == 1000))
    for r in (1e2, 1e3, 1e4):
        out.append(Case("contact", f"1e{round(math.log10(r))}", r,
                        values=_tube(rho_right=1.0 / r, spacing="equal_spacing"), t_end=0.05,
                        reference="static", fast=r == 1e4))
    for f in (0.5, 0.9, 0.99, 1.0, 1.5):
        u = 0.5 * f * VACUUM_LIMIT
        out.append(Case("near_vacuum", f"{f:g}", f, values=_tube(v_left=-u, v_right=u),
                        t_fraction=0.25, fast=f == 0.99))
    for r in (1e-2, 1e-4, 1e-6, 1e-8, 1e-10):
        p = (GAMMA - 1.0) * r * 0.5
        out.append(Case("cold", f"{r:.0e}", r, values=_tube(v_left=1.0, v_right=-1.0,
                                                            p_left=p, p_right=p),
                        t_end=0.2, fast=r == 1e-10))
    for c in (0.05, 0.1, 0.2, 0.3, 0.5, 0.8, 1.0, 1.2, 1.5, 2.0):
        out.append(Case("cfl", f"{c:g}", c, values={"cfl": c, "force_cfl": c * 0.25 / 0.3},
                        t_end=0.2, fast=c in (1.0, 2.0)))
    for label, kernel, c in (("M4 C=0.3", "m4", 0.3), ("M4 C=0.15", "m4", 0.15),
                             ("M6 C=0.3", "m6", 0.3)):
        dt = c * 1.2 / 64  # the Courant step of the wave's gas (c = 1, h = 1.2 dx)
        out.append(Case("long", label, c, scene="sound_wave",
                        values={"n": 64, "amplitude": 1e-4, "kernel": kernel, "fixed_dt": dt,
                                "chunk_steps": 2000},
                        t_end=LONG_STEPS * dt, reference=None))
    return out


def find(name: str) -> Case:
    """The case called ``name`` (``"family label"``)."""
    for c in cases():
        if c.name == name:
            return c
    raise ValueError(f"no stability case {name!r}; the cases are "
                     f"{', '.join(c.name for c in cases())}")


def _relative_l1(frame: dict, ref: dict, sel: np.ndarray) -> dict:
    rho, p = frame["density"][sel], frame["pressure"][sel]
    v = np.asarray(frame["velocity"])[sel, 0]
    r_rho, r_p, r_v = ref["rho"][sel], ref["p"][sel], ref["v"][sel]
    c_ref = np.sqrt(GAMMA * r_p / np.maximum(r_rho, 1e-300))
    v_scale = max(float(np.max(np.abs(r_v))), float(np.max(c_ref)))
    return {"rho": float(np.mean(np.abs(rho - r_rho)) / np.mean(np.abs(r_rho))),
            "P": float(np.mean(np.abs(p - r_p)) / np.mean(np.abs(r_p))),
            "v": float(np.mean(np.abs(v - r_v)) / v_scale)}


def run_case(case: Case, precision: str = "f64", n: int = 400, **options) -> dict:
    """Run ``case`` at ``n`` particles in the tube (the long runs keep their own ``n``),
    with extra physics ``options``; return its outcome (JSON-ready).

    The outcome has ``outcome`` ("ran" or "stopped"), ``cause`` and ``message`` (stopped),
    ``steps``, ``t`` (reached) and ``t_end``, ``l1`` (relative, see the module docstring;
    None without a reference), ``energy`` (largest relative change of the total over the
    saved frames), ``momentum`` (relative to the largest sum of m |v|), ``finite`` (every
    saved frame is finite), ``warnings`` (the run's own) and ``wall_s``.
    """
    from .api import _split_options, run

    values = dict(case.values) | options
    if case.scene == "sod":
        values.setdefault("n", n)
    _, scene_keys = _split_options(dict(values))
    scene = make_scene(case.scene, **scene_keys)
    t_end = case.t_end
    if t_end is None and case.scene == "sod":
        t_end = min(scene.t_end, case.t_fraction * scene.valid_until)
    out = {"case": case.name, "family": case.family, "label": case.label, "x": case.x,
           "precision": precision, "options": dict(options),
           "t_end": t_end if t_end is not None else scene.t_end, "l1": None,
           "warnings": []}
    t0 = _time.perf_counter()
    try:
        res = run(case.scene, precision=precision, t_end=t_end, **values)
    except SimulationError as err:
        out |= {"outcome": "stopped", "cause": err.cause, "message": str(err),
                "steps": int(err.step), "t": float(err.last_good.time),
                "finite": all(_finite(f) for f in err.frames) and _finite_state(err),
                "energy": None, "momentum": None,
                "wall_s": _time.perf_counter() - t0}
        return out
    frame = res.frames[-1]
    cons = res.summary["conservation"]
    out |= {"outcome": "ran", "cause": None, "message": None, "steps": res.summary["steps"],
            "t": float(frame["time"]), "finite": all(_finite(f) for f in res.frames),
            "energy": cons["energy"]["max_relative_change"],
            "momentum": cons["momentum"]["relative_change"],
            "warnings": list(res.summary.get("warnings", [])),
            "wall_s": _time.perf_counter() - t0}
    if case.reference is not None:
        x = np.asarray(frame["position"])
        ref = scene.reference(x, frame["time"])
        sel = (x[:, 0] >= scene.region[0]) & (x[:, 0] <= scene.region[1])
        out["l1"] = _relative_l1(frame, ref, sel) if sel.any() else None
        out["particles_in_region"] = int(sel.sum())
    return out


def _finite(frame: dict) -> bool:
    try:
        check_finite(frame, "a frame")
    except ValueError:
        return False
    return True


def _finite_state(err: SimulationError) -> bool:
    import jax

    return all(bool(np.all(np.isfinite(np.asarray(leaf))))
               for leaf in jax.tree.leaves(err.last_good.particles))


# The bounds each case is held to (tests/test_extremes.py) when it runs to the end:
# relative L1(rho), the energy's largest relative change, and the momentum's (f64 / f32).
BOUNDS = {
    "pressure": {"rho": 0.02, "energy": 1e-5},
    "collide": {"rho": 0.02, "energy": 3e-4},
    "recede": {"rho": 0.02, "energy": 3e-4},
    # A contact at rest: its momentum scale, sum m |v|, is the start-up noise's.
    "contact": {"rho": 0.01, "energy": 3e-5, "momentum": {"f64": 1e-12, "f32": 1e-4}},
    "near_vacuum": {"rho": 0.02, "energy": 3e-4},
    "cold": {"rho": 0.02, "energy": 3e-4},
    "cfl": {"rho": 0.01, "energy": 1e-4},
    # The wave's momentum scale, sum m |v|, is 1e-4 of its sound speed's: round-off over
    # 10^5 steps is larger relative to it.
    "long": {"energy": 1e-4, "momentum": {"f64": 1e-10, "f32": 1e-2}},
}
MOMENTUM = {"f64": 1e-13, "f32": 1e-5}  # where a family states none


def momentum_bound(family: str, precision: str) -> float:
    return BOUNDS[family].get("momentum", MOMENTUM)[precision]
