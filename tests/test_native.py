"""The native pair kernels (jaxsph.native, Physics(pair_kernels="native")) against the
jax.numpy passes: the same CALCFORCE to round-off, the same runs, the same gradients."""

import dataclasses
import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsph
from jaxsph import native
from jaxsph.physics.forces import calcforce

OK, WHY = native.available()
if os.environ.get("CI") and not OK:  # CI machines have a compiler: build or fail loudly
    raise RuntimeError(f"native pair kernels unavailable under CI: {WHY}")
pytestmark = pytest.mark.skipif(not OK, reason=f"native pair kernels unavailable: {WHY}")

FIELDS = ("accel", "dedt", "density", "pressure", "sound_speed", "smoothing_length", "omega",
          "dt", "h_residual")


def _state(scene="uniform", noise=0.1, precision=None, **kw):
    """A scene's prepared particles, its physics with each pair_kernels, and both lists'
    searches (the same list). On the uniform lattice the velocities and the internal
    energies carry noise (10 %): the pressure forces of a lattice at one pressure vanish."""
    if scene == "uniform":
        kw.setdefault("velocity_noise", noise)
    sc = jaxsph.make_scene(scene, **kw)
    physics = sc.physics if precision is None else sc.physics.replace(precision=precision)
    params = sc.params.astype(physics.dtype)
    p, search, nbrs = jaxsph.prepare(sc.particles, params, physics)
    if scene == "uniform":
        rng = np.random.default_rng(1)
        e = p.internal_energy * (1.0 + noise * rng.uniform(-1.0, 1.0, p.n))
        p = eqx.tree_at(lambda x: x.internal_energy, p, jnp.asarray(e, p.mass.dtype))
    xla = physics.replace(pair_kernels="xla")
    nat = physics.replace(pair_kernels="native")
    return (p, params, nbrs, (xla, dataclasses.replace(search, physics=xla)),
            (nat, dataclasses.replace(search, physics=nat)))


def _forces(p, params, nbrs, which, h_scale=1.01):
    physics, search = which
    fn = jax.jit(lambda *a: calcforce(*a, physics, search))
    return fn(p.position, p.velocity, p.internal_energy, p.mass, p.smoothing_length * h_scale,
              nbrs, params)


def _compare(a, b, tol):
    for k in FIELDS:
        x, y = np.asarray(getattr(a, k)), np.asarray(getattr(b, k))
        scale = max(float(np.max(np.abs(x))), 1e-300)
        if k == "h_residual":  # a round-off figure where converged: compare it absolutely
            assert abs(float(x) - float(y)) <= (1e-12 if tol < 1e-9 else 1e-5), (k, x, y)
            continue
        err = float(np.max(np.abs(x - y))) / scale
        assert err <= tol, (k, err)
    assert int(a.dt_limiter) == int(b.dt_limiter)


