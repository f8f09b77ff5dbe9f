"""The tuner's linear checks with their LAPACK stacks split across threads
(``stability.per_matrix``) or in one call, on the steps of ``tune.py --preset paper``: the same
numbers (asserted), and the time per CMA-ES step and per gradient step, medians of alternating
blocks of 5 steps in one process.

    python benchmarks/dev/linalg_split.py [ROUNDS]   # default 4
"""

import statistics
import sys
import time

import numpy as np

import dsude_jax as dj

dj.runtime.configure(**dj.runtime.CLI)
from dsude_jax import tune  # noqa: E402
from dsude_jax.studies import stability as st  # noqa: E402
from dsude_jax.studies import tuning as tu  # noqa: E402
from dsude_jax.tune import problem  # noqa: E402

jb = tune.resolve(tune.TuneConfig.preset("paper"))
cfg, sc, pop = jb.cfg, jb.sc, jb.pop
tuner, method = problem.build_tuner(cfg, sc, pop)
starts = problem.starts_for(cfg, tuner, [dj.DSUDEGains.table1(), dj.DSUDEGains.table3()])
t = cfg.tuning
cmas = tu.CMASearch(tuner, popsize=t.popsize, sigma=t.sigma)
s0 = cmas.init(starts)
s0, _ = cmas.step(s0)
g0 = tuner.init(starts[:1] * t.starts)
g0, _ = tuner.step(g0)
ON, OFF = st.SPLIT_AT, 10**9
res = {}
for split in (ON, OFF):
    st.SPLIT_AT = split
    a, ia = cmas.step(s0)
    b, ib = tuner.step(g0)
    res[split] = (ia["loss"], ib["loss"], np.asarray(b.z[0]))
for x, y in zip(res[ON], res[OFF]):
    assert np.array_equal(np.asarray(x), np.asarray(y)), "split changes numbers"
print("same numbers: CMA-ES step losses, gradient step losses and z")
times = {(k, sp): [] for k in ("cma", "grad") for sp in (ON, OFF)}
for r in range(int(sys.argv[1]) if len(sys.argv) > 1 else 4):
    for sp in (ON, OFF) if r % 2 == 0 else (OFF, ON):
        st.SPLIT_AT = sp
        s, g = s0, g0
        t0 = time.perf_counter()
        for _ in range(5):
            s, _ = cmas.step(s)
        t1 = time.perf_counter()
        for _ in range(5):
            g, _ = tuner.step(g)
        t2 = time.perf_counter()
        times[("cma", sp)].append((t1 - t0) / 5)
        times[("grad", sp)].append((t2 - t1) / 5)
for k in ("cma", "grad"):
    on, off = statistics.median(times[(k, ON)]), statistics.median(times[(k, OFF)])
    print(f"{k:5s} step: split {on:.3f} s, one thread {off:.3f} s, ratio {off / on:.2f}x")
