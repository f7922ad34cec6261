"""Where jaxsph keeps what it can reuse between runs: relaxed glasses and compiled steps.

``$JAXSPH_CACHE`` if set, else ``$XDG_CACHE_HOME/jaxsph`` (``~/.cache/jaxsph`` where that is
unset). The command line turns on JAX's persistent compilation cache there (``xla/``) by
default, so that a second run of a scene, or a run that re-allocates its neighbour list to a
size seen before, loads its compiled programs instead of compiling them again;
``JAXSPH_COMPILE_CACHE=0`` or ``--no-compile-cache`` turns it off. In Python, call
:func:`enable_compilation_cache` yourself (it changes JAX's global configuration, so
importing jaxsph does not).

jax 0.10.1's CPU loader prints an error-level line for every machine feature of every cached
program it loads (``cpu_aot_loader.cc``: tuning features such as ``+prefer-no-gather`` that
the host's CPU description lacks), even on the machine that wrote it; the programs load and
run correctly. The ``jaxsph`` command drops those lines, and only those, from its standard
error (:func:`drop_loader_lines`).
"""

from __future__ import annotations

import os
from pathlib import Path


def cache_dir() -> Path:
    """The cache directory of jaxsph (created on demand by the writers)."""
    if os.environ.get("JAXSPH_CACHE"):
        return Path(os.environ["JAXSPH_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "jaxsph"


def enable_compilation_cache(path: str | Path | None = None,
                             min_compile_seconds: float = 0.0,
                             keep_programs: bool = True) -> Path | None:
    """Turn on JAX's persistent compilation cache (programs that took longer than
    ``min_compile_seconds`` to compile; by default every program). Returns the directory,
    or None where it cannot be created (the run goes on without a cache).

    With ``keep_programs`` the run's own programs (the step chunk, the first h solve, the
    bootstrap) are also kept whole, beside it in ``programs/`` (or ``<path>-programs``), so
    that a later run loads them without tracing them (:mod:`jaxsph.programs`).

    Every program, not only the long compilations: the set-up's many small ones (the list
    allocation, the first h solve, the bootstrap) added about 1 s to a second ``jaxsph run
    sod`` when only those over 0.5 s were kept (``benchmarks/bench_cli_sod.py``, medians of
    3: the process 6.25 s -> 5.20 s, setup 1.62 s -> 0.96 s); the default Sod run keeps 30
    files, 0.5 MB."""
    import jax

    where = Path(path) if path is not None else cache_dir() / "xla"
    try:
        where.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", str(where))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_seconds))
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    if keep_programs:
        from jaxsph.programs import keep_programs as keep

        keep(cache_dir() / "programs" if path is None else where.with_name(where.name
                                                                            + "-programs"))
    return where


LOADER_LINE = b"cpu_aot_loader.cc"


# The filter: standard input to standard output, line by line, less the loader's lines.
_FILTER = (
    "import sys\n"
    "src, dst = sys.stdin.buffer, sys.stdout.buffer\n"
    "for line in src:\n"
    "    if {marker!r} not in line:\n"
    "        dst.write(line)\n"
    "        dst.flush()\n")


def drop_loader_lines() -> None:
    """Route file descriptor 2 through a pipe to a small filter process that forwards every
    line except the CPU loader's feature warnings (:data:`LOADER_LINE`) to the real standard
    error, for the rest of the process (the command line's entry point calls it; a library
    must not).

    The filter is a process of its own, so that what a process that aborts writes last
    (XLA's fatal errors: an unknown flag in ``XLA_FLAGS``, a failed check) still reaches
    the terminal: a thread of the aborting process dies with its pipe's content. The filter
    ignores SIGINT (a Ctrl-C reaches the whole process group), and ends when the last
    writer closes the pipe. At exit the pipe is closed and the filter waited for, so nothing
    written before is lost."""
    import atexit
    import signal
    import subprocess
    import sys

    try:
        real = os.dup(2)
        read, write = os.pipe()
    except OSError:
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)  # inherited: the filter ignores it
    try:
        child = subprocess.Popen([sys.executable, "-S", "-E", "-c",
                                  _FILTER.format(marker=LOADER_LINE)],
                                 stdin=read, stdout=real, close_fds=True)
    except OSError:
        os.close(read)
        os.close(write)
        os.close(real)
        return
    finally:
        signal.signal(signal.SIGINT, old)
    os.close(read)
    sys.stderr.flush()
    os.dup2(write, 2)
    os.close(write)

    def close():
        try:
            sys.stderr.flush()
        except (OSError, ValueError):
            pass
        os.dup2(real, 2)  # the pipe's last writer closes: the filter sees its end
        try:
            child.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            pass

    atexit.register(close)
