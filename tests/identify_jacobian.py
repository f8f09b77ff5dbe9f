"""The identify fit's Jacobian against central differences (tests/test_identify.py runs this in
a process of its own): a 2 s log at 100 Hz of the suite's airframe, the model with the
sinusoid, the rate damping and a torque limit that clips the torque on every axis, at a point
away from the fit."""

import os
import sys

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from reference_solver import SampledFlight, write_log_csv  # noqa: E402

from dsude_jax import flightlog  # noqa: E402
from dsude_jax.studies import identify as idf  # noqa: E402

TRUTH = dict(J=(0.05, 0.062, 0.09), Ta=0.07, td=0.03, tau_d=(0.02, -0.012, 0.006))


def main(folder: str) -> None:
    path = os.path.join(folder, "short.csv")
    write_log_csv(path, SampledFlight(**TRUTH, period=1e-2, seed=0).fly(2.0))
    pb = idf.LogGrid(flightlog.read(path), 1e-2, 0.5)
    with jax.enable_x64(True):
        fn = idf._Jitted(pb, True, True, True)
        x0 = idf._x0(pb, True, np.array([18.0, 15.0, 11.0]), 0.06, np.array([0.7, 0.9, 1.1]))
        G = idf.n_global(True, True, True)
        limit = np.log(0.6 * np.abs(pb.u).max(0))
        x = np.concatenate([x0[: G - 6], [0.3, 0.2, 0.1], limit, x0[G - 6 :]])
        x = x + np.random.default_rng(0).normal(0.0, 0.01, x.size)
        sg = np.array([np.radians(0.1), np.radians(0.5)])
        J = fn.j(x, 3, sg)
        assert (np.abs(J[:, G - 3 : G]).max(0) > 0).all(), "the limit clips no torque on some axis"
        h = 1e-6
        cols = list(range(G)) + [G + 1, G + 3 * pb.S + 2, fn.P - 1]
        for i in cols:
            dx = np.zeros(x.size)
            dx[i] = h
            fd = (np.asarray(fn.r(x + dx, 3, sg)) - np.asarray(fn.r(x - dx, 3, sg))) / (2 * h)
            np.testing.assert_allclose(J[:, i], fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max(), err_msg=str(i))
    print(f"columns checked: {len(cols)}")


if __name__ == "__main__":
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        main(d)
