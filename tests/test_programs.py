"""Compiled programs kept whole between runs (jaxsph.programs): a kept program loads in
place of tracing and compiling, gives the same numbers bit for bit, and is never taken for
a program it is not."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsph
from jaxsph import programs


@pytest.fixture
def kept(tmp_path):
    programs.clear_memory()
    where = programs.keep_programs(tmp_path / "programs")
    yield where
    programs.keep_programs(None)
    programs.clear_memory()


_CACHE_CONFIG = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
                 "jax_persistent_cache_min_entry_size_bytes")


@pytest.fixture
def jax_cache(tmp_path):
    """JAX's cache on in ``tmp_path / "xla"`` (programs kept beside it), and afterwards
    the configuration as it was. JAX opens its cache once per process, at the first
    compile, so it is reset on the way in and out."""
    from jax.experimental.compilation_cache.compilation_cache import reset_cache

    from jaxsph.cache import enable_compilation_cache

    old = tuple(getattr(jax.config, n) for n in _CACHE_CONFIG)
    programs.clear_memory()
    reset_cache()
    try:
        yield enable_compilation_cache(tmp_path / "xla")
    finally:
        programs.keep_programs(None)
        programs.clear_memory()
        for name, value in zip(_CACHE_CONFIG, old, strict=True):
            jax.config.update(name, value)
        reset_cache()


def _final(res):
    p = res.final.particles
    return [np.asarray(x) for x in (p.position, p.velocity, p.internal_energy,
                                    p.smoothing_length)]


def test_a_second_run_loads_its_programs_and_ends_bit_for_bit_the_same(kept):
    """Sod's set-up compiles nothing (its lattice sum and h solve run in numpy): its one
    program is the chunk, which a second run loads."""
    first = jaxsph.run("sod", n=120, t_end=0.02)
    made = first.summary["programs"]["compiled"]
    assert first.summary["programs"]["loaded"] == 0
    names = sorted(p.name.split("-")[0] for p in kept.iterdir())
    assert made == 1 and names == ["chunk"]
    programs.clear_memory()  # as a new process: only the files remain
    second = jaxsph.run("sod", n=120, t_end=0.02)
    assert second.summary["programs"] == {"loaded": made, "compiled": 0}
    assert second.stats.steps == first.stats.steps > 0
    for a, b in zip(_final(first), _final(second), strict=True):
        np.testing.assert_array_equal(a, b)
    # another resolution is another program: compiled, not loaded
    programs.clear_memory()
    other = jaxsph.run("sod", n=100, t_end=0.02)
    assert other.summary["programs"] == {"loaded": 0, "compiled": 1}


def _key(fn_statics, x):
    return programs.program_key("f", (x,), fn_statics)


def test_the_key_follows_statics_shapes_dtypes_and_the_source(monkeypatch):
    x = jnp.zeros(4)
    base = _key((1.0, "m4"), x)
    assert base is not None and base == _key((1.0, "m4"), jnp.ones(4))
    assert _key((1.0, "m4"), x) != _key((1.5, "m4"), x)
    assert _key((1.0, "m4"), x) != _key((1.0, "m6"), x)
    assert base != _key((1.0, "m4"), jnp.zeros(5))
    assert base != _key((1.0, "m4"), jnp.zeros(4, jnp.float32))
    assert base != _key((1.0, "m4"), (x,))  # another tree
    assert base != programs.program_key("g", (x,), (1.0, "m4"))
    monkeypatch.setattr(programs, "source_digest", lambda: "another build")
    assert base != _key((1.0, "m4"), x)


def test_no_key_without_a_stable_text(kept):
    """A static without a value repr (an address) gives no key: such a program is compiled
    and works, and nothing is written."""
    def scale(y):
        return 2.0 * y

    assert programs.program_key("f", (jnp.zeros(3),), (scale,)) is None
    prog = programs.compiled("f", scale, (jnp.zeros(3),), (scale,))
    np.testing.assert_array_equal(prog(jnp.arange(3.0)), [0.0, 2.0, 4.0])
    assert list(kept.iterdir()) == []


def test_a_damaged_file_is_compiled_again(kept):
    def f(y):
        return jnp.sin(y) + 1.0

    x = jnp.linspace(0.0, 1.0, 8)
    programs.compiled("sin1", f, (x,), ("sin1",))
    (path,) = kept.iterdir()
    path.write_bytes(path.read_bytes()[:100])  # truncated, as by a full disk
    programs.clear_memory()
    before = dict(programs.COUNTS)
    prog = programs.compiled("sin1", f, (x,), ("sin1",))
    assert programs.COUNTS["compiled"] == before["compiled"] + 1
    assert programs.COUNTS["loaded"] == before["loaded"]
    np.testing.assert_array_equal(prog(x), jax.jit(f)(x))
    programs.clear_memory()
    again = programs.compiled("sin1", f, (x,), ("sin1",))  # the rewritten file loads
    assert programs.COUNTS["loaded"] == before["loaded"] + 1
    np.testing.assert_array_equal(again(x), jax.jit(f)(x))


def test_the_cache_switch_keeps_programs_beside_the_xla_cache(tmp_path):
    from jaxsph.cache import enable_compilation_cache

    old = (jax.config.jax_compilation_cache_dir,
           jax.config.jax_persistent_cache_min_compile_time_secs,
           jax.config.jax_persistent_cache_min_entry_size_bytes)
    try:
        enable_compilation_cache(tmp_path / "xla")
        assert programs.programs_dir() == tmp_path / "xla-programs"
        programs.keep_programs(None)
        enable_compilation_cache(tmp_path / "xla", keep_programs=False)
        assert programs.programs_dir() is None
    finally:
        programs.keep_programs(None)
        for name, value in zip(("jax_compilation_cache_dir",
                                "jax_persistent_cache_min_compile_time_secs",
                                "jax_persistent_cache_min_entry_size_bytes"), old, strict=True):
            jax.config.update(name, value)


def test_a_kept_program_is_not_written_to_jax_s_cache_too(jax_cache, tmp_path):
    """With the cache on, a program jaxsph keeps whole goes to its own ``programs/`` and
    not also to JAX's cache (which would never serve it, and writing it cost a cold Sod run
    0.1 s); a program compiled by plain ``jax.jit`` still goes to JAX's cache; the shortest
    compile time JAX writes is left as it was."""
    xla = jax_cache
    x = np.linspace(0.0, 1.0, 7)

    def entries():
        return sorted(p.name for p in xla.iterdir()) if xla.exists() else []

    before = entries()
    kept = programs.compiled("kept_tanh", lambda y: jnp.tanh(y) * 5.0, (x,), ("tanh5",))
    assert [p.name.split("-")[0] for p in (tmp_path / "xla-programs").iterdir()] == [
        "kept_tanh"]
    assert entries() == before
    assert jax.config.jax_persistent_cache_min_compile_time_secs == 0.0
    jax.jit(lambda y: jnp.sinh(y) * 7.0).lower(x).compile()
    assert len(entries()) == len(before) + 1
    np.testing.assert_allclose(np.asarray(kept(x)), np.tanh(x) * 5.0, rtol=1e-15)


def test_a_program_that_jax_s_cache_serves_is_compiled_afresh_to_be_kept(jax_cache):
    """Should JAX's cache hold a program under a kept program's name (written by hand
    here), it would serve an executable that does not serialize whole (once loaded it
    fails to run): the program is then compiled once more under a fresh name, kept, and
    loads and runs in the next process (here: after the memory is cleared)."""
    x = np.linspace(0.0, 2.0, 9)

    def f(y):
        return jnp.cosh(y) * 3.0

    key = programs.program_key("served", (x,), ("cosh3",))

    def g(*a):
        return f(*a)

    g.__name__ = g.__qualname__ = f"jaxsph_served_{key[:16]}"
    jax.jit(g).lower(x).compile()  # into JAX's cache, under the kept program's name
    before = dict(programs.COUNTS)
    prog = programs.compiled("served", f, (x,), ("cosh3",))
    assert programs.COUNTS["compiled"] == before["compiled"] + 2
    assert programs.COUNTS["kept"] == before["kept"] + 1
    np.testing.assert_allclose(np.asarray(prog(x)), np.cosh(x) * 3.0, rtol=1e-15)
    programs.clear_memory()
    again = programs.compiled("served", f, (x,), ("cosh3",))
    assert programs.COUNTS["loaded"] == before["loaded"] + 1
    np.testing.assert_array_equal(np.asarray(again(x)), np.asarray(prog(x)))


@pytest.mark.slow
def test_an_ensemble_loads_its_programs_too(kept):
    def run():
        before = dict(programs.COUNTS)
        res = jaxsph.ensemble("sod", vary=["alpha=0.5,1.5"], n=100, t_end=0.004)
        return res, {k: programs.COUNTS[k] - before[k] for k in ("loaded", "compiled")}

    first, made = run()
    assert made == {"loaded": 0, "compiled": 1}  # the set-up compiles nothing
    assert [p.name.split("-")[0] for p in kept.iterdir()] == ["ensemble_chunk"]
    programs.clear_memory()
    second, again = run()
    assert again == {"loaded": made["compiled"], "compiled": 0}
    for fa, fb in zip(first.frames, second.frames, strict=True):
        for k in ("position", "velocity", "internal_energy"):
            np.testing.assert_array_equal(fa[-1][k], fb[-1][k])


def test_a_loaded_program_that_fails_to_run_is_compiled_again(kept, monkeypatch):
    """An executable can load and then fail on its first call (one that JAX's persistent
    cache had loaded serializes without its kernels: "Function ... not found"); the first
    call is checked, the file dropped and the program compiled afresh."""
    from jax.experimental import serialize_executable

    def f(y):
        return jnp.cos(y) * 3.0

    x = jnp.linspace(0.0, 2.0, 16)
    programs.compiled("cos3", f, (x,), ("cos3",))
    (path,) = kept.iterdir()
    programs.clear_memory()

    def broken(*args):
        raise jax.errors.JaxRuntimeError("NOT_FOUND: Function wrapped_cosine not found")

    monkeypatch.setattr(serialize_executable, "deserialize_and_load", lambda *a, **k: broken)
    before = dict(programs.COUNTS)
    prog = programs.compiled("cos3", f, (x,), ("cos3",))
    np.testing.assert_array_equal(prog(x), jax.jit(f)(x))
    assert programs.COUNTS["failed"] == before["failed"] + 1
    assert not path.exists()
    np.testing.assert_array_equal(prog(x), jax.jit(f)(x))  # and it goes on running


def test_no_key_for_what_a_repr_rounds_or_code_outside_the_digest(monkeypatch):
    """An array static (its repr rounds to 8 digits: 1.23456e-4 and 1.234564e-4 print
    alike) and a kernel class from outside jaxsph give no key."""
    import dataclasses

    from jaxsph import kernels

    x = (jnp.zeros(3),)
    assert programs.program_key("f", x, (1.23456e-4,)) != programs.program_key(
        "f", x, (1.234564e-4,))
    assert programs.program_key("f", x, (jnp.asarray(1.23456e-4),)) is None
    assert programs.program_key("f", x, (np.ones(2),)) is None

    @dataclasses.dataclass(frozen=True)
    class Outside:
        a: float = 1.0

    assert programs.program_key("f", x, (Outside(),)) is None  # not jaxsph's dataclass
    m4 = kernels.KERNELS["m4"]

    class MyM4(type(m4)):
        pass

    MyM4.__module__ = "user_code"
    monkeypatch.setitem(kernels.KERNELS, "m4", MyM4())
    assert programs.program_key("f", x, (1.0,)) is None


def test_the_key_follows_the_settings_tracing_reads(monkeypatch):
    from jaxsph import integrate, pairs

    x = (jnp.zeros(3),)
    base = programs.program_key("f", x, ())
    monkeypatch.setattr(pairs, "CHUNK_SLOTS", pairs.CHUNK_SLOTS // 2)
    smaller = programs.program_key("f", x, ())
    monkeypatch.setattr(integrate, "SNAP", 2 * integrate.SNAP)
    assert len({base, smaller, programs.program_key("f", x, ())}) == 3


def test_a_file_of_another_key_is_not_loaded(kept):
    def f(y):
        return y * y

    def g(y):
        return y + y

    x = jnp.arange(4.0)
    programs.compiled("sq", f, (x,), ("sq",))
    programs.compiled("db", g, (x,), ("db",))
    sq, db = (next(kept.glob(f"{n}-*")) for n in ("sq", "db"))
    sq.write_bytes(db.read_bytes())  # g's program under f's name
    programs.clear_memory()
    prog = programs.compiled("sq", f, (x,), ("sq",))
    np.testing.assert_array_equal(prog(x), x * x)


def test_the_directory_is_pruned_least_recently_used_first(kept):
    import os

    x = jnp.arange(3.0)
    for i in range(3):
        programs.compiled(f"p{i}", lambda y, i=i: y + i, (x,), (f"p{i}",))
    files = sorted(kept.iterdir())
    for age, path in enumerate(sorted(files, key=lambda p: p.name)):
        os.utime(path, (1e9 + age, 1e9 + age))  # p0 oldest
    size = sum(p.stat().st_size for p in files)
    programs._prune(kept, limit=size - 1)
    assert sorted(p.name.split("-")[0] for p in kept.iterdir()) == ["p1", "p2"]


_LOWERINGS = """
import json, jax, jaxsph
from jaxsph import cache
cache.enable_compilation_cache(keep_programs=True)
lowered = []
def listen(event, duration, **kw):
    if event == "/jax/core/compile/jaxpr_to_mlir_module_duration":
        lowered.append(kw.get("fun_name"))
