"""Compiled programs kept whole on disk, so that a second run skips tracing them as well.

JAX's persistent compilation cache (:func:`jaxsph.cache.enable_compilation_cache`) keys a
program by its lowered module, so a run that finds its programs there still traces and
lowers each of them first: for a warm ``jaxsph run sod`` that was about 1 s of a 3.8 s
process (the step chunk's trace, lowering and load 0.7 s, the first h solve's 0.24 s, the
bootstrap's). :func:`compiled` keys a program instead by everything that determines it
without tracing it, and keeps the compiled executable itself
(:mod:`jax.experimental.serialize_executable`):

- the program's name and its static arguments' ``repr``, which must be their whole value:
  numbers, strings, flags and tuples of them, and jaxsph's frozen dataclasses of those (the
  scene's :class:`~jaxsph.state.Physics`, the list's
  :class:`~jaxsph.neighbors.NeighborSearch`); anything else (an array, whose ``repr``
  rounds; a function) leaves the program unkept;
- the arguments' tree structure and every leaf's shape, dtype, weak type and device;
- a digest of every file of the installed package (so any change to jaxsph's code, an
  editable install included, misses), jaxsph's module-level settings that tracing reads
  (upper-case names holding numbers, strings or flags, such as ``pairs.CHUNK_SLOTS``) and
  its kernel registry (a kernel class from outside jaxsph leaves programs unkept);
- the versions of Python, jax, jaxlib, equinox, jax-md, numpy, ml_dtypes and scipy, the
  backend and its devices, ``XLA_FLAGS``, JAX's configuration, and the host's CPU (its
  features: an executable compiled for one CPU need not run on another).

A program over several devices is compiled as usual and not kept. What cannot be
serialized is compiled and not kept. A file starts with its full key and a digest of the
rest: one that is unreadable, truncated or another key's is compiled again and
overwritten. A loaded program's first call is waited for, and one that fails to run is
dropped and compiled afresh (:class:`_Checked`). A loaded program is the same executable
that compiling gives, so its results are bit for bit the same (``tests/test_programs.py``).
The directory is pruned to :data:`MAX_BYTES`, least recently used first.

Programs are kept only once :func:`keep_programs` has named a directory; the command line's
cache switch (:func:`jaxsph.cache.enable_compilation_cache`) does, under ``programs/`` of the
cache directory. Without one, :func:`compiled` still reuses programs within the process.
JAX's persistent cache must not serve a program that is to be kept (an executable it
loaded serializes without its kernels), so kept programs are compiled under names of their
own (:func:`_compile`), and one that the cache served all the same (its file here deleted
or pruned) is compiled once more under a fresh name before it is kept.
"""

from __future__ import annotations

import hashlib
import io
import os
import pickle
import platform
import sys
from collections import OrderedDict
from collections.abc import Callable
from functools import cache
from pathlib import Path
from typing import Any

import jax

_PACKAGE = Path(__file__).resolve().parent
_where: dict[str, Path | None] = {"dir": None}
_memo: OrderedDict[str, Any] = OrderedDict()
MEMO_SIZE = 32  # programs kept in memory (least recently used dropped)
# this process's counts, for tests and benchmarks ("failed": loaded programs that did not run)
COUNTS = {"loaded": 0, "compiled": 0, "kept": 0, "failed": 0}
SUFFIX = ".jaxexe"


def keep_programs(path: str | Path | None) -> Path | None:
    """Keep compiled programs in ``path`` from now on (None: stop keeping them). Returns the
    directory, or None where it cannot be created (programs are then not kept)."""
    if path is None:
        _where["dir"] = None
        return None
    where = Path(path)
    try:
        where.mkdir(parents=True, exist_ok=True)
    except OSError:
        where = None
    _where["dir"] = where
    return where


def clear_memory() -> None:
    """Forget the programs held in memory (those on disk stay)."""
    _memo.clear()


def programs_dir() -> Path | None:
    """The directory compiled programs are kept in, or None."""
    return _where["dir"]


@cache
def source_digest() -> str:
    """SHA-256 over the relative path and bytes of every file of the package."""
    h = hashlib.sha256()
    for path in sorted(_PACKAGE.rglob("*")):
        if path.is_file() and "__pycache__" not in path.parts:
            h.update(str(path.relative_to(_PACKAGE)).encode())
            h.update(path.read_bytes())
    return h.hexdigest()


