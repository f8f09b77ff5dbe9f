"""Where runs happen: host CPU devices, XLA's CPU fusion and code generation, the persistent compilation
cache, several hosts.

Batches are sharded along their leading axis over every device JAX sees (see
``rollout.batch_mesh``). On a CPU, XLA shows one device that mostly runs on one
core; ``use_host_devices()`` splits the host into one device per core, which is
how the batch reaches every core (measured: benchmarks/throughput.py). It must
run before JAX creates its backends, so command-line tools call it first.

Several hosts: start one process per host and call ``init_distributed()``
(coordinator address, process count and id, or the cluster's environment) before
any JAX computation; ``jax.devices()`` then lists every host's devices, the
batch mesh spans them all, and each process passes the same full inputs (same
seed): the shards it owns are cut from them. ``evaluate`` gathers the results to
every process (``rollout.to_host``); docs/cluster.md.
"""

from __future__ import annotations

import os
import re

import jax


def backends_started() -> bool:
    """Whether JAX has created its backends (XLA has then read XLA_FLAGS, and the device count is fixed).

    Every device query goes through ``jax.extend.backend.get_backend``, which
    caches the backend it creates: an empty cache means none exists yet."""
    from jax.extend import backend

    return backend.get_backend.cache_info().currsize > 0


def init_distributed(coordinator: str | None = None, num_processes: int | None = None, process_id: int | None = None):
    """``jax.distributed.initialize`` for several processes, one or more per host.

    Arguments left None come from the cluster's environment (Slurm, Open MPI and
    TPU are detected by JAX). Cross-process communication on CPU goes through
    gloo (``jax_cpu_collectives_implementation``), chosen here before the
    backends start: the simulation itself needs none (every sample is its own),
    only ``rollout.to_host``'s gather of the results and one barrier of the
    Monte Carlo runner do. Call it after ``use_host_devices`` and before any
    JAX computation."""
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes, process_id=process_id)


def use_host_devices(n: int | None = None) -> int:
    """Expose ``n`` CPU devices (default: one per core) if JAX has not started yet.

    Returns the device count that will be used. Has no effect (and returns the
    current count) once JAX's backends exist, or when XLA_FLAGS already sets it.
    """
    if backends_started():
        return jax.device_count()
    flags = os.environ.get("XLA_FLAGS", "")
    m = re.search(r"--xla_force_host_platform_device_count=(\d+)", flags)
    if m:
        return int(m.group(1))
    n = n or os.cpu_count() or 1
    os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()
    return n


# XLA's CPU backend leaves multi-output fusion off unless asked. Without it, a
# value that several fusions consume is recomputed inside each of them rather
# than computed once: in jax.checkpoint's residual-recording loop, each of the
# about 150 residuals a step stores gets its own fusion with the upstream stage
# arithmetic copied in. tests/test_devices.py checks that the gradient's loops
# do clearly less arithmetic with it; benchmarks/tricks.py measures what it buys
# on the main paths (docs/performance.md).
CPU_FUSION_KEY = "xla_cpu_use_multi_output_fusion"

# Two more of XLA's CPU compiler options, both off by default, set in XLA_FLAGS:
# - 512-bit vectors where the host has AVX-512 (XLA emits 256-bit ones unless
#   told): the forward takes less time with it (benchmarks/dev/codegen_flags.py).
# - copy insertion by region analysis: without it XLA copied every loop-carried
#   value of the gradient's recording loop (adjoint) once per step, ring buffer
#   included (about 50 KB a step at batch 128), because that loop reads the carry
#   into its packed row with no data dependence on the step that overwrites it.
#   Region analysis proves the order and drops the copies, the same values bit
#   for bit, and the gradient takes less time (benchmarks/dev/codegen_flags.py).
# XLA aborts the process on an XLA_FLAGS entry it does not parse, and a name in
# its binary is not proof that it parses (xla_cpu_disable_loop_unrolling is
# there and aborts), so the flags go in by default only on the jaxlib series
# where both were seen to parse and pay, and then only if the binary names them.
CPU_CODEGEN_FLAGS = {
    "xla_cpu_prefer_vector_width": "512",
    "xla_cpu_copy_insertion_use_region_analysis": "true",
}
CPU_CODEGEN_JAXLIB = ((0, 10),)  # (major, minor) series checked: 0.10.2


