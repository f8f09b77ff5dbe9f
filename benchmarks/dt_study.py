"""Accuracy of the fixed-step rollout vs dt, per integrator: the evidence behind DT_RATE.

For each gain set and integrator, prints dt * |fastest closed-loop mode| and
the worst relative error of the 14-16 s RMS and of the peak |error| after 5 s
against the dt -> 0 limit (RK4 at dt = 5e-5, itself ~1e-9 from its own limit),
in float64. The accuracy bar is 0.5%. Run: python benchmarks/dt_study.py [--quick]
"""

import argparse
import platform
import warnings

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

import dsude_jax as dj  # noqa: E402
from dsude_jax.sim.scenario import batch_loop_rate, prepare  # noqa: E402

warnings.simplefilter("ignore", dj.DtWarning)
dj.runtime.configure(cpu_flags=True, compilation_cache=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="RK4 only, fewer dt values")
    args = ap.parse_args()
    print(f"# {platform.node()} {platform.processor() or platform.machine()}, jax {jax.__version__}, float64")
    cases = [
        ("table1", dj.DSUDEGains.table1(), "dsude"),
        ("rdsude", dj.DSUDEGains.table1(), "rdsude"),
        ("table3", dj.DSUDEGains.table3(), "dsude"),
    ]
    integrators = ["rk4"] if args.quick else ["rk4", "rk3", "heun", "euler"]
    dts = [1e-2, 5e-3, 2.5e-3, 1e-3, 5e-4] if args.quick else [1e-2, 5e-3, 2.5e-3, 1e-3, 5e-4, 2.5e-4]
    print(f"{'case':8s} {'integ':6s} {'dt':>8s} {'dt*rate':>8s} {'status':>7s} {'rms err':>9s} {'peak err':>9s}")
    for name, g, c in cases:
        sc = dj.paper_scenario(dtype="float64", dt_check="off")
        rate = batch_loop_rate(prepare(sc, g, c).params, c)
        ref = dj.evaluate(sc.replace(dt=5e-5), g, c)
        for integ in integrators:
            for dt in dts:
                m = dj.evaluate(sc.replace(dt=dt, integrator=integ), g, c)
                ok = int(m.status) == 0
                er = np.max(np.abs(np.asarray(m.rms) / ref.rms - 1)) if ok else np.inf
                ep = np.max(np.abs(np.asarray(m.peak) / ref.peak - 1)) if ok else np.inf
                print(
                    f"{name:8s} {integ:6s} {dt:8.1e} {dt * rate:8.3f} {int(m.status):7d} {er:9.2e} {ep:9.2e}",
                    flush=True,
                )


if __name__ == "__main__":
    main()