@cache
def _host() -> str:
    """The host's CPU: its architecture and, where /proc/cpuinfo lists them, its features."""
    flags = ""
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    flags = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{platform.machine()} {platform.processor()} {flags}"


_UNKEYED_CONFIG = ("cache", "log", "explain", "profil", "debug_key_reuse")
_LIBRARIES = ("equinox", "jax-md", "numpy", "ml_dtypes", "scipy")  # traced, or tracing


@cache
def _versions() -> tuple:
    from importlib import metadata

    def version(name):
        try:
            return metadata.version(name)
        except metadata.PackageNotFoundError:
            return None

    return tuple((name, version(name)) for name in _LIBRARIES)


@cache
def _xla_flags() -> str:
    """``XLA_FLAGS`` as the backend read it (the first key is made after it started)."""
    return os.environ.get("XLA_FLAGS", "")


_SIMPLE = (int, float, str, bool, type(None))
# The modules whose code the programs trace (the same set in every process, whatever else
# it imported).
_TRACED_MODULES = tuple(f"jaxsph.{m}" for m in (
    "_jaxmd", "batch", "boundary", "driver", "integrate", "kernels", "neighbors", "pairs",
    "physics", "shard", "state",
    *(f"physics.{p.stem}" for p in sorted((_PACKAGE / "physics").glob("*.py"))
      if p.stem != "__init__")))


def _constants() -> str | None:
    """The module-level settings of jaxsph that tracing reads (upper-case names holding
    numbers, strings or flags, e.g. ``pairs.CHUNK_SLOTS``, ``integrate.SNAP``) and the
    kernel registry, as they are now (tests and benchmarks change some); None where a
    registered kernel is defined outside jaxsph (its code is not in the digest)."""
    import importlib

    parts = []
    for name in _TRACED_MODULES:
        for k, v in sorted(vars(importlib.import_module(name)).items()):
            if k.lstrip("_").isupper() and isinstance(v, _SIMPLE):
                parts.append(f"{name}.{k}={v!r}")
    from .kernels import KERNELS

    for k, v in sorted(KERNELS.items()):
        kind = type(v)
        if not kind.__module__.startswith("jaxsph."):
            return None
        parts.append(f"KERNELS[{k!r}]={kind.__module__}.{kind.__qualname__}:{v!r}")
    return ";".join(parts)


def _environment() -> str | None:
    import jaxlib

    constants = _constants()
    if constants is None:
        return None
    devices = jax.devices()
    config = sorted((k, repr(v)) for k, v in jax.config.values.items()
                    if not any(word in k for word in _UNKEYED_CONFIG))
    return repr((sys.version, jax.__version__, jaxlib.__version__, _versions(),
                 devices[0].client.platform_version,
                 [(d.id, d.platform, d.device_kind) for d in devices],
                 _xla_flags(), config, _host(), source_digest(), constants))


def _plain(value) -> bool:
    """Whether ``value``'s repr is its whole value: numbers, strings, flags, None, and
    tuples, lists, frozensets and frozen dataclasses of those (an array's repr rounds)."""
    import dataclasses

    if isinstance(value, _SIMPLE):
        return True
    if isinstance(value, (tuple, list, frozenset)):
        return all(_plain(v) for v in value)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        fields = dataclasses.fields(value)
        return (value.__dataclass_params__.frozen and all(f.repr for f in fields)
                and type(value).__repr__ is not object.__repr__
                and type(value).__module__.startswith("jaxsph.")
                and all(_plain(getattr(value, f.name)) for f in fields))
    return False


def _leaf(x) -> tuple | None:
    """A leaf's shape, dtype, weak type and placement (the device and, on a mesh, the
    partition); None for one over several devices."""
    sharding = getattr(x, "sharding", None)
    place = None
    if sharding is not None:
        devices = sharding.device_set
        if len(devices) > 1:
            return None
        place = (type(sharding).__name__, sorted(d.id for d in devices),
                 repr(getattr(sharding, "spec", None)))
    shape, dtype = getattr(x, "shape", None), getattr(x, "dtype", None)
    if shape is None or dtype is None:
        return (type(x).__name__, repr(x)) if _plain(x) else None
    return (tuple(shape), str(dtype), bool(getattr(x, "weak_type", False)), place)


