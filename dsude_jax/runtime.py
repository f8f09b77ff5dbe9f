"""Process settings, made explicit: ``import dsude_jax`` changes nothing about the process.

One call, before JAX runs anything (XLA reads its flags once, when its first
backend starts), does what a program wants of the process::

    import dsude_jax as dj
    dj.runtime.configure(host_devices=True, loop_kernels=True, cpu_flags=True, compilation_cache=True)

The command-line tools, notebooks and benchmarks call it this way (``CLI``);
a library user picks what they want. Each setting is one function in
``devices``, where its reason and measured gain are written down
(docs/performance.md):

- ``host_devices``: one JAX CPU device per core (or that many), so a batch
  reaches every core (``devices.use_host_devices``);
- ``loop_kernels``: XLA CPU's one-kernel while loops (``devices.use_cpu_loop_kernels``);
  it changes every JAX loop of the process;
- ``cpu_flags``: XLA CPU's multi-output fusion and, on the checked jaxlib
  series, its code-generation flags (``devices.use_cpu_multi_output_fusion``,
  ``devices.use_cpu_codegen_flags``); ``DSUDE_JAX_CPU_FUSION=0`` and
  ``DSUDE_JAX_CPU_CODEGEN=0`` still opt out;
- ``compilation_cache``: JAX's persistent compilation cache, True for the
  default folder (``~/.cache/dsude_jax/xla`` or ``$DSUDE_JAX_CACHE``) or a
  path (``devices.enable_compilation_cache``);
- ``blas_threads``: at most that many threads for numpy's BLAS, which the
  tuner's host-side eigenvalues use while XLA simulates; a count set in the
  environment wins (``devices.limit_blas_threads``). Unlike the XLA settings
  it takes effect whenever it is called.
"""

from __future__ import annotations

from .sim import devices

# What the command-line tools, notebooks and benchmarks ask for.
CLI = dict(host_devices=True, loop_kernels=True, cpu_flags=True, compilation_cache=True, blas_threads=1)


def configure(
    *,
    host_devices: bool | int = False,
    loop_kernels: bool = False,
    cpu_flags: bool = False,
    compilation_cache: bool | str = False,
    blas_threads: int | None = None,
) -> dict:
    """Apply the chosen process settings; returns what is in effect for each one asked for.

    Settings that go through XLA_FLAGS take effect only before JAX starts its
    backends; asked later they report False (or the current device count)."""
    done: dict = {}
    if cpu_flags:
        done["cpu_fusion"] = devices.use_cpu_multi_output_fusion()
        done["cpu_codegen"] = devices.use_cpu_codegen_flags()
    if loop_kernels:
        done["loop_kernels"] = devices.use_cpu_loop_kernels()
    if host_devices:
        done["host_devices"] = devices.use_host_devices(None if host_devices is True else int(host_devices))
    if compilation_cache:
        done["compilation_cache"] = devices.enable_compilation_cache(
            None if compilation_cache is True else str(compilation_cache)
        )
    if blas_threads:
        done["blas_threads"] = devices.limit_blas_threads(blas_threads)
    return done
