"""The Balsara (1995) shear limiter of SPEC.md section 10, on linear velocity fields.

On a lattice interior the SPH estimates of div v and curl v of a linear field are its exact
values up to the lattice's kernel-sum error, so the switch must be ~1 in a pure compression,
~0 in a pure shear, and the viscous heating of a shear flow must vanish with it.
"""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxsph.neighbors import allocate
from jaxsph.pairs import make_pairs
from jaxsph.physics.density import compute_density
from jaxsph.physics.forces import balsara, calcforce, velocity_gradient
from jaxsph.state import Params, Physics

N = 24  # particles per side of the open lattice patch [0, 1]^2


def _patch():
    dx = 1.0 / N
    ax = (np.arange(N) + 0.5) * dx
    pos = np.stack(np.meshgrid(ax, ax, indexing="ij"), -1).reshape(-1, 2)
    interior = np.all(np.abs(pos - 0.5) < 0.5 - 3.0 * dx, axis=1)  # beyond every support
    return pos, np.full(len(pos), dx * dx), np.full(len(pos), 1.2 * dx), interior


def _gradients(velocity, switch=None):
    pos, m, h, interior = _patch()
    physics = Physics(dim=2, box=(1.0, 1.0), boundary="open", adaptive_h=False,
                      formulation="averaged", viscosity_switch=switch)
    search, nbrs = allocate(physics, jnp.asarray(pos), jnp.asarray(h))
    blocks, _ = make_pairs(jnp.asarray(pos), nbrs, search)
    dens = compute_density(blocks, jnp.asarray(m), jnp.asarray(h), physics)
    div, curl = velocity_gradient(blocks, jnp.asarray(velocity(pos)), jnp.asarray(m),
                                  jnp.asarray(h), dens.density, physics)
    return np.asarray(div), np.asarray(curl), interior, (pos, m, h, physics, search, nbrs)


@pytest.mark.parametrize("name,velocity,div_exact,curl_exact", [
    ("compression", lambda r: -(r - 0.5), -2.0, 0.0),
    ("rotation", lambda r: np.stack([-(r[:, 1] - 0.5), r[:, 0] - 0.5], 1), 0.0, 2.0),
    ("shear", lambda r: np.stack([r[:, 1], np.zeros(len(r))], 1), 0.0, 1.0),
])
def test_div_and_curl_of_linear_fields(name, velocity, div_exact, curl_exact):
    div, curl, inner, _ = _gradients(velocity)
    np.testing.assert_allclose(div[inner], div_exact, atol=0.02)
    np.testing.assert_allclose(curl[inner], curl_exact, atol=0.02)


def test_switch_is_one_in_compression_and_zero_in_shear():
    c = np.ones(N * N)
    div, curl, inner, (_, _, h, *_) = _gradients(lambda r: -(r - 0.5))
    f = np.asarray(balsara(jnp.asarray(div), jnp.asarray(curl), jnp.asarray(c), jnp.asarray(h)))
    assert np.all(f[inner] > 0.99)
    div, curl, inner, _ = _gradients(lambda r: np.stack([r[:, 1], np.zeros(len(r))], 1))
    f = np.asarray(balsara(jnp.asarray(div), jnp.asarray(curl), jnp.asarray(c), jnp.asarray(h)))
    assert np.all(f[inner] < 1e-3)


def test_switch_removes_the_viscous_heating_of_a_shear_flow():
    shear = lambda r: np.stack([r[:, 1], np.zeros(len(r))], 1)  # noqa: E731
    params = Params.create(alpha=1.0, beta=2.0)
    heating = {}
    for switch in (None, "balsara"):
        _, _, inner, (pos, m, h, physics, search, nbrs) = _gradients(shear, switch)
        e = jnp.full(len(pos), 1.5)
        args = (jnp.asarray(pos), jnp.asarray(shear(pos)), e, jnp.asarray(m), jnp.asarray(h),
                nbrs, params)
        with_visc = calcforce(*args, physics, search).dedt
        without = calcforce(*args, physics.replace(viscosity=None, viscosity_switch=None),
                            search).dedt
        heating[switch] = np.asarray(with_visc - without)[inner]
    assert np.all(heating[None] > 0)  # a shear heats through the plain viscosity
    assert np.max(np.abs(heating["balsara"])) < 1e-2 * np.min(heating[None])