def use_cpu_codegen_flags() -> list[str]:
    """Set ``CPU_CODEGEN_FLAGS`` in XLA_FLAGS, if JAX has not started yet.

    ``runtime.configure(cpu_flags=True)`` calls this; ``DSUDE_JAX_CPU_CODEGEN=0`` opts out, and
    ``=1`` also tries them on a jaxlib outside ``CPU_CODEGEN_JAXLIB`` (at the risk
    of XLA aborting on one it no longer parses). A flag already in XLA_FLAGS
    keeps the user's value; the vector width is left alone on a host without
    AVX-512, and a flag the installed jaxlib's binary does not name is skipped.
    Returns the flags in effect from this list.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    have = [k for k in CPU_CODEGEN_FLAGS if f"--{k}=" in flags]
    choice = os.environ.get("DSUDE_JAX_CPU_CODEGEN")
    if choice == "0" or backends_started():
        return have
    if jaxlib_series() not in CPU_CODEGEN_JAXLIB and choice != "1":
        return have
    for key, value in CPU_CODEGEN_FLAGS.items():
        if key in have or not _xla_knows(key):
            continue
        if key == "xla_cpu_prefer_vector_width" and not _host_has_avx512():
            continue
        flags = f"{flags} --{key}={value}".strip()
        have.append(key)
    os.environ["XLA_FLAGS"] = flags
    return have


def jaxlib_series() -> tuple[int, int] | None:
    """The installed jaxlib's (major, minor), None if its version string does not start so."""
    import jaxlib

    m = re.match(r"(\d+)\.(\d+)", jaxlib.__version__)
    return (int(m.group(1)), int(m.group(2))) if m else None


def _xla_knows(flag: str) -> bool:
    """Whether a shared library of the installed jaxlib contains the flag's name."""
    import mmap

    import jaxlib

    root = os.path.dirname(jaxlib.__file__)
    for dirpath, _, files in os.walk(root):
        for name in files:
            path = os.path.join(dirpath, name)
            if ".so" not in name or os.path.getsize(path) < 1_000_000:
                continue
            with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as m:
                if m.find(flag.encode()) >= 0:
                    return True
    return False


def _host_has_avx512() -> bool:
    try:
        with open("/proc/cpuinfo") as f:
            return " avx512f" in f.read()
    except OSError:  # not Linux: leave XLA's default
        return False


def use_cpu_multi_output_fusion() -> bool:
    """Ask XLA's CPU compiler for multi-output fusion, if JAX has not started yet.

    ``runtime.configure(cpu_flags=True)`` calls this; ``DSUDE_JAX_CPU_FUSION=0`` opts out. It
    adds the key to ``--xla_backend_extra_options`` in XLA_FLAGS (joining a
    value the user set), which other backends ignore. Returns whether the
    option is in effect for this process: False when opted out, or when JAX's
    backends already existed without it (XLA reads its flags once).
    """
    return _add_backend_option(CPU_FUSION_KEY, opt_out="DSUDE_JAX_CPU_FUSION")


# XLA's CPU runtime runs a loop body kernel by kernel ("thunks"), with a fixed
# cost per kernel that is large next to a rollout step's arithmetic at a few
# hundred samples. A while loop whose body touches fewer bytes than this
# threshold is instead compiled into one function (XLA's
# SmallWhileLoopHoistingPass), unless it holds an op that form cannot emit,
# such as a scatter; at XLA's default threshold none of our loops qualifies
# (tests/test_devices.py). The forward runs faster this way (benchmarks/tricks.py
# measures it on the main paths; docs/performance.md). But the
# one-function form is slow for a loop that stacks several per-step outputs:
# XLA fuses their writes into multi-output fusions that it does not update in
# place there, so every step copies the whole stack (simulate saving every step,
# or jax.checkpoint's residual recording as one kernel, become many times
# slower). So our loops write one packed buffer per step each
# (adjoint, rollout.simulate), and reverse mode through simulate keeps its
# recording loop kernel by kernel (actuator.delay_write). Another program's
# loops in the same process get no such care, hence opt-in: the command-line
# tools and benchmarks turn it on.
CPU_LOOP_KEY = "xla_cpu_small_while_loop_byte_threshold"
CPU_LOOP_BYTES = 100_000_000


def use_cpu_loop_kernels() -> bool:
    """Let XLA's CPU compiler build each small while loop into one kernel, if JAX has not started yet.

    ``runtime.configure(loop_kernels=True)`` calls it: ``tuning/tune.py``,
    ``tuning/montecarlo.py`` and the benchmarks, before any JAX computation; ask
    for it yourself for the same speed in your own scripts, when your own JAX
    loops in that process do not stack large outputs (see above).
    ``DSUDE_JAX_CPU_LOOPS=0`` turns the call into a no-op. Returns whether the
    option is in effect.
    """
    global _loop_kernels
    _loop_kernels = _add_backend_option(CPU_LOOP_KEY, CPU_LOOP_BYTES, opt_out="DSUDE_JAX_CPU_LOOPS")
    return _loop_kernels


