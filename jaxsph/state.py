"""State, differentiable parameters and static physics choices.

Three kinds of data flow through the engine (DESIGN.md):

- :class:`Particles`: the per-particle state, a pytree of arrays.
- :class:`Params`: the differentiable numbers (alpha, beta, gamma and the options'
  constants), a pytree of
  scalars. They are traced arguments, never constants baked into compiled code, so
  ``jax.grad`` with respect to them is a supported use.
- :class:`Physics`: the static, hashable choices (dimension, box, kernel,
  formulation, which terms exist). Changing one recompiles; terms that are switched
  off (``viscosity=None``) are not built at all.

Positions live in the box frame: ``[0, L)`` on periodic axes, ``[0, L]`` between walls,
unbounded on open sides (:mod:`jaxsph.boundary`); a scene's ``origin`` maps them to physical
coordinates for output.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jax import Array

from ._host import device_array
from .boundary import check_positions, normalize_boundary

FORMULATIONS = ("gradh", "averaged")
VISCOSITIES = ("monaghan", None)
SWITCHES = (None, "balsara", "mm97", "mm97_balsara", "cd10")
# The switches whose alpha is per particle, part of the particle state.
ALPHA_SWITCHES = ("mm97", "mm97_balsara", "cd10")
CONDUCTIVITIES = (None, "price2008", "velocity")
GRADIENTS = ("kernel", "iad")
EOS_CHOICES = ("ideal", "isothermal")
PAIR_KERNELS = ("xla", "native")


class Particles(eqx.Module):
    """Per-particle state.

    Attributes:
        position: ``[n, dim]`` in the box frame ``[0, L)``.
        velocity: ``[n, dim]``.
        internal_energy: ``[n]`` specific internal energy e.
        mass: ``[n]``.
        smoothing_length: ``[n]`` h (the current iterate for adaptive h).
        alpha: ``[n]`` the per-particle viscosity alpha_a of the Morris & Monaghan switch
            (``viscosity_switch="mm97"``) or of Cullen & Dehnen's (``"cd10"``), or None
            without one (where it is None, the first force evaluation sets it to
            ``params.alpha``, the ceiling, for mm97 and to ``params.alpha_min`` for cd10).
    """

    position: Array
    velocity: Array
    internal_energy: Array
    mass: Array
    smoothing_length: Array
    alpha: Array | None = None

    @property
    def n(self) -> int:
        return self.position.shape[0]

    @property
    def dim(self) -> int:
        return self.position.shape[1]

    def astype(self, dtype) -> Particles:
        return Particles(*(None if x is None else jnp.asarray(x, dtype) for x in (
            self.position, self.velocity, self.internal_energy, self.mass,
            self.smoothing_length, self.alpha)))


class Params(eqx.Module):
    """Differentiable scalars: Monaghan viscosity ``alpha``, ``beta``, adiabatic ``gamma`` and
    the artificial conductivity's ``alpha_u`` (used only where ``Physics.conductivity`` is
    set), and the Morris & Monaghan switch's floor ``alpha_min`` and decay constant ``sigma``
    (used only with ``viscosity_switch="mm97"`` or ``"cd10"``, whose ceiling is ``alpha``;
    cd10's alpha decays on ``tau_a = h_a / (sigma c_a)`` as mm97's does). The last three
    have defaults (1, 0.1, 0.1), so ``Params(alpha, beta, gamma)`` still builds."""

    alpha: Array
    beta: Array
    gamma: Array
    alpha_u: Array = 1.0
    alpha_min: Array = 0.1
    sigma: Array = 0.1

    @staticmethod
    def create(alpha: float = 1.0, beta: float = 2.0, gamma: float = 5.0 / 3.0,
               alpha_u: float = 1.0, alpha_min: float = 0.1, sigma: float = 0.1,
               dtype=jnp.float64) -> Params:
        return Params(*(device_array(x, dtype) for x in (alpha, beta, gamma, alpha_u,
                                                          alpha_min, sigma)))

    def astype(self, dtype) -> Params:
        return Params(*(jnp.asarray(getattr(self, k), dtype) for k in PARAM_NAMES))


PARAM_NAMES = tuple(f.name for f in dataclasses.fields(Params))  # in field order


@dataclass(frozen=True)
class Physics:
    """Static choices; hashable, so it can be a static argument of ``jax.jit``.

    Attributes:
        dim: spatial dimension, 1, 2 or 3.
        box: side lengths of the box, one per dimension (the period of a periodic axis,
            the distance between the walls of a walled one; for an open axis only a scale).
        boundary: per axis, "periodic" or a (lo, hi) pair of "wall"/"open"; a single string
            ("periodic", "walls", "open") applies to every axis. Normalised to pairs.
        kernel: "m4" (default), "m6" or "wendland_c2".
        formulation: "gradh" (Springel & Hernquist 2002 correction terms, the default
            for adaptive h, SPEC.md section 3) or "averaged" (the symmetrised kernel of
            SPEC.md sections 2-5, the user's seed formulation).
        adaptive_h: solve h_a = eta_h (m_a / rho_a)^(1/dim) with rho_a; otherwise h is fixed.
        eta_h: h in units of the local particle spacing for adaptive h.
        h_iterations: Newton iterations of the h-rho solve per force evaluation
            (warm-started from the last h, so a few suffice).
        h_tol: the relative residual |rho_sum - rho(h)| / rho the solve must reach; a
            run stops with an error if any particle misses it.
        viscosity: "monaghan" or None (not built).
        viscosity_switch: None, "balsara" (SPEC.md section 10: Pi_ab times the mean of
            f = |div v| / (|div v| + |curl v| + 1e-4 c / h), which turns the viscosity off in
            shear) or "mm97" (Morris & Monaghan 1997: a per-particle alpha_a, part of the
            particle state, with ``d alpha_a/dt = -(alpha_a - alpha_min) / tau_a +
            max(-div v_a, 0) (alpha - alpha_a)``, ``tau_a = h_a / (sigma c_a)``; the pair
            takes ``alpha_ab = (alpha_a + alpha_b)/2`` and ``beta_ab = (beta / alpha)
            alpha_ab``, that is 2 alpha_ab at the defaults), "mm97_balsara" (both: mm97's
            alpha_ab and Balsara's factor on each pair) or "cd10" (Cullen & Dehnen 2010,
            in the form Phantom uses, Price et al. 2018: the shock indicator is the rate
            at which the flow starts to converge, ``A_a = xi_a max(-d(div v_a)/dt, 0)``,
            with ``d(div v)/dt = div a - tr(grad v . grad v)`` from the last force
            evaluation's accelerations and the limiter ``xi_a = max(-div v_a, 0)^2 /
            (max(-div v_a, 0)^2 + |curl v_a|^2)``; ``alpha_loc = clip(10 h_a^2 A_a / c_a^2,
            alpha_min, alpha)``; a particle's alpha jumps up to alpha_loc at once and
            decays towards it on ``tau_a``; the pair terms as mm97's); not built unless
            asked for.
        gradient: how the pressure force and the compression work take their gradients:
            "kernel" (grad W, SPEC.md sections 4-5) or "iad" (the integral approach of
            Garcia-Senz et al. 2012 in its conservative form, Rosswog 2015: grad_a W_ab is
            replaced by ``C_a (r_b - r_a) W(r_ab, h_a)`` with the matrix
            ``C_a = [sum_b (m_b/rho_b) (r_b - r_a)(r_b - r_a)^T W(r_ab, h_a)]^-1``, which makes
            the gradient of a linear field exact on any particle arrangement); not built
            unless asked for.
        conductivity: None, "price2008" or "velocity": the artificial conductivity of
            Price (2008), ``de_a/dt += sum_b m_b alpha_u v_sig^u (e_a - e_b) / rhobar_ab
            F_ab`` (SPEC.md section 10), with ``v_sig^u = sqrt(|P_a - P_b| / rhobar_ab)``
            ("price2008": it acts at contacts, where the pressure is continuous and e is
            not, and vanishes where P is smooth) or ``|v_ab . rhat_ab|`` on approaching
            pairs ("velocity", after Wadsley et al. 2008: it acts where the gas converges,
            as in shocks, and not across a pressure gradient held in equilibrium, as under
            gravity). Not built unless asked for.
        eos: "ideal" (P = (gamma-1) rho e) or "isothermal" (P = c0^2 rho, c0^2 = (gamma-1) e).
        cfl: Courant factor C_cfl (SPEC.md section 7).
        force_cfl: the force-criterion factor C_f.
        precision: "f64" (reference) or "f32" (speed option); arrays are cast to it.
        pair_kernels: how CALCFORCE evaluates its passes over the pairs: "xla" (jax.numpy,
            compiled by XLA; every option) or "native" (compiled C++ loops called through
            XLA's foreign function interface, :mod:`jaxsph.native`; the default physics
            only: grad-h with adaptive h, the Monaghan viscosity or none, kernel gradients,
            no switch, no conductivity, periodic or open axes, no walls). The native
            passes skip the list's padded slots and the pairs outside both supports, and
            the list's small rows are built natively on jax-md's cell list (the same
            list). They agree with "xla" to round-off, and their reverse-mode derivatives
            are those of "xla" (a custom VJP). The C++ source compiles on first use (a
            C++ compiler is needed). Under ``vmap`` the members run one after another,
            so batched ensembles keep "xla".
        row_chunk: the passes over the real pairs run this many particles (rows) at a time
            where there are more and the list holds at least 2^20 slots
            (:class:`jaxsph.pairs.RowChunks`, :data:`jaxsph.pairs.CHUNK_SLOTS`; 0: all rows
            at once), and
            so does the list's build past 2^24 candidates. It bounds the memory a pass holds
            (what lets 10^6 particles run in 3-D), not the sums (the same to round-off).
    """

    dim: int
    box: tuple[float, ...]
    boundary: tuple = None
    kernel: str = "m4"
    formulation: str = "gradh"
    adaptive_h: bool = True
    eta_h: float = 1.2
    h_iterations: int = 3
    h_tol: float = 1e-8
    viscosity: str | None = "monaghan"
    viscosity_switch: str | None = None
    gradient: str = "kernel"
    conductivity: str | None = None
    eos: str = "ideal"
    cfl: float = 0.3
    force_cfl: float = 0.25
    precision: str = "f64"
    row_chunk: int = 4096
    pair_kernels: str = "xla"

    @property
    def alpha_switch(self) -> bool:
        """Whether the switch keeps a per-particle alpha in the particle state."""
        return self.viscosity_switch in ALPHA_SWITCHES

    def __post_init__(self):
        from .kernels import get_kernel

        if self.dim not in (1, 2, 3):
            raise ValueError(f"dim must be 1, 2 or 3, got {self.dim}")
        box = tuple(float(b) for b in self.box)
        object.__setattr__(self, "box", box)
        if len(box) != self.dim:
            raise ValueError(f"box has {len(box)} sides but dim = {self.dim}")
        if not all(np.isfinite(b) and b > 0 for b in box):
            raise ValueError(f"box sides must be finite and > 0, got {box}")
        object.__setattr__(self, "boundary", normalize_boundary(self.boundary, self.dim))
        get_kernel(self.kernel)
        if self.formulation not in FORMULATIONS:
            raise ValueError(f"formulation must be one of {FORMULATIONS}, got {self.formulation!r}")
        if self.formulation == "gradh" and not self.adaptive_h:
            raise ValueError("formulation 'gradh' needs adaptive_h=True; "
                             "use formulation='averaged' for fixed h")
        if self.viscosity not in VISCOSITIES:
            raise ValueError(f"viscosity must be one of {VISCOSITIES}, got {self.viscosity!r}")
        if self.viscosity_switch not in SWITCHES:
            raise ValueError(f"viscosity_switch must be one of {SWITCHES}, got "
                             f"{self.viscosity_switch!r}")
        if self.viscosity_switch is not None and self.viscosity is None:
            raise ValueError("viscosity_switch needs a viscosity to switch")
        if self.gradient not in GRADIENTS:
            raise ValueError(f"gradient must be one of {GRADIENTS}, got {self.gradient!r}")
        if self.conductivity not in CONDUCTIVITIES:
            raise ValueError(f"conductivity must be one of {CONDUCTIVITIES}, got "
                             f"{self.conductivity!r}")
        if self.eos not in EOS_CHOICES:
            raise ValueError(f"eos must be one of {EOS_CHOICES}, got {self.eos!r}")
        for name in ("eta_h", "cfl", "force_cfl", "h_tol"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v}")
        if self.precision not in ("f64", "f32"):
            raise ValueError(f"precision must be 'f64' or 'f32', got {self.precision!r}")
        if not (isinstance(self.row_chunk, int | np.integer) and self.row_chunk >= 0):
            raise ValueError(f"row_chunk must be an integer >= 0 (0: no chunks), got "
                             f"{self.row_chunk!r}")
        if int(self.h_iterations) < 1:
            raise ValueError(f"h_iterations must be >= 1, got {self.h_iterations}")
        if self.pair_kernels not in PAIR_KERNELS:
            raise ValueError(f"pair_kernels must be one of {PAIR_KERNELS}, got "
                             f"{self.pair_kernels!r}")
        if self.pair_kernels == "native" and self.native_unsupported():
            raise ValueError("pair_kernels='native' does not support "
                             + "; ".join(self.native_unsupported())
                             + " (use pair_kernels='xla')")

    def native_unsupported(self) -> list[str]:
        """The choices of this physics that the native pair kernels do not implement."""
        out = []
        if self.formulation != "gradh":
            out.append(f"formulation {self.formulation!r}")
        if self.viscosity_switch is not None:
            out.append(f"viscosity_switch {self.viscosity_switch!r}")
        if self.gradient != "kernel":
            out.append(f"gradient {self.gradient!r}")
        if self.conductivity is not None:
            out.append(f"conductivity {self.conductivity!r}")
        walls = [k for k, b in enumerate(self.boundary) if isinstance(b, tuple) and "wall" in b]
        if walls:
            out.append(f"walls (axes {walls})")
        return out

    @property
    def h_tolerance(self) -> float:
        """``h_tol``, floored at 1e-5 in float32 (whose round-off is ~1e-7)."""
        return self.h_tol if self.precision == "f64" else max(self.h_tol, 1e-5)

    @property
    def dtype(self):
        return jnp.float64 if self.precision == "f64" else jnp.float32

    @property
    def kernel_obj(self):
        from .kernels import get_kernel

        return get_kernel(self.kernel)

    def replace(self, **changes) -> Physics:
        return dataclasses.replace(self, **changes)


def validate_particles(p: Particles, physics: Physics, where: str = "particles") -> None:
    """Host-side checks of an initial state, raising ValueError before anything compiles.

    Checks shapes, finiteness, positive mass and h, and that every position lies in the
    box ``[0, L)``. Messages name the field and the first offending particle.
    """
    pos = np.asarray(p.position)
    if pos.ndim != 2:
        raise ValueError(f"{where}: position must have shape [n, dim], got {pos.shape}")
    n, dim = pos.shape
    if dim != physics.dim:
        raise ValueError(f"{where}: position has dim {dim} but physics.dim = {physics.dim}")
    if n < 2:
        raise ValueError(f"{where}: need at least 2 particles, got {n}")
    shapes = {"velocity": (n, dim), "internal_energy": (n,), "mass": (n,),
              "smoothing_length": (n,)}
    for name, shape in shapes.items():
        arr = np.asarray(getattr(p, name))
        if arr.shape != shape:
            raise ValueError(f"{where}: {name} must have shape {list(shape)} to match "
                             f"position {list(pos.shape)}, got {list(arr.shape)}")
    for name in ("position", "velocity", "internal_energy", "mass", "smoothing_length"):
        arr = np.asarray(getattr(p, name))
        bad = ~np.isfinite(arr)
        if bad.any():
            i = int(np.argwhere(bad)[0][0])
            raise ValueError(f"{where}: {name} must be finite; particle {i} has "
                             f"{name} = {arr[i].tolist()}")
    for name in ("mass", "smoothing_length"):
        arr = np.asarray(getattr(p, name))
        bad = arr <= 0
        if bad.any():
            i = int(np.argmax(bad))
            label = "h" if name == "smoothing_length" else name
            raise ValueError(f"{where}: {label} must be > 0; particle {i} has {label} = {arr[i]}")
    e = np.asarray(p.internal_energy)
    if (e < 0).any():
        i = int(np.argmax(e < 0))
        raise ValueError(f"{where}: internal_energy must be >= 0; particle {i} has e = {e[i]}")
    check_positions(pos, physics.box, physics.boundary, where)


def validate_params(params: Params) -> None:
    """Host-side checks of the differentiable parameters (concrete values only)."""
    for name in PARAM_NAMES:
        v = np.asarray(getattr(params, name))
        if v.shape != ():
            raise ValueError(f"params.{name} must be a scalar, got shape {v.shape}")
        if not np.isfinite(v):
            raise ValueError(f"params.{name} must be finite, got {v}")
    if float(params.alpha) < 0 or float(params.beta) < 0:
        raise ValueError(f"alpha and beta must be >= 0, got alpha={float(params.alpha)}, "
                         f"beta={float(params.beta)}")
    if float(params.alpha_u) < 0:
        raise ValueError(f"alpha_u must be >= 0, got {float(params.alpha_u)}")
    if float(params.alpha_min) < 0:
        raise ValueError(f"alpha_min must be >= 0, got {float(params.alpha_min)}")
    if float(params.sigma) <= 0:
        raise ValueError(f"sigma must be > 0, got {float(params.sigma)}")
    if float(params.gamma) <= 1:
        raise ValueError(f"gamma must be > 1, got {float(params.gamma)}")
