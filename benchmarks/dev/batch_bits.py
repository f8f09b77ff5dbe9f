"""Whether a sample's simulated values depend on how many samples its device runs in one call.

The first four airframes of a batch of the default population (the Monte Carlo check's
scenario, Table 1's gains), simulated on one device in batches of each size: which sizes give
them the same metrics bit for bit, and the largest difference from the largest batch. Every
size here takes trig.sincos (``scenario.FAST_TRIG_FROM`` is set to 1), so only the code XLA
generates for the batch differs. Layouts that keep each device's share at sizes of one group
keep the tune job's report bit for bit; others change its last bits (docs/performance.md).

    python benchmarks/dev/batch_bits.py [SIZES]   # default 4,8,16,32,64,128
"""

import sys

import numpy as np

import dsude_jax as dj

dj.runtime.configure(**dj.runtime.CLI)
import jax  # noqa: E402

from dsude_jax import tune  # noqa: E402
from dsude_jax.sim import scenario as scenario_mod  # noqa: E402
from dsude_jax.studies import montecarlo as mc  # noqa: E402
from dsude_jax.studies import uncertainty as U  # noqa: E402
from dsude_jax.tune import problem  # noqa: E402

sizes = [int(x) for x in (sys.argv[1] if len(sys.argv) > 1 else "4,8,16,32,64,128").split(",")]
scenario_mod.FAST_TRIG_FROM = 1  # one sin and cos for every size
jb = problem.resolve(tune.TuneConfig.preset("paper"))
sc = problem.mc_scenario(jb)
sc = sc.replace(max_delay_steps=mc.max_delay_steps(jb.pop, sc, sc.dt))
draws, keys = U.sample_batch(jb.pop, sc, 0, np.arange(max(sizes)))
first = {}
for n in sizes:
    batch = U.apply(sc, {k: np.asarray(v)[:n] for k, v in draws.items()}, keys[:n])
    m = dj.evaluate(batch, dj.DSUDEGains.table1(), "dsude", jax.local_devices()[:1])
    first[n] = np.stack([np.asarray(m.peak)[:4], np.asarray(m.rms)[:4]])
groups = []
for n in sizes:
    g = next((g for g in groups if np.array_equal(first[g[0]], first[n])), None)
    if g:
        g.append(n)
    else:
        groups.append([n])
top = first[max(sizes)]
print("batches alike bit for bit: " + "; ".join(", ".join(map(str, g)) for g in groups))
for g in groups:
    d = np.abs(first[g[0]] - top) / np.maximum(np.abs(top), 1e-30)
    print(f"  {', '.join(map(str, g))}: largest relative difference from batch {max(sizes)}: {d.max():.1e}")
