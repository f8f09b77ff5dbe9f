"""Builds and executes notebooks/reproduce_paper.ipynb (needs nbformat, nbclient, ipykernel).

python notebooks/make_reproduce_paper.py
"""

import argparse
import os

from _build import build_and_run

CELLS = [
    (
        "md",
        """# Reproducing Section 4 of the DSUDE paper

Xu, Qin, Tang, Shi, Lin, *Drones* 2023, 7(5), 305 simulate one quadrotor's attitude loop in
Simulink: Fig. 3 (references), Fig. 4 (DSUDE vs RDSUDE for several actuator lags), Fig. 5 and
Table 2 (the dynamic-surface filter constant Ts), Fig. 6 (Table 1 vs Table 3 gains) and Fig. 7
(UDE estimation errors). This notebook regenerates each with `dsude_jax` on the scenario of
`docs/model.md` section 4 (Ta = 0.05 s assumed; the paper does not say), then
checks the paper's claims one by one. The same runs are `python -m dsude_jax.cli.paper`;
`docs/paper_claims.md` discusses each verdict.""",
    ),
    (
        "code",
        """import os
import tempfile

from IPython.display import Image, display

from dsude_jax.cli import paper as paper_cli
from dsude_jax.studies import paper

out = tempfile.mkdtemp()
paper_cli.main(["--out", out])""",
    ),
    (
        "md",
        """Table 2 above: ours / the paper's / relative difference. Pitch and yaw fall with Ts as the
paper says; the values differ (roll +2..5%, pitch +15%, yaw -44..-63%). An independent adaptive
solver (scipy DOP853 by the method of steps, `tests/reference_solver.py`) agrees with these
numbers to about 1e-5, so the gap is in the model the paper ran (unstated Ta, integrator, delay
implementation), not in the numerics here.

## Fig. 3: the desired trajectories""",
    ),
    ("code", """display(Image(filename=os.path.join(out, "fig3_references.png")))"""),
    (
        "md",
        """## Fig. 4: DSUDE vs RDSUDE for Ta = 0.02, 0.05, 0.1 s

RDSUDE ignores the actuator (u = xi_d). At Ta = 0.02 s the two are indistinguishable; at
Ta = 0.1 s RDSUDE's error keeps oscillating, as the paper reports.""",
    ),
    ("code", """display(Image(filename=os.path.join(out, "fig4_ta_sweep.png")))"""),
    (
        "md",
        """## Fig. 5: the dynamic-surface filter constant Ts (Table 2's runs)

Here the overshoot after the yaw reference's switch at 8 s *grows* with Ts, where the paper
reports the opposite; see `docs/paper_claims.md`.""",
    ),
    ("code", """display(Image(filename=os.path.join(out, "ts_sweep.png")))"""),
    (
        "md",
        """## Fig. 6: Table 1 vs Table 3 gains

Table 3 (Tf1 < Tf2, which the CMUDE comparator forbids) is stable and about 3-4x more accurate
in steady state, with a more oscillatory transient. It needs a 0.8 ms step (its 1 ms filters);
`recommended_dt` picks it. The CMUDE curves of Figs. 6 and 7 are not reproduced: its
equations are not in the paper's text.""",
    ),
    ("code", """display(Image(filename=os.path.join(out, "fig6_tables.png")))"""),
    (
        "md",
        """## Fig. 7: UDE estimation errors, pitch channel

The simulator logs the true lumped disturbances f1 = Theta_dot - omega, f2 = omega_dot - xi,
fa = Ta xi_dot + xi - u_a / J next to the UDE estimates.""",
    ),
    ("code", """display(Image(filename=os.path.join(out, "fig7_ude_errors.png")))"""),
    (
        "md",
        """## The claims, one by one

Computed, not typed: `paper.claims()` measures each claim on this simulator.""",
    ),
    (
        "code",
        """for c in paper.claims():
    print(f"[{c['verdict']}] {c['claim']}\\n    here: {c['here']}\\n")""",
    ),
]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "reproduce_paper.ipynb"))
    args = ap.parse_args()
    build_and_run(CELLS, args.out, timeout=900)


if __name__ == "__main__":
    main()
