"""The trajectory verdict (the largest Lyapunov exponent along the run) against simulation,
on the region map of benchmarks/region_map.py (Ts2 x Tf1, the other gains Table 1, the paper
scenario).

Per cell: the four verdicts of ``stability.region_map`` and the exponent along the run
(``stability.trajectory_exponent``, at the cell's simulated dt). Counts:

- agreement: over the simulated cells, the share where "the exponent is below zero and the
  run stayed finite" equals "the simulated verdict is converged";
- the cells that are locally stable (the delay-aware root about hover below zero) but do
  not converge in simulation, and how many of them the exponent flags (zero or above, or
  the run failed);
- the cells where the exponent says stable and the run does not converge, and the reverse.

Writes benchmarks/results/trajectory_verdict.json.

    python benchmarks/trajectory_verdict.py            # 128 x 128
    python benchmarks/trajectory_verdict.py --n 32
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=128)
    ap.add_argument("--no-save", action="store_true")
    args = ap.parse_args(argv)

    import dsude_jax as dj

    dj.runtime.configure(**dj.runtime.CLI)
    import numpy as np
    from provenance import save

    from dsude_jax import stability as st

    t = time.perf_counter()
    m = st.region_map("Ts2", (1e-4, 1.0), "Tf1", (1e-3, 1.0), n=args.n, simulation=st.MapSimulation(trajectory=True))
    wall = time.perf_counter() - t
    simulated = m.sim != dj.Status.UNRESOLVED
    lam = m.lyapunov
    decays = np.isfinite(lam) & (lam < 0)
    converged = m.sim == dj.OK
    local = m.alpha_td < 0
    hidden = simulated & local & ~converged  # locally stable, not converging
    out = dict(
        n=args.n,
        cells=int(m.sim.size),
        simulated=int(simulated.sum()),
        agreement=float((decays == converged)[simulated].mean()),
        agree_cells=int(((decays == converged) & simulated).sum()),
        locally_stable_not_converging=int(hidden.sum()),
        of_those_flagged=int((hidden & ~decays).sum()),
        exponent_stable_sim_not=int((simulated & decays & ~converged).sum()),
        exponent_unstable_sim_converged=int((simulated & ~decays & converged).sum()),
        local_agreement=float((local == converged)[simulated].mean()),
        seconds={k: round(v, 1) for k, v in m.seconds.items()},
        wall_s=round(wall, 1),
    )
    for k, v in out.items():
        print(f"{k}: {v}")
    if not args.no_save:
        save("trajectory_verdict", out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