CASES = {
    "3-D m4": dict(dim=3, n=8),
    "3-D m6": dict(dim=3, n=12, kernel="m6"),
    "3-D wendland_c2": dict(dim=3, n=8, kernel="wendland_c2"),
    "3-D no viscosity": dict(dim=3, n=8, viscosity=None),
    "2-D m4": dict(dim=2, n=16),
    "1-D sod": dict(scene="sod", n=200),
    "1-D sod open": dict(scene="sod", n=200, boundary="open"),
    "2-D sedov": dict(scene="sedov", n=24),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_calcforce_matches_the_xla_passes(case):
    p, params, nbrs, xla, nat = _state(**CASES[case])
    # h 1 % off the solution: the Newton steps must move it
    _compare(_forces(p, params, nbrs, xla), _forces(p, params, nbrs, nat), 1e-12)


@pytest.mark.parametrize("jitter", [0.0, 0.2], ids=["lattice", "off the lattice"])
def test_calcforce_matches_in_float32(jitter):
    p, params, nbrs, xla, nat = _state(dim=3, n=8)
    xla = (xla[0].replace(precision="f32"), dataclasses.replace(xla[1], physics=xla[0].replace(
        precision="f32")))
    nat = (nat[0].replace(precision="f32"), dataclasses.replace(nat[1], physics=nat[0].replace(
        precision="f32")))
    p = p.astype(jnp.float32)
    params = params.astype(jnp.float32)
    if jitter:  # off the lattice: irregular sets of kept lanes in the vectors of 8 pairs
        box = np.asarray(xla[0].box)
        rng = np.random.default_rng(5)
        x = np.asarray(p.position) + jitter * (box / 8) * rng.uniform(-1, 1, p.position.shape)
        p = eqx.tree_at(lambda q: q.position, p, jnp.asarray(np.mod(x, box), jnp.float32))
        nbrs = xla[1].build(p.position, p.smoothing_length, nbrs)
    a, b = _forces(p, params, nbrs, xla), _forces(p, params, nbrs, nat)
    assert b.accel.dtype == jnp.float32
    assert float(jnp.max(jnp.abs(a.accel))) > 0.1  # forces to compare
    _compare(a, b, 2e-5)


def test_rows_that_continue_past_the_first_block():
    """A list whose rows continue in the extra block (long rows): the native passes read
    both blocks, as make_pairs does."""
    p, params, nbrs, xla, nat = _state(dim=3, n=8)
    idx = np.asarray(nbrs.idx)
    n, K = idx.shape
    counts = (idx < n).sum(1)
    cut = int(counts.min()) - 10  # every row continues past `cut`
    rows = np.arange(n, dtype=np.int32)
    nb = eqx.tree_at(lambda x: (x.idx, x.extra_rows, x.extra_idx), nbrs,
                     (jnp.asarray(idx[:, :cut]), jnp.asarray(rows), jnp.asarray(idx[:, cut:])))
    a, b = _forces(p, params, nb, xla), _forces(p, params, nb, nat)
    _compare(a, b, 1e-12)
    _compare(_forces(p, params, nbrs, nat), b, 1e-12)  # the same pairs as the whole list
    # and the extra block matters: without it the densities differ
    short = eqx.tree_at(lambda x: (x.idx, x.extra_rows, x.extra_idx), nbrs,
                        (jnp.asarray(idx[:, :cut]), jnp.zeros((0,), jnp.int32),
                         jnp.zeros((0, 0), jnp.int32)))
    c = _forces(p, params, short, nat)
    assert float(jnp.max(jnp.abs(c.density - b.density))) > 1e-3 * float(jnp.max(b.density))


def test_padded_slots_among_a_rows_neighbours_add_nothing():
    """A list whose rows hold padded slots (n) between their neighbours, not only after
    them: the native passes skip them (the force pass's vectors read a blank record there,
    which must not count: it lies at the origin, within reach of the corner's particles)."""
    p, params, nbrs, xla, nat = _state(dim=3, n=8)
    idx = np.asarray(nbrs.idx)
    n, K = idx.shape
    assert float(np.min(np.linalg.norm(np.asarray(p.position), axis=1))) < float(
        np.max(p.smoothing_length))  # a particle near the blank record's place
    gappy = np.full((n, 2 * K), n, np.int32)
    gappy[:, 0::2] = idx  # each listed neighbour followed by a padded slot
    nb = eqx.tree_at(lambda x: x.idx, nbrs, jnp.asarray(gappy))
    whole, gaps = _forces(p, params, nbrs, nat), _forces(p, params, nb, nat)
    _compare(whole, gaps, 1e-13)
    _compare(_forces(p, params, nb, xla), gaps, 1e-12)
    # the force pass alone, from the same fields: it keeps the same neighbours in the same
    # order, so bit for bit the same, its largest |mu| a row included
    physics = nat[0]
    none, extra = jnp.full((n,), -1, jnp.int32), jnp.full((1, 1), n, jnp.int32)
    box = jnp.asarray(physics.box, p.mass.dtype)
    rng = np.random.default_rng(2)
    pa, c = (jnp.asarray(rng.uniform(0.5, 1.5, n)) for _ in range(2))
    passes = [native.forces(p.position, p.velocity, p.mass, whole.smoothing_length,
                            whole.density, pa, c, jnp.asarray(i), none, extra, box,
                            params.alpha, params.beta, physics) for i in (idx, gappy)]
    for a, b in zip(*passes, strict=True):
        assert np.array_equal(np.asarray(a), np.asarray(b))


def test_momentum_is_conserved_and_nonfinite_values_propagate():
    p, params, nbrs, _, nat = _state(dim=3, n=8)
    d = _forces(p, params, nbrs, nat)
    total = jnp.sum(p.mass[:, None] * d.accel, axis=0)
    scale = jnp.sum(p.mass[:, None] * jnp.abs(d.accel), axis=0)
    assert float(jnp.max(jnp.abs(total) / scale)) < 1e-13
    bad = eqx.tree_at(lambda x: x.position, p, p.position.at[5, 1].set(jnp.nan))
    d_bad = _forces(bad, params, nbrs, nat)
    assert not bool(jnp.all(jnp.isfinite(d_bad.accel)))
    assert not bool(jnp.all(jnp.isfinite(d_bad.density)))


def test_results_do_not_depend_on_the_number_of_threads(monkeypatch):
    p, params, nbrs, _, nat = _state(dim=3, n=8)
    monkeypatch.setenv("JAXSPH_NATIVE_THREADS", "1")
    one = _forces(p, params, nbrs, nat)
    monkeypatch.setenv("JAXSPH_NATIVE_THREADS", "3")
    three = _forces(p, params, nbrs, nat)
    for k in FIELDS:
        assert np.array_equal(np.asarray(getattr(one, k)), np.asarray(getattr(three, k))), k


def test_gradients_are_those_of_the_xla_passes():
    p, params, nbrs, xla, nat = _state(dim=3, n=8)
    w = jax.random.normal(jax.random.PRNGKey(0), p.position.shape, p.position.dtype)

    def loss(which):
        physics, search = which

        def f(prm, x, v):
            d = calcforce(x, v, p.internal_energy, p.mass, p.smoothing_length, nbrs, prm,
                          physics, search)
            return jnp.sum(d.accel * w) + jnp.sum(d.dedt) + d.dt
        return jax.jit(jax.grad(f, argnums=(0, 1, 2)))

    ga = loss(xla)(params, p.position, p.velocity)
    gb = loss(nat)(params, p.position, p.velocity)
    for x, y in zip(jax.tree_util.tree_leaves(ga), jax.tree_util.tree_leaves(gb), strict=True):
        x, y = np.asarray(x), np.asarray(y)
        assert np.all(np.isfinite(y))
        assert np.max(np.abs(x - y)) <= 1e-12 * max(np.max(np.abs(x)), 1e-300)
    assert float(jnp.abs(gb[0].alpha)) > 0  # the gradient reaches alpha


def test_vmap_matches_member_by_member():
    p, params, nbrs, _, nat = _state(dim=3, n=8)
    physics, search = nat
    vs = jnp.stack([p.velocity, 0.5 * p.velocity])
    fn = jax.jit(jax.vmap(lambda v: calcforce(p.position, v, p.internal_energy, p.mass,
                                              p.smoothing_length, nbrs, params, physics,
                                              search).accel))
    both = fn(vs)
    for i in range(2):
        one = calcforce(p.position, vs[i], p.internal_energy, p.mass, p.smoothing_length,
                        nbrs, params, physics, search).accel
        assert np.array_equal(np.asarray(both[i]), np.asarray(one))


def test_a_sod_run_matches_the_xla_passes():
    out = {pk: jaxsph.run("sod", n=200, t_end=0.1, pair_kernels=pk) for pk in ("xla", "native")}
    a, b = out["xla"], out["native"]
    assert a.summary["steps"] == b.summary["steps"]
    for k in ("position", "velocity", "internal_energy", "smoothing_length"):
        x = np.asarray(getattr(a.final.particles, k))
        y = np.asarray(getattr(b.final.particles, k))
        assert np.max(np.abs(x - y)) <= 1e-10 * np.max(np.abs(x)), k
    assert abs(a.summary["l1"]["rho"] - b.summary["l1"]["rho"]) < 1e-10


def test_unsupported_choices_are_refused_early():
    with pytest.raises(ValueError, match="pair_kernels must be one of"):
        jaxsph.Physics(dim=1, box=(1.0,), pair_kernels="cuda")
    with pytest.raises(ValueError, match="walls"):
        jaxsph.Physics(dim=1, box=(1.0,), boundary="walls", pair_kernels="native")
    with pytest.raises(ValueError, match="viscosity_switch 'balsara'"):
        jaxsph.Physics(dim=2, box=(1.0, 1.0), viscosity_switch="balsara",
                       pair_kernels="native")
    with pytest.raises(ValueError, match="formulation 'averaged'"):
        jaxsph.make_scene("sod", formulation="averaged", pair_kernels="native")


@pytest.mark.parametrize("precision,top", [("f64", 22_369_620), ("f32", 44_739_241)])
def test_more_particles_than_the_record_offsets_reach_are_refused(precision, top):
    # (2^31 - 1) // (12 fields * the float's bytes) - 1: the last record's byte offset < 2^31
    physics = jaxsph.Physics(dim=3, box=(1.0, 1.0, 1.0), pair_kernels="native",
                             precision=precision)
    dt = physics.dtype
    assert native.max_particles(dt) == top

    def call(n):
        s = jax.ShapeDtypeStruct
        vec, one, lst = s((n, 3), dt), s((n,), dt), s((n, 8), jnp.int32)
        row, extra, box = s((n,), jnp.int32), s((1, 1), jnp.int32), s((3,), dt)
        jax.eval_shape(lambda *a: native.density(*a, physics), vec, one, one, lst, row,
                       extra, box)
        jax.eval_shape(lambda *a: native.forces(*a, physics), vec, vec, one, one, one, one,
                       one, lst, row, extra, box, s((), dt), s((), dt))

    call(top)  # the largest: traced without complaint
    with pytest.raises(ValueError, match=f"at most {top} particles"):
        call(top + 1)


def test_a_missing_or_failing_compiler_is_reported(monkeypatch, tmp_path):
    monkeypatch.setenv("JAXSPH_CACHE", str(tmp_path))
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-compiler"))
    with pytest.raises(native.NativeUnavailable, match="no C\\+\\+ compiler"):
        native.build()
    monkeypatch.setenv("CXX", "false")  # a compiler that fails
    with pytest.raises(native.NativeUnavailable, match="compiling pairs.cc failed"):
        native.build()
    assert not list(tmp_path.rglob("*.so"))


@pytest.mark.parametrize("kw", [dict(dim=3, n=12), dict(dim=3, n=24), dict(dim=2, n=48),
                                dict(dim=2, n=32, open=True), dict(dim=3, n=24, edges=True),
                                dict(dim=3, n=24, precision="f32", edges=True)],
                         ids=["3-D 3 cells", "3-D 7 cells", "2-D", "2-D open", "3-D edges",
                              "3-D edges f32"])
def test_the_native_list_build_gives_the_same_list(kw):
    """The small rows' candidate tests in native code, on jax-md's cell list: the same
    entries in the same order as the jax.numpy build, on positions moved off the lattice
    (across the periodic sides; past the open sides). With 3 cells a side the
    cells one below and one above are the same one's images; with more, a member skips the
    cells beyond its reach (which must not change the list), and a cell whose particles
    all lie inside their cells takes each neighbouring cell's image from its shift. "edges":
    one position NaN, and coordinates exactly at the box's far side (a particle that lies
    outside the cell it is listed in)."""
    edges = kw.pop("edges", False)
    if kw.pop("open", False):  # open sides: a grid wider than the box, its origin below 0
        from jaxsph.neighbors import NeighborSettings

        sc = jaxsph.make_scene("uniform", velocity_noise=0.1, **kw)
        physics = sc.physics.replace(boundary="open")
        p, search, nbrs = jaxsph.prepare(sc.particles, sc.params, physics,
                                         settings=NeighborSettings(method="cell"))
        assert min(search.grid.origin) < 0.0
        xla, nat = ((physics.replace(pair_kernels=k), dataclasses.replace(
            search, physics=physics.replace(pair_kernels=k))) for k in ("xla", "native"))
    else:
        p, params, nbrs, xla, nat = _state(**kw)
    assert xla[1].grid is not None and not xla[1].large
    rng = np.random.default_rng(2)
    box = np.asarray(xla[0].box)
    per = np.asarray(jaxsph.boundary.periodic_axes(xla[0].boundary))
    x = np.asarray(p.position) + rng.normal(0, 0.3, p.position.shape) * np.asarray(
        p.smoothing_length)[:, None]
    x = np.where(per, np.mod(x, box), x)
    if edges:
        x[3] = np.nan
        far = np.argsort(x[:, 0])[-12:]  # the last in x: in the top cells
        x[far[:4], 0] = box[0]
        x[far[4:8], 2] = box[2]
        x[far[8:], 1] = np.nextafter(box[1], 0.0)
    x = jnp.asarray(x, xla[0].dtype)
    a = jax.jit(xla[1].build)(x, p.smoothing_length, nbrs)
    b = jax.jit(nat[1].build)(x, p.smoothing_length, nbrs)
    assert np.array_equal(np.asarray(a.idx), np.asarray(b.idx))
    assert np.array_equal(np.asarray(a.counts), np.asarray(b.counts))
    assert int(a.overflow) == int(b.overflow)
    assert int(jnp.sum(a.idx < p.n)) > 0 and not np.array_equal(np.asarray(a.idx),
                                                                 np.asarray(nbrs.idx))


@pytest.mark.parametrize("case", ["3-D m4", "2-D sedov", "1-D sod open"])
def test_the_native_rebuild_test_decides_as_the_xla_one(case):
    """NeighborSearch.needs_rebuild in one native pass: the jax.numpy test's decision on
    states around both of its limits (motion past half a skin, h grown past sqrt(margin)),
    through the periodic wrap, and with NaN positions or h."""
    p, params, nbrs, xla, nat = _state(**CASES[case])
    physics = nat[0]
    box = np.asarray(physics.box)
    per = np.asarray(jaxsph.boundary.periodic_axes(physics.boundary))
    half = 0.5 * 0.1 * 2.0 * float(np.max(np.asarray(nbrs.margin))) * float(
        np.max(np.asarray(nbrs.h)))
    rng = np.random.default_rng(3)
    x0, h0 = np.asarray(p.position), np.asarray(p.smoothing_length)
    f_x, f_n = jax.jit(xla[1].needs_rebuild), jax.jit(nat[1].needs_rebuild)
    decided = []
    for trial in range(40):
        x, h = x0.copy(), h0.copy()
        i = rng.integers(p.n)
        if trial % 2:  # one particle moved by about its half skin times the search's own
            skin = float(nat[1].settings.skin) / 0.1
            x[i] += rng.normal(size=x.shape[1]) * rng.uniform(0.5, 3.0) * half * skin
        else:  # one particle's h grown by about sqrt(margin)
            h[i] *= np.sqrt(float(nbrs.margin[i])) * rng.uniform(0.98, 1.02)
        x += rng.uniform(-0.2, 0.2, x.shape[1]) * box * per  # the whole set advected
        x = np.where(per, np.mod(x, box), x)
        if trial == 38:
            x[i, 0] = np.nan
        if trial == 39:
            h[i] = np.nan
        a = bool(f_x(jnp.asarray(x), jnp.asarray(h), nbrs))
        b = bool(f_n(jnp.asarray(x), jnp.asarray(h), nbrs))
        assert a == b, (trial, a, b)
        decided.append(a)
    assert any(decided) and not all(decided)
    # NaN as jnp.max and jnp.maximum carry it: a NaN position makes its axis's mid-range
    # NaN (no motion on that axis counts), a NaN h_last makes the h test's rate NaN
    x = x0.copy()
    x[1] += 3.0 * half * float(nat[1].settings.skin) / 0.1
    x[2, 0] = np.nan
    if x.shape[1] == 1:
        assert not bool(f_x(jnp.asarray(x), jnp.asarray(h0), nbrs))
    assert bool(f_x(jnp.asarray(x), jnp.asarray(h0), nbrs)) == bool(
        f_n(jnp.asarray(x), jnp.asarray(h0), nbrs))
    h = h0.copy()
    h[4] *= 1.2
    stale = eqx.tree_at(lambda nb: nb.h_last, nbrs, nbrs.h_last.at[4].set(jnp.nan))
    assert not bool(f_x(jnp.asarray(x0), jnp.asarray(h), stale))
    assert not bool(f_n(jnp.asarray(x0), jnp.asarray(h), stale))
    assert bool(f_n(jnp.asarray(x0), jnp.asarray(h), nbrs))


@pytest.mark.slow
def test_a_3d_run_matches_the_xla_passes():
    """A short 3-D run with list rebuilds (native list build and pair kernels)."""
    out = {pk: jaxsph.run("uniform", dim=3, n=12, velocity_noise=0.3, t_end=0.05,
                          pair_kernels=pk) for pk in ("xla", "native")}
    a, b = out["xla"], out["native"]
    assert a.summary["steps"] == b.summary["steps"]
    assert b.summary["neighbors"]["list_builds"] > 2  # rebuilt in the run, natively
    assert b.summary["neighbors"]["cells"]  # on a cell list
    for k in ("position", "velocity", "internal_energy", "smoothing_length"):
        x = np.asarray(getattr(a.final.particles, k))
        y = np.asarray(getattr(b.final.particles, k))
        assert np.max(np.abs(x - y)) <= 1e-10 * np.max(np.abs(x)), k
