"""Tests run as users do (JAX's default, x64 off) unless they check numbers in float64 and say
so (the x64 marker); accidental rank promotion raises."""

import contextlib
import os
import signal
import threading
import time
import warnings

import jax
import pytest

import dsude_jax as dj
from dsude_jax.sim.devices import CPU_CODEGEN_JAXLIB, jaxlib_series

jax.config.update("jax_numpy_rank_promotion", "raise")

# XLA's legacy CPU emitters and its lowest backend optimisation: the same arithmetic as the
# users' default fusion emitters at full optimisation up to float32 regrouping and contraction,
# and quicker to compile, which is most of this suite's time (slower to run, so never for the
# tools). The users' settings stay checked: the notebooks, the identify runs and the CPU-options
# processes run without these (test_devices holds their numbers to this process's). Only on the
# jaxlib series whose flags devices.py checks (XLA aborts on a flag it does not know).
SUITE_XLA_FLAGS = "--xla_cpu_use_fusion_emitters=false --xla_backend_optimization_level=0"
if jaxlib_series() in CPU_CODEGEN_JAXLIB and "xla_cpu_use_fusion_emitters" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {SUITE_XLA_FLAGS}".strip()

# The suite runs with the XLA CPU options, the compilation cache and the one BLAS thread the
# tools use (importing dsude_jax sets nothing; two workers share the cores, and a second BLAS
# thread only spins against the other); the subprocess tests configure their own.
dj.runtime.configure(cpu_flags=True, compilation_cache=True, blas_threads=1)
# JAX's backend starts here, with these flags and one CPU device: a command's main run in this
# process (the Ctrl-C tests) asks for host devices, which would otherwise take effect when it
# happens to be a worker's first use of JAX.
jax.devices()


def host_devices_env(n: int) -> dict:
    """This process's environment, its XLA flags included, with ``n`` host CPU devices: for a
    subprocess whose numbers are compared with this process's."""
    flags = os.environ.get("XLA_FLAGS", "")
    return dict(os.environ, XLA_FLAGS=f"{flags} --xla_force_host_platform_device_count={n}".strip())


@contextlib.contextmanager
def ctrl_c_when(path, timeout: float = 240.0):
    """While the block runs (a command's main, in this process), send this process SIGINT, as
    Ctrl-C does, once ``path`` exists."""
    done = threading.Event()

    def watch():
        deadline = time.time() + timeout
        while not done.is_set() and time.time() < deadline:
            if path.exists():
                os.kill(os.getpid(), signal.SIGINT)
                return
            time.sleep(0.05)

    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    try:
        yield
    finally:
        done.set()
        thread.join()


@pytest.fixture(autouse=True)
def _precision(request):
    """jax_enable_x64 for a test marked x64 (module-scoped fixtures of such modules set it
    themselves), the users' default for the rest."""
    if request.node.get_closest_marker("x64") is None:
        yield
    else:
        with jax.enable_x64(True):
            yield


@pytest.fixture(autouse=True)
def _quiet_dt_warning():
    # Tests that care about DtWarning assert it explicitly with pytest.warns.
    # The suite runs without host devices on purpose (see above); the warning about that
    # is tested on its own (test_devices.py).
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", dj.DtWarning)
        warnings.simplefilter("ignore", dj.devices.PerformanceWarning)
        yield


@pytest.fixture
def run_main(capsys):
    """A command's ``main(argv)`` in this process: its return code and stderr's non-blank lines."""

    def run(main, argv):
        rc = main(argv)
        return rc, [line for line in capsys.readouterr().err.strip().splitlines() if line.strip()]

    return run


def pytest_collection_modifyitems(config, items):
    """Under xdist's worksteal (pyproject's addopts), each of n workers starts on a contiguous
    n-th of this order and, out of work, takes tests from the end of another's. Each n-th here
    starts with its part of the slow tests (subprocesses, notebooks: the long ones) and ends with
    fast ones, so that what is left at the end is short and can be shared."""
    workers = getattr(config, "workerinput", {}).get("workercount", 1)  # 1 outside xdist's workers
    if workers < 2:
        return

    def shares(seq):  # how worksteal splits its pending tests among idle workers
        out = []
        for i in range(workers):
            k = len(seq) // (workers - i)
            out.append(seq[:k])
            seq = seq[k:]
        return out

    slow = [it for it in items if it.get_closest_marker("slow")]
    fast = [it for it in items if not it.get_closest_marker("slow")]
    order = []
    for s, n in zip(shares(slow), map(len, shares(items))):
        order += s + fast[: n - len(s)]
        fast = fast[n - len(s) :]
    items[:] = order
