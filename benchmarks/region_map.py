"""A 128 x 128 stability map with all four verdicts on the paper scenario; prints the time of each.

    python benchmarks/region_map.py [--n 128] [--out docs/figures/region_map.png]

Uses one host CPU device per core (dsude_jax.use_host_devices) for the simulated verdict.
"""

import argparse
import os
import platform
import time

import dsude_jax as dj

dj.runtime.configure(**dj.runtime.CLI)


import jax  # noqa: E402
import numpy as np  # noqa: E402

from dsude_jax import stability as st  # noqa: E402
from dsude_jax.cli import stability_plots  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=128)
    ap.add_argument("--x", default="Ts2")
    ap.add_argument("--x-range", type=float, nargs=2, default=(1e-4, 1.0))
    ap.add_argument("--y", default="Tf1")
    ap.add_argument("--y-range", type=float, nargs=2, default=(1e-3, 1.0))
    ap.add_argument("--out", default="docs/figures/region_map.png")
    args = ap.parse_args()
    print(
        f"# {platform.node()}: {os.cpu_count()} CPUs; jax {jax.__version__}, {jax.device_count()} devices; "
        f"{args.n} x {args.n} map of {args.y} vs {args.x}, other gains Table 1, paper scenario"
    )
    t0 = time.perf_counter()
    m = st.region_map(args.x, tuple(args.x_range), args.y, tuple(args.y_range), n=args.n)
    total = time.perf_counter() - t0
    print(
        "seconds per verdict: "
        + ", ".join(f"{k} {v:.1f}" for k, v in m.seconds.items())
        + f"; total {total:.1f} s (including compilation)"
    )
    for k, v in m.summary().items():
        print(f"  {k}: {v}")
    for grp in m.sim_groups:
        print(f"  simulated at dt = {grp['dt'] * 1e3:g} ms: {grp['cells']} cells, {grp['seconds']:.1f} s")
    # How far below 0 must the local (about hover) delay-aware root lie for the simulation
    # along the paper's reference to converge, and does the tuner's damping floor decide it?
    # Locally stable cells binned by alpha_td and by the least damping ratio of their dominant
    # modes (the tuner admits alpha_td < -0.25 with zeta >= 0.3, and then simulates).
    X, Y = (v.reshape(-1, 1) * np.ones(3) for v in np.meshgrid(m.x, m.y))
    g = dj.DSUDEGains(*(np.broadcast_to(np.asarray(v, float), X.shape) for v in dj.DSUDEGains.table1()))
    g = g._replace(**{args.x: X, args.y: Y})
    A0, A1, td = st.hover_loop(dj.paper_scenario(), g)
    zeta = st.least_damping(st.loop_roots(A0, A1, td, 8)).min(-1).reshape(m.alpha_td.shape)
    print("  delay-aware stable cells: cells, simulated converged; by alpha_td [1/s] and least zeta")
    edges = np.array([-np.inf, -1.0, -0.75, -0.5, -0.25, -0.1, 0.0])
    for lo, hi in zip(edges[:-1], edges[1:]):
        row = []
        for zname, zsel in (("zeta < 0.3", zeta < 0.3), ("zeta >= 0.3", zeta >= 0.3)):
            sel = (m.alpha_td >= lo) & (m.alpha_td < hi) & (m.sim != dj.Status.UNRESOLVED) & zsel
            conv = int((sel & (m.sim == dj.OK)).sum())
            row.append(f"{zname}: {int(sel.sum()):5d}, {conv:5d}")
        print(f"    [{lo:5.2f}, {hi:5.2f}): " + "; ".join(row))
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    stability_plots.regions(m).savefig(args.out, dpi=90)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
