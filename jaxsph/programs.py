"""Compiled programs kept whole on disk, so that a second run skips tracing them as well.

JAX's persistent compilation cache (:func:`jaxsph.cache.enable_compilation_cache`) keys a
program by its lowered module, so a run that finds its programs there still traces and
lowers each of them first: for a warm ``jaxsph run sod`` that was about 1 s of a 3.8 s
process (the step chunk's trace, lowering and load 0.7 s, the first h solve's 0.24 s, the
bootstrap's). :func:`compiled` keys a program instead by everything that determines it
without tracing it, and keeps the compiled executable itself
(:mod:`jax.experimental.serialize_executable`):

- the program's name and its static arguments' ``repr`` (the scene's
  :class:`~jaxsph.physics.Physics`, the list's :class:`~jaxsph.neighbors.NeighborSearch`,
  chunk lengths: plain frozen dataclasses of numbers, strings and tuples);
- the arguments' tree structure and every leaf's shape, dtype, weak type and placement;
- a digest of every file of the installed package (so any change to jaxsph's code, an
  editable install included, misses), the versions of Python, jax and jaxlib, the backend
  and its devices, ``XLA_FLAGS``, JAX's configuration, and the host's CPU (its features,
  since an executable compiled for one CPU need not run on another).

A key whose text holds an object's address (``at 0x``: a function or other object without a
value ``repr``) is not stable between processes; such a program is compiled as usual and not
kept. So is one over several devices. What cannot be serialized is compiled and not kept; an
unreadable or stale file is compiled again and overwritten. A loaded program is the same
executable that compiling gives, so its results are bit for bit the same
(``tests/test_programs.py``).

Programs are kept only once :func:`keep_programs` has named a directory; the command line's
cache switch (:func:`jaxsph.cache.enable_compilation_cache`) does, under ``programs/`` of the
cache directory. Without one, :func:`compiled` still reuses programs within the process.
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
COUNTS = {"loaded": 0, "compiled": 0, "kept": 0}  # this process's, for tests and benchmarks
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


def _environment() -> str:
    import jaxlib

    devices = jax.devices()
    config = sorted((k, repr(v)) for k, v in jax.config.values.items()
                    if not any(word in k for word in _UNKEYED_CONFIG))
    return repr((sys.version, jax.__version__, jaxlib.__version__,
                 devices[0].client.platform_version,
                 [(d.platform, d.device_kind) for d in devices],
                 os.environ.get("XLA_FLAGS", ""), config, _host(), source_digest()))


def _leaf(x) -> tuple | None:
    """A leaf's shape, dtype, weak type and placement; None for one over several devices."""
    sharding = getattr(x, "sharding", None)
    if sharding is not None and len(sharding.device_set) > 1:
        return None
    shape, dtype = getattr(x, "shape", None), getattr(x, "dtype", None)
    if shape is None or dtype is None:
        return (type(x).__name__, repr(x))
    return (tuple(shape), str(dtype), bool(getattr(x, "weak_type", False)),
            repr(sharding) if sharding is not None else None)


def program_key(name: str, args: tuple, statics: Any = ()) -> str | None:
    """The key :func:`compiled` keeps a program under; None where no stable key exists
    (an address in the static text, or a leaf over several devices)."""
    leaves, tree = jax.tree.flatten(args)
    described = [_leaf(x) for x in leaves]
    if any(d is None for d in described):
        return None
    text = repr((name, statics, str(tree), described))
    if " at 0x" in text:
        return None
    return hashlib.sha256((text + _environment()).encode()).hexdigest()


def compiled(name: str, fn: Callable, args: tuple, statics: Any = ()) -> Callable:
    """``jax.jit(fn).lower(*args).compile()``, loaded from the kept programs where this
    program was compiled before (in this process or, with :func:`keep_programs`, in an
    earlier one).

    Args:
        name: names the program (with ``statics``, it must fix what ``fn`` computes).
        fn: the function, of ``args`` alone (bind its static arguments first).
        args: example arguments (arrays or ``jax.ShapeDtypeStruct``).
        statics: every value ``fn`` closes over that changes the program (its ``repr`` is
            keyed).
    """
    key = program_key(name, args, statics)
    if key is not None and key in _memo:
        _memo.move_to_end(key)
        return _memo[key]
    where = programs_dir()
    path = None if key is None or where is None else where / f"{name}-{key[:40]}{SUFFIX}"
    prog = _load(path) if path is not None and path.exists() else None
    if prog is None:
        prog = jax.jit(fn).lower(*args).compile()
        COUNTS["compiled"] += 1
        if path is not None:
            _keep(prog, path)
    if key is not None:
        _memo[key] = prog
        while len(_memo) > MEMO_SIZE:
            _memo.popitem(last=False)
    return prog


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


def _load(path: Path):
    from jax.experimental import serialize_executable

    try:
        blob, in_tree, out_tree = _Unpickler(io.BytesIO(path.read_bytes())).load()
        prog = serialize_executable.deserialize_and_load(blob, in_tree, out_tree)
    except Exception:  # unreadable, truncated or from another build: compile it again
        try:
            path.unlink()
        except OSError:
            pass
        return None
    COUNTS["loaded"] += 1
    return prog


def _keep(prog, path: Path) -> None:
    from jax.experimental import serialize_executable

    try:
        with io.BytesIO() as buf:
            _Pickler(buf).dump(serialize_executable.serialize(prog))
            data = buf.getvalue()
    except Exception:  # e.g. a program holding constants: it stays unkept
        return
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)  # whole or not at all, for a run reading it beside this one
    except OSError:
        try:
            tmp.unlink()
        except OSError:
            pass
        return
    COUNTS["kept"] += 1