jax.monitoring.register_event_duration_secs_listener(listen)
res = jaxsph.run("sod", n=120, t_end=0.02)
print(json.dumps({"lowered": lowered, "programs": res.summary["programs"]}))
"""


@pytest.mark.slow
def test_a_warm_process_lowers_no_program(tmp_path):
    """The first process lowers one program, the chunk, and a second one loads it and lowers
    nothing: the set-up's host arrays reach the device without eager programs
    (``jaxsph._host``), the bootstrap is the chunk's, and the lattice sum and the initial h
    solve run in numpy (each lowering cost about 17 ms of a warm run, about 20 of them
    before)."""
    import json
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "JAXSPH_COMPILE_CACHE"}
    env["XDG_CACHE_HOME"] = str(tmp_path)
    runs = [json.loads(subprocess.run([sys.executable, "-c", _LOWERINGS], env=env,
                                      check=True, capture_output=True,
                                      text=True).stdout.splitlines()[-1])
            for _ in range(2)]
    first, second = runs
    assert [name.split("_")[1] for name in first["lowered"]] == ["chunk"]
    assert second["lowered"] == []
    assert second["programs"] == {"loaded": first["programs"]["compiled"], "compiled": 0}


def test_a_kept_program_keeps_its_donated_arguments(kept):
    """A program compiled with donated arguments (the dispatched step's carry) donates them
    when loaded from its file too, and only those: a donation the loaded program lost
    would bring back the list's copy at every step; one it gained would destroy the
    caller's arrays."""
    def f(carry, x):
        return carry[0] + x, carry[1] * 2.0

    args = ((jnp.zeros(64), jnp.ones(64)), jnp.asarray(1.0))
    key = programs.program_key("donating", args, ((), (0,)))
    assert key != programs.program_key("donating", args, ())  # donation is in the key
    for source in ("compiled", "loaded"):
        programs.clear_memory()
        before = programs.COUNTS[source]
        prog = programs.compiled("donating", f, args, donate=(0,))
        assert programs.COUNTS[source] == before + 1, source  # the second one from its file
        for call in range(2):  # a loaded program's first call is checked on copies
            carry, x = (jnp.zeros(64), jnp.ones(64)), jnp.asarray(1.0)
            out = prog(carry, x)
            if call or source == "compiled":
                assert all(a.is_deleted() for a in carry), source
            assert not x.is_deleted(), source
            np.testing.assert_array_equal(np.asarray(out[0]), np.ones(64))
            np.testing.assert_array_equal(np.asarray(out[1]), np.full(64, 2.0))


def test_a_donating_program_that_fails_on_its_first_call_is_retried_with_its_arguments(
        kept, monkeypatch):
    """A loaded program whose first call fails after taking its donated arguments (their
    buffers gone) is compiled again and run on the caller's arrays: that first call was
    given copies of them."""
    from jax.experimental import serialize_executable

    def f(carry, x):
        return carry[0] * x + carry[1], carry[1]

    args = ((jnp.arange(8.0), jnp.ones(8)), jnp.asarray(2.0))
    programs.compiled("donating2", f, args, donate=(0,))
    programs.clear_memory()

    def broken(carry, x):
        for a in carry:
            a.delete()  # as a donating call would
        raise jax.errors.JaxRuntimeError("NOT_FOUND: Function wrapped_multiply not found")

    monkeypatch.setattr(serialize_executable, "deserialize_and_load", lambda *a, **k: broken)
    before = programs.COUNTS["failed"]
    prog = programs.compiled("donating2", f, args, donate=(0,))
    carry = (jnp.arange(8.0), jnp.ones(8))
    out = prog(carry, jnp.asarray(2.0))
    assert programs.COUNTS["failed"] == before + 1
    np.testing.assert_array_equal(np.asarray(out[0]), 2.0 * np.arange(8.0) + 1.0)
