"""Where runs happen: host CPU devices, the persistent compilation cache, several hosts.

Batches are sharded along their leading axis over every device JAX sees (see
``rollout.batch_mesh``). On a CPU, XLA shows one device that mostly runs on one
core; ``use_host_devices()`` splits the host into one device per core, which is
how the batch reaches every core (measured: benchmarks/throughput.py). It must
run before JAX creates its backends, so command-line tools call it first.

Several hosts: start one process per host with ``jax.distributed.initialize()``
(coordinator address, process count and id, or the cluster's environment) before
any JAX computation; ``jax.devices()`` then lists every host's devices, the
batch mesh spans them all, and each process passes the same full inputs (same
seed): the shards it owns are cut from them. Outputs are global arrays; use
``jax.experimental.multihost_utils.process_allgather`` to bring them to host 0.
"""

from __future__ import annotations

import os
import re

import jax


def use_host_devices(n: int | None = None) -> int:
    """Expose ``n`` CPU devices (default: one per core) if JAX has not started yet.

    Returns the device count that will be used. Has no effect (and returns the
    current count) once JAX's backends exist, or when XLA_FLAGS already sets it.
    """
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        return jax.device_count()
    flags = os.environ.get("XLA_FLAGS", "")
    m = re.search(r"--xla_force_host_platform_device_count=(\d+)", flags)
    if m:
        return int(m.group(1))
    n = n or os.cpu_count() or 1
    os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()
    return n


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
    # Our compiles take 1-10 s; cache anything that took over a quarter second.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.25)
    return path