def program_key(name: str, args: tuple, statics: Any = ()) -> str | None:
    """The key :func:`compiled` keeps a program under; None where no stable key exists: a
    static whose ``repr`` is not its whole value (an array, an object without a value
    ``repr``), a leaf over several devices, a kernel from outside jaxsph."""
    if not _plain(statics):
        return None
    leaves, tree = jax.tree.flatten(args)
    described = [_leaf(x) for x in leaves]
    if any(d is None for d in described):
        return None
    env = _environment()
    if env is None:
        return None
    text = repr((name, statics, str(tree), described)) + env
    if " at 0x" in text:
        return None
    return hashlib.sha256(text.encode()).hexdigest()


def compiled(name: str, fn: Callable, args: tuple, statics: Any = (),
             donate: tuple[int, ...] = ()) -> Callable:
    """``jax.jit(fn).lower(*args).compile()``, loaded from the kept programs where this
    program was compiled before (in this process or, with :func:`keep_programs`, in an
    earlier one).

    Args:
        name: names the program (with ``statics``, it must fix what ``fn`` computes).
        fn: the function, of ``args`` alone (bind its static arguments first).
        args: example arguments (arrays or ``jax.ShapeDtypeStruct``).
        statics: every value ``fn`` closes over that changes the program (its ``repr`` is
            keyed).
        donate: the positions of the arguments whose buffers the program may reuse for
            its outputs (``jax.jit``'s ``donate_argnums``): the caller must not read them
            after the call.
    """
    key = program_key(name, args, (statics, donate) if donate else statics)
    if key is not None and key in _memo:
        _memo.move_to_end(key)
        return _memo[key]
    where = programs_dir()
    path = None if key is None or where is None else where / f"{name}-{key[:40]}{SUFFIX}"
    prog = None if path is None else _load(path, key,
                                           lambda: _compile(fn, args, None, donate), donate)
    if prog is None:
        hits = _cache_hits()
        label = None if path is None else f"jaxsph_{name}_{key[:16]}"
        prog = _compile(fn, args, label, donate)
        COUNTS["compiled"] += 1
        if path is not None and _cache_hits() != hits:
            # JAX's cache served it (its file here was deleted or pruned): compile it once
            # more under a name no cache holds, to keep an executable that serializes whole
            prog = _compile(fn, args, f"{label}_{os.urandom(4).hex()}", donate)
            COUNTS["compiled"] += 1
            if _cache_hits() != hits + 1:
                path = None
        if path is not None:
            _keep(prog, path, key)
    if key is not None:
        _memo[key] = prog
        while len(_memo) > MEMO_SIZE:
            _memo.popitem(last=False)
    return prog


def _compile(fn: Callable, args: tuple, label: str | None, donate: tuple[int, ...] = ()):
    """``fn`` compiled for ``args``; with ``label``, as a program of that name.

    A program to be kept is named after its key, so that JAX's persistent cache, which keys
    a program by its module (whose name is part of it), never serves it: an executable that
    cache loaded serializes without its compiled kernels, and the copy fails when it runs
    ("Function ... not found"). Should the cache serve it anyway (its file here was
    deleted, say), :func:`compiled` compiles it again under a fresh name
    (:func:`_cache_hits` tells)."""
    if label is None:
        return jax.jit(fn, donate_argnums=donate).lower(*args).compile()
    inner = fn

    def fn(*a):
        return inner(*a)

    fn.__name__ = fn.__qualname__ = label
    # Kept here whole, the program is not also written to JAX's cache, which would never
    # serve it usefully (see above): a cold Sod run serialized and wrote its three kept
    # programs twice, 0.10 s of JAX's writes beside 0.06 s of these. (The shortest
    # compile time JAX writes is the public switch for it.)
    key = "jax_persistent_cache_min_compile_time_secs"
    floor = getattr(jax.config, key)
    jax.config.update(key, float("inf"))
    try:
        return jax.jit(fn, donate_argnums=donate).lower(*args).compile()
    finally:
        jax.config.update(key, floor)


_HITS = [0, False]  # JAX's persistent-cache hits seen; listener registered


def _count_hit(event: str, **_) -> None:
    if event == "/jax/compilation_cache/cache_hits":
        _HITS[0] += 1


def _cache_hits() -> int:
    """Hits of JAX's persistent compilation cache so far (from :mod:`jax.monitoring`)."""
    if not _HITS[1]:
        jax.monitoring.register_event_listener(_count_hit)
        _HITS[1] = True
    return _HITS[0]


