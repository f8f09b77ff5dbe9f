"""The environment of a benchmark's child process (benchmarks measure in fresh processes,
since XLA reads its flags and JAX fixes its devices once per process)."""

from __future__ import annotations

import os


def child_env(cpu_loops: str = "on", codegen: str = "on", xla_flags: str | None = None, **extra) -> dict:
    """``os.environ`` for a child process, with

    - no persistent compilation cache: a first call's time is compilation, not a cache hit;
    - ``cpu_loops`` "on" / "off": XLA CPU's one-kernel loops (``dsude_jax.use_cpu_loop_kernels``),
      on as the command-line tools use them;
    - ``codegen`` "on" / "off": the code-generation flags ``import dsude_jax`` chooses
      (``dsude_jax.sim.devices.CPU_CODEGEN_FLAGS``), or none;
    - ``XLA_FLAGS`` = ``xla_flags``: the user's flags as they were before ``import dsude_jax``
      added its own (a parent that imported it would otherwise pass its choices on);
    - ``extra`` variables on top.
    """
    env = dict(os.environ, DSUDE_JAX_CACHE="0", **extra)
    env.pop("XLA_FLAGS", None)
    if xla_flags:
        env["XLA_FLAGS"] = xla_flags
    env["DSUDE_JAX_CPU_LOOPS"] = "1" if cpu_loops == "on" else "0"
    if codegen == "off":
        env["DSUDE_JAX_CPU_CODEGEN"] = "0"
    elif env.get("DSUDE_JAX_CPU_CODEGEN") == "0":
        del env["DSUDE_JAX_CPU_CODEGEN"]
    return env
