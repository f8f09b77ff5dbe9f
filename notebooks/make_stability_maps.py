"""Builds and executes notebooks/stability_maps.ipynb (needs nbformat, nbclient, ipykernel).

python notebooks/make_stability_maps.py [--small]
"""

import argparse
import os

from _build import build_and_run

CELLS = [
    (
        "md",
        """# Which DSUDE gains are stable? Four answers, one plane

The paper proves that its conditions (55) bound the tracking error. This notebook asks the
same question four ways over a plane of two gains, the others at Table 1, on the paper's
scenario (Ta = 0.05 s, td = 0.04 s): (55) itself, the delay-free linearization, the
linearization with the dead time, and the full nonlinear simulation. The two linear verdicts are
local: they say whether small deviations from hover decay, not whether the loop survives the
paper's 30 deg manoeuvre, which only the simulation answers. See `dsude_jax/studies/stability.py` and
`docs/stability.md` for how each is computed.""",
    ),
    (
        "code",
        """import numpy as np

import dsude_jax as dj
from dsude_jax import stability as st
from dsude_jax.cli import stability_plots

dj.runtime.configure(cpu_flags=True, compilation_cache=True)  # XLA CPU options, compilation cache

g1, g3 = dj.DSUDEGains.table1(), dj.DSUDEGains.table3()
for name, g in (("Table 1", g1), ("Table 3", g3)):
    c = st.conditions_55(g)
    a0, atd = st.spectral_abscissa(g, 0.05)[0], st.spectral_abscissa(g, 0.05, 0.04)[0]
    print(f"{name}: (55) holds {bool(c.holds.all())}, margins c4 = {c.c4[0]:.3f} s, c5 = {c.c5[0]:.1f} 1/s, "
          f"alpha0 = {a0:.3f}, alpha_td = {atd:.3f} 1/s")""",
    ),
    (
        "md",
        """## How much dead time does Table 1 tolerate?

(55) does not contain td at all. The delay-aware rightmost root crosses zero near td = 0.1 s.""",
    ),
    (
        "code",
        """import matplotlib.pyplot as plt

tds = np.linspace(0.0, 0.2, 41)
alpha = [st.spectral_abscissa(g1, 0.05, td)[0] for td in tds]
fig, ax = plt.subplots(figsize=(6, 3))
ax.plot(tds, alpha)
ax.axhline(0, color="k", lw=0.8)
ax.set_xlabel("td [s]")
ax.set_ylabel("rightmost root [1/s]")
ax.grid(alpha=0.3)
i = int(np.argmax(np.array(alpha) > 0))
print("critical td between", tds[i - 1], "and", tds[i], "s")""",
    ),
    (
        "md",
        """## A map over Ts2 and Tf1

Cells too stiff for the scenario's 5 ms step are simulated at 2.5 ms, 1.25 ms, ... (the first
halving that resolves their fastest mode; one batch, and one compilation, per step:
`m.sim_groups`). Grey cells in the delay-aware panel are those whose rightmost root did not
converge from M to 2M collocation nodes.""",
    ),
    (
        "code",
        """m = st.region_map("Ts2", (1e-4, 1.0), "Tf1", (1e-3, 1.0), n=N,
                   simulation=st.MapSimulation(max_halvings=MAX_HALVINGS))
for k, v in m.summary().items():
    print(f"{k}: {v}")
for grp in m.sim_groups:
    print(f"dt = {grp['dt'] * 1e3:g} ms: {grp['cells']} cells, {grp['seconds']:.1f} s")
fig = stability_plots.regions(m)""",
    ),
    (
        "md",
        """Reading the map: (55) holds almost everywhere in this plane, yet below Tf1 of about 0.06 s
the 40 ms dead time destabilizes the loop, and for small Tf1 even the delay-free loop is unstable
(the coupling term the paper's block (33) omits). The simulation, answered in every cell, follows the
delay-aware verdict except in a band along its boundary, where the loop is stable about hover and yet
fails along the paper's reference: the linear verdicts are local.""",
    ),
]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--small", action="store_true", help="a 12 x 12 map, dt halved at most once (for the test suite)")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "stability_maps.ipynb"))
    args = ap.parse_args()
    n, halvings = (12, 1) if args.small else (64, 8)
    first = (
        "code",
        f"N = {n}  # grid resolution of the map below\n"
        f"MAX_HALVINGS = {halvings}  # cells stiffer than 5 ms / 2**MAX_HALVINGS stay unresolved\n"
        "print(N, 'x', N)",
    )
    build_and_run([CELLS[0], first, *CELLS[1:]], args.out, timeout=600)


if __name__ == "__main__":
    main()