class _Checked:
    """A loaded program whose first call is waited for: where it fails to run (an
    executable that does not hold all it needs), its file is dropped and the program is
    compiled afresh, so a bad file costs a compile rather than the run. The donated
    arguments (``donate``) of that first call are copies, so that the retry still has
    them."""

    def __init__(self, prog, path: Path, recompile: Callable, donate: tuple[int, ...] = ()):
        self.prog, self.path, self.recompile, self.checked = prog, path, recompile, False
        self.donate = donate

    def __call__(self, *args):
        if self.checked:
            return self.prog(*args)
        first = tuple(jax.tree.map(lambda leaf: leaf.copy(), a) if i in self.donate else a
                      for i, a in enumerate(args))
        try:
            out = jax.block_until_ready(self.prog(*first))
        except jax.errors.JaxRuntimeError:
            try:
                self.path.unlink()
            except OSError:
                pass
            COUNTS["failed"] += 1
            COUNTS["compiled"] += 1
            self.prog = self.recompile()
            out = self.prog(*args)
        self.checked = True
        return out


@cache
def _sentinels() -> dict[str, object]:
    """Objects that the tree structures' static data compares by identity, so that a
    pickled structure must name them rather than copy them: equinox's marker for a missing
    field (a private name; without it, a kept program fails to load and is compiled again)."""
    try:
        from equinox._module._flatten import MISSING
    except ImportError:
        return {}
    return {"equinox.MISSING": MISSING}


class _Pickler(pickle.Pickler):
    def persistent_id(self, obj):
        for name, sentinel in _sentinels().items():
            if obj is sentinel:
                return name
        return None


class _Unpickler(pickle.Unpickler):
    def persistent_load(self, pid):
        try:
            return _sentinels()[pid]
        except KeyError:
            raise pickle.UnpicklingError(f"unknown object {pid!r}") from None


MAX_BYTES = 1 << 29  # the kept programs' total size; the least recently used go past it


def _load(path: Path, key: str, recompile: Callable, donate: tuple[int, ...] = ()):
    """The program kept at ``path`` (None where there is none, or it is unreadable,
    truncated, not this key's or from another build: it is then compiled again)."""
    from jax.experimental import serialize_executable

    try:
        data = path.read_bytes()
    except OSError:  # none kept (or an unreadable directory)
        return None
    try:
        head, digest, payload = data[:64].decode(), data[64:128].decode(), data[128:]
        if head != key or hashlib.sha256(payload).hexdigest() != digest:
            raise ValueError("not this program, or damaged")
        blob, in_tree, out_tree = _Unpickler(io.BytesIO(payload)).load()
        prog = serialize_executable.deserialize_and_load(blob, in_tree, out_tree)
    except Exception:
        try:
            path.unlink()
        except OSError:
            pass
        return None
    try:
        os.utime(path)  # recently used: the last to be pruned
    except OSError:
        pass
    COUNTS["loaded"] += 1
    return _Checked(prog, path, recompile, donate)


def _keep(prog, path: Path, key: str) -> None:
    """Write ``prog`` to ``path`` whole (its key and a digest of what follows first), then
    prune the directory to :data:`MAX_BYTES`."""
    import tempfile

    from jax.experimental import serialize_executable

    try:
        with io.BytesIO() as buf:
            _Pickler(buf).dump(serialize_executable.serialize(prog))
            payload = buf.getvalue()
    except Exception:  # e.g. a program holding constants: it stays unkept
        return
    data = key.encode() + hashlib.sha256(payload).hexdigest().encode() + payload
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    except OSError:
        return
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)  # whole or not at all, for a run reading it beside this one
    except OSError:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        return
    COUNTS["kept"] += 1
    _prune(path.parent)


def _prune(where: Path, limit: int | None = None) -> None:
    """Delete the least recently used programs until those left total at most ``limit``
    bytes (default :data:`MAX_BYTES`)."""
    limit = MAX_BYTES if limit is None else limit
    try:
        files = [(p.stat().st_mtime, p.stat().st_size, p) for p in where.glob(f"*{SUFFIX}")]
    except OSError:
        return
    total = sum(size for _, size, _ in files)
    for _, size, p in sorted(files, key=lambda f: f[0]):
        if total <= limit:
            break
        try:
            p.unlink()
            total -= size
        except OSError:
            pass
