"""Where a step of ``tune.py --preset paper`` spends its time: cProfile around N CMA-ES steps
and N gradient steps, the top functions by own time. Waiting on the split linear checks shows
as the threads' lock (``stability.per_matrix``), waiting on the simulations as jax's ``_value``.

    python benchmarks/dev/step_profile.py [N]   # default 10
"""

import cProfile
import pstats
import sys
import time

import dsude_jax as dj

dj.runtime.configure(**dj.runtime.CLI)
from dsude_jax import tune  # noqa: E402
from dsude_jax.studies import tuning as tu  # noqa: E402
from dsude_jax.tune import problem  # noqa: E402

n = int(sys.argv[1]) if len(sys.argv) > 1 else 10
jb = tune.resolve(tune.TuneConfig.preset("paper"))
cfg = jb.cfg
tuner, _ = problem.build_tuner(cfg, jb.sc, jb.pop)
starts = problem.starts_for(cfg, tuner, [dj.DSUDEGains.table1(), dj.DSUDEGains.table3()])
cmas = tu.CMASearch(tuner, popsize=cfg.tuning.popsize, sigma=cfg.tuning.sigma)
states = {"CMA-ES": cmas.step(cmas.init(starts))[0], "gradient": tuner.step(tuner.init(starts))[0]}  # compiled
steps = {"CMA-ES": cmas.step, "gradient": tuner.step}
for name, step in steps.items():
    s = states[name]
    prof = cProfile.Profile()
    t0 = time.perf_counter()
    prof.enable()
    for _ in range(n):
        s = step(s)[0]
    prof.disable()
    print(f"{name}: {n} steps in {time.perf_counter() - t0:.2f} s")
    pstats.Stats(prof).sort_stats("tottime").print_stats(8)
