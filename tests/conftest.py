"""Tests run as users do (JAX's default, x64 off) unless they check numbers in float64 and say
so (the x64 marker); accidental rank promotion raises."""

import os
import warnings

import jax
import pytest

import dsude_jax as dj
from dsude_jax.sim.devices import CPU_CODEGEN_JAXLIB, jaxlib_series

jax.config.update("jax_numpy_rank_promotion", "raise")

# XLA's legacy CPU emitters: the same arithmetic as its default fusion emitters up to float32
# regrouping, and quicker to compile, which is most of this suite's time (slower to run, so not
# for the tools). The users' emitters stay checked: the notebooks, the identify runs and the
# CPU-options processes run without it (test_devices holds their numbers to this process's).
# Only on the jaxlib series whose flags devices.py checks (XLA aborts on a flag it does not know).
if jaxlib_series() in CPU_CODEGEN_JAXLIB and "xla_cpu_use_fusion_emitters" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --xla_cpu_use_fusion_emitters=false".strip()

# The suite runs with the XLA CPU options, the compilation cache and the one BLAS thread the
# tools use (importing dsude_jax sets nothing; two workers share the cores, and a second BLAS
# thread only spins against the other); the subprocess tests configure their own.
dj.runtime.configure(cpu_flags=True, compilation_cache=True, blas_threads=1)


def host_devices_env(n: int) -> dict:
    """This process's environment, its XLA flags included, with ``n`` host CPU devices: for a
    subprocess whose numbers are compared with this process's."""
    flags = os.environ.get("XLA_FLAGS", "")
    return dict(os.environ, XLA_FLAGS=f"{flags} --xla_force_host_platform_device_count={n}".strip())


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