_loop_kernels = False  # what the last use_cpu_loop_kernels call put in effect


# The tuner's linear checks (numpy eigenvalues, on the host) run while XLA simulates
# (studies.tuning.Tuner.step), and OpenBLAS's own threads then spin against XLA's
# (benchmarks/dev/tune_step.py). numpy has loaded OpenBLAS by the time a program can ask, so
# an environment variable set then comes too late: threadpoolctl sets the loaded library's.
BLAS_ENV = ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "OMP_NUM_THREADS")


def limit_blas_threads(n: int = 1) -> int | None:
    """Let numpy's BLAS use at most ``n`` threads in this process, unless the user set a count
    in the environment (``BLAS_ENV``: theirs wins). Returns the limit set, or None."""
    if any(os.environ.get(k) for k in BLAS_ENV):
        return None
    from threadpoolctl import threadpool_limits

    n = int(n)
    threadpool_limits(limits=n, user_api="blas")
    return n


class PerformanceWarning(UserWarning):
    """A call runs several times slower than it would with the tools' process settings."""


# A batch at least this large on the CPU, without the tools' process settings, gets one warning.
SLOW_BATCH = 256
_warned_unconfigured = False


def warn_if_unconfigured(batch: int, devices) -> None:
    """Once per process: a large CPU batch run with one device of several cores, or without
    the CPU compiler options (``use_cpu_multi_output_fusion``), takes several times as long
    as with ``runtime.configure(**runtime.CLI)``
    (benchmarks/unconfigured.py). Those settings are process flags that XLA reads once, at
    start-up, so the engine cannot take them itself: the warning gives the line to add."""
    global _warned_unconfigured
    if _warned_unconfigured or batch < SLOW_BATCH or devices[0].platform != "cpu":
        return
    one_core = len(devices) == 1 and (os.cpu_count() or 1) > 1
    if not (one_core or CPU_FUSION_KEY not in os.environ.get("XLA_FLAGS", "")):
        return
    _warned_unconfigured = True
    import warnings

    warnings.warn(
        f"dsude_jax: a batch of {batch} on the CPU without the tools' process settings runs several times "
        "slower; put `dsude_jax.runtime.configure(**dsude_jax.runtime.CLI)` at the top of the script or "
        "notebook, before anything runs JAX (docs/performance.md)",
        PerformanceWarning,
        stacklevel=4,
    )


def loop_kernels_configured() -> bool:
    """Whether this process asked for the CPU loop kernels (``use_cpu_loop_kernels``) and got them."""
    return _loop_kernels


def _add_backend_option(key: str, value=None, opt_out: str = "") -> bool:
    """Add ``key`` (``key=value``) to ``--xla_backend_extra_options`` in XLA_FLAGS.

    True if it is there already or was added; False if the environment
    variable ``opt_out`` is "0" or JAX's backends already exist.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if key in flags:
        return True
    if os.environ.get(opt_out) == "0" or backends_started():
        return False
    option = key if value is None else f"{key}={value}"
    m = re.search(r"--xla_backend_extra_options=(\S*)", flags)
    if m:
        joined = f"{m.group(1)},{option}" if m.group(1) else option
        flags = flags[: m.start(1)] + joined + flags[m.end(1) :]
    else:
        flags = f"{flags} --xla_backend_extra_options={option}".strip()
    os.environ["XLA_FLAGS"] = flags
    return True


def enable_compilation_cache(path: str | None = None) -> str | None:
    """Turn on JAX's persistent compilation cache so a second process skips compiling.

    Default folder: ``$DSUDE_JAX_CACHE`` or ``~/.cache/dsude_jax/xla``; set
    ``DSUDE_JAX_CACHE=0`` to leave it off. A cache the user configured is kept.
    """
    if jax.config.jax_compilation_cache_dir:
        return jax.config.jax_compilation_cache_dir
    env = os.environ.get("DSUDE_JAX_CACHE")
    if env == "0":
        return None
    path = (
        path
        or env
        or os.path.join(os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "dsude_jax", "xla")
    )
    os.makedirs(path, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", path)
    # Cache anything that took over a quarter second: our programs' compiles take far longer.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.25)
    return path
