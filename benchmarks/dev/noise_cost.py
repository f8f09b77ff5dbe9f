"""What the Monte Carlo population costs: evaluations/s of one batch with and without its parts.

Same batch size, same gains (Table 1), paper scenario, all host devices, in one
process: a clean batch (only the inertia batched), the default population,
the population without its random inputs (sensor noise and band-limited
torque set to zero), and the random inputs alone. Best of 3 after compiling.
Then the draws alone, per sample and step on one device, a scan of 4000
periods x 128 keys: the simulator's stream (``noise.normals``: five Threefry
blocks, Box-Muller, with XLA's sin and cos as below batch 32 and with
``trig.sincos`` as from 32 on) beside ``jax.random.normal(fold_in(key, m), (3, 3))``.

    python benchmarks/dev/noise_cost.py [--batch 4096]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=4096)
    args = ap.parse_args()

    import dsude_jax as dj

    dj.runtime.configure(**dj.runtime.CLI)
    import jax
    import numpy as np

    from dsude_jax import uncertainty as U

    warnings.simplefilter("ignore", dj.DtWarning)
    B = args.batch
    sc = dj.paper_scenario(noise_period=5e-3, max_delay_steps=16)
    g = dj.DSUDEGains.table1()
    print(f"jax {jax.__version__}, {jax.device_count()} {jax.devices()[0].platform} devices; batch {B}, dt {sc.dt}")
    draws, keys = U.sample_batch(U.default_population(), sc, 0, np.arange(B))
    full = U.apply(sc, draws, keys)
    quiet = full.replace(Theta_noise=0.0, omega_noise=0.0, tau_noise=0.0)
    J = np.broadcast_to(np.asarray(sc.J), (B, 3))
    cases = {
        "clean batch (J batched only)": sc.replace(J=J),
        "default population": full,
        "population without random inputs": quiet,
        "random inputs only (sensor + OU)": sc.replace(
            J=J, Theta_noise=1e-3, omega_noise=1e-2, tau_noise=0.01, noise_seed=keys
        ),
    }
    for name, s in cases.items():
        jax.block_until_ready(dj.evaluate(s, g).rms)
        ts = []
        for _ in range(3):
            t0 = time.perf_counter()
            jax.block_until_ready(dj.evaluate(s, g).rms)
            ts.append(time.perf_counter() - t0)
        print(f"  {name:36s} {B / min(ts):7.0f} eval/s")

    import jax.numpy as jnp

    from dsude_jax.model import noise

    def jax_random(kd, m):
        return jax.random.normal(jax.random.fold_in(jax.random.wrap_key_data(kd), m), (3, 3), jnp.float32)

    def stream(kd, m):
        return noise.normals(kd, m, jnp.float32)

    def stream_fast(kd, m):
        return noise.normals(kd, m, jnp.float32, fast_trig=True)

    kd = jnp.tile(noise.seed_key(np.arange(128))[None], (16, 1, 1))
    steps = 4000
    per = {}
    for name, draw in [
        ("jax.random.normal + fold_in", jax_random),
        ("noise.normals, XLA sin/cos (batch < 32)", stream),
        ("noise.normals, trig.sincos (batch >= 32)", stream_fast),
    ]:

        def one(k, draw=draw):
            body = lambda c, m: (c + draw(k, m), None)  # noqa: E731
            return jax.lax.scan(body, jnp.zeros((3, 3)), jnp.arange(steps))[0]

        f = jax.jit(lambda K, one=one: jax.lax.map(jax.vmap(one), K))  # kd lives on device 0: runs there
        f(kd).block_until_ready()
        ts = []
        for _ in range(3):
            t0 = time.perf_counter()
            f(kd).block_until_ready()
            ts.append(time.perf_counter() - t0)
        per[name] = min(ts) / (kd.shape[0] * kd.shape[1] * steps)
        print(f"  draws alone, {name:42s} {per[name] * 1e9:6.1f} ns per sample-step (9 normals, 1 device)")
    a, b, c = per.values()
    print(f"  jax.random / simulator's stream: {a / b:.2f}x with XLA's sin and cos, {a / c:.2f}x with trig.sincos")


if __name__ == "__main__":
    main()
