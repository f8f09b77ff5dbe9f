"""What ``trig.sincos`` buys: the rollout with it and with XLA's sin and cos, in one process.

For each batch size, compiles the forward (and with --gradient the reverse-mode
gradient) of the summed 14-16 s RMS of the paper scenario on one device twice,
with the kinematics' sin and cos from ``trig.sincos`` and from XLA
(``scenario.FAST_TRIG_FROM`` set before each trace), then times the two
alternately for --seconds per batch size and prints medians and their ratio.
Alternating in one process is what makes a 10% difference visible on a noisy
shared CPU. Also times sin + cos of a large array both ways.

    python benchmarks/dev/trig_cost.py [--batches 1 4 16 32 64 256] [--seconds 10] [--gradient]
"""

import argparse
import os
import platform
import statistics
import time
import warnings


def _alternate(fns, seconds):
    import jax

    ts = [[] for _ in fns]
    end = time.perf_counter() + seconds
    while time.perf_counter() < end or len(ts[0]) < 5:
        for t, (f, x) in zip(ts, fns):
            t0 = time.perf_counter()
            jax.block_until_ready(f(x))
            t.append(time.perf_counter() - t0)
    return [statistics.median(t) for t in ts], len(ts[0])


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 4, 16, 32, 64, 256])
    ap.add_argument("--seconds", type=float, default=10.0, help="alternating timing per batch size and pass")
    ap.add_argument("--gradient", action="store_true", help="also the gradient w.r.t. the 24 gains")
    args = ap.parse_args()
    import dsude_jax as dj

    dj.runtime.configure(loop_kernels=True, cpu_flags=True, compilation_cache=True)
    import jax
    import jax.numpy as jnp
    import numpy as np

    from dsude_jax.model.trig import sincos
    from dsude_jax.sim import scenario

    warnings.simplefilter("ignore", dj.DtWarning)
    sc = dj.paper_scenario()
    dev = jax.devices()[:1]
    print(
        f"# {platform.node()}: {os.cpu_count()} CPUs; jax {jax.__version__}; one device; paper scenario "
        f"{sc.T:g} s at dt = {sc.dt:g} s, {sc.integrator}, {sc.dtype}; CPU loop kernels on; "
        f"medians of alternating runs; the rollout's own choice: sincos from batch {scenario.FAST_TRIG_FROM}"
    )
    x = jnp.asarray(np.random.default_rng(0).uniform(-3.0, 3.0, 4_000_000), jnp.float32)
    (t_fast, t_xla), n = _alternate(
        [(jax.jit(lambda x: jnp.add(*sincos(x))), x), (jax.jit(lambda x: jnp.sin(x) + jnp.cos(x)), x)], 3.0
    )
    per = 1e9 / x.size
    print(f"sin + cos of 4e6 float32: sincos {t_fast * per:.2f} ns/element, XLA {t_xla * per:.2f} ({n} runs)")
    print(f"{'pass':9s} {'batch':>6s} {'sincos [ms]':>12s} {'XLA [ms]':>10s} {'sincos / XLA':>13s} {'runs':>5s}")
    default_from = scenario.FAST_TRIG_FROM
    for B in args.batches:
        rng = np.random.default_rng(0)
        g = dj.DSUDEGains(
            *(jnp.asarray(v * np.exp(rng.uniform(-0.2, 0.2, (B, 3))), jnp.float32) for v in dj.DSUDEGains.table1())
        )
        loss = lambda g: jnp.sum(dj.evaluate(sc, g, devices=dev).rms)  # noqa: E731
        passes = [("forward", loss)] + ([("gradient", jax.grad(loss))] if args.gradient else [])
        for name, fn in passes:
            fns = []
            for threshold in (0, 10**9):  # sincos at every batch size, then at none
                scenario.FAST_TRIG_FROM = threshold
                f = jax.jit(lambda g, fn=fn: fn(g))  # a new function: jit's cache would skip the trace
                jax.block_until_ready(f(g))  # traces (and reads the threshold) now
                fns.append((f, g))
            scenario.FAST_TRIG_FROM = default_from
            (t_fast, t_xla), n = _alternate(fns, args.seconds)
            print(f"{name:9s} {B:6d} {t_fast * 1e3:12.2f} {t_xla * 1e3:10.2f} {t_fast / t_xla:13.3f} {n:5d}")


if __name__ == "__main__":
    main()
