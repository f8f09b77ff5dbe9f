"""The numpy baselines of benchmarks/throughput.py: the stage-exact one is the same
algorithm as dsude_jax (so their speeds compare like with like), the plain one
converges at first order in dt to the same limit (why it needs a finer dt)."""

import numpy as np
import numpy_baseline  # benchmarks/, on the path by pyproject's pytest pythonpath
import pytest

import dsude_jax as dj

T, WINDOW = 3.0, (1.0, 3.0)


def _gains(B=4):
    rng = np.random.default_rng(3)
    return {
        k: v * np.exp(rng.uniform(np.log(0.8), np.log(1.25), (B, 3)))
        for k, v in dj.DSUDEGains.table1()._asdict().items()
    }


def _dsude_jax(g, dt):
    sc = dj.paper_scenario(dtype="float64", dt_check="off").replace(T=T, dt=dt, rms_window=WINDOW, peak_after=1.0)
    return np.asarray(dj.evaluate(sc, dj.DSUDEGains(**g)).rms)


@pytest.mark.x64
def test_stage_scheme_is_dsude_jax():
    g = _gains()
    rms = numpy_baseline.run(g, 4, T=T, dt=5e-3, window=WINDOW, dtype=np.float64)
    np.testing.assert_allclose(rms, _dsude_jax(g, 5e-3), rtol=1e-9)


@pytest.mark.x64
def test_plain_scheme_first_order_to_the_same_limit():
    g = _gains()
    limit = _dsude_jax(g, 1e-3)  # the stage-exact scheme here is ~1e-7 from its dt -> 0 limit
    kw = dict(T=T, window=WINDOW, dtype=np.float64, scheme="plain")
    plain = [numpy_baseline.run(g, 4, dt=dt, **kw) for dt in (5e-3, 2.5e-3)]
    err = [np.max(np.abs(rms / limit - 1)) for rms in plain]
    assert 1e-3 < err[1] < err[0]
    assert 1.5 < err[0] / err[1] < 2.5  # halving dt about halves the error: first order (RK4 alone: 16)


def test_unknown_scheme_named():
    with pytest.raises(ValueError, match="scheme"):
        numpy_baseline.run(_gains(), 4, T=0.1, scheme="rk45")
