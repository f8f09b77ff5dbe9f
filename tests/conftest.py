"""Numerical checks run in float64 where they say so; accidental rank promotion raises."""

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

import warnings  # noqa: E402

import pytest  # noqa: E402

import dsude_jax as dj  # noqa: E402

# The suite runs with the XLA CPU options and the compilation cache the tools use
# (importing dsude_jax sets nothing); the subprocess tests configure their own.
dj.runtime.configure(cpu_flags=True, compilation_cache=True)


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
