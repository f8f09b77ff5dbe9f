"""A 128 x 128 stability map with all four verdicts on the paper scenario; prints the time of each.

    python benchmarks/region_map.py [--n 128] [--out docs/figures/region_map.png]

Uses one host CPU device per core (dsude_jax.use_host_devices) for the simulated verdict.
"""

import argparse
import os
import platform
import time

import dsude_jax as dj

dj.use_host_devices()

dj.use_cpu_loop_kernels()

import jax  # noqa: E402

from dsude_jax import stability as st  # noqa: E402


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
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    m.plot().savefig(args.out, dpi=90)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
