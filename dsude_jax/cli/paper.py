"""The paper's scenario end to end: Table 2 next to the paper's numbers, and a Fig. 5-style plot.

    python -m dsude_jax.cli.paper [--out DIR] [--claims] [--airframe FILE]

Runs DSUDE with Table 1 gains and Ts2 = Ts3 = Ts for Ts in Table 2, as one
batch, at the dt recommended for the stiffest of them; prints the 14-16 s RMS
per channel (degrees) beside the paper's Table 2 with the relative difference,
then Table 1 vs Table 3; writes the tracking errors to DIR/ts_sweep.png (Fig. 5)
and Figs. 3, 4, 6, 7 to DIR/fig*.png (the CMUDE curves of Figs. 6 and 7 cannot
be reproduced: that controller's equations are not available). ``--claims``
prints only Section 4's claims as the table in docs/paper_claims.md.

``--airframe FILE`` runs the same study on another airframe (its nominal model,
manoeuvre and RMS window): the Ts sweep, Table 1 vs Table 3 and the figures,
without the paper's numbers to compare with (they are the paper's airframe's).
The default is the paper's file, examples/airframes/paper.toml.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

from .. import DSUDEGains, evaluate, paper_scenario, recommended_dt, runtime, simulate
from ..studies.paper import (
    NOT_REPRODUCIBLE,
    TABLE2_PAPER,
    TABLE2_TS,
    claims,
    claims_table,
    table2,
    table2_sensitivity,
)
from .common import add_airframe_argument, airframe_from


def _error_figure(curves, title, path, ylabel="{} error [deg]"):
    """Three stacked panels (roll, pitch, yaw), one line per (label, t, values (n, 3)) curve."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for label, t, y in curves:
        for c, ax in enumerate(axes):
            ax.plot(t, y[:, c], lw=0.8, label=label)
    for ax, name in zip(axes, ("roll", "pitch", "yaw")):
        ax.set_ylabel(ylabel.format(name))
        ax.grid(alpha=0.3)
    if len(curves) > 1:
        axes[0].legend(ncol=3, fontsize=7)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _fig7(runs: dict, path: str) -> None:
    """Fig. 7: the UDE estimation errors, pitch channel, from the true lumped disturbances."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for name, tr in runs.items():
        for ax, f, fh, label in zip(
            axes,
            (tr.f1, tr.f2, tr.fa),
            (tr.f1_hat, tr.f2_hat, tr.fa_hat),
            ("f1 - f1_hat [rad/s]", "f2 - f2_hat [rad/s^2]", "fa - fa_hat [rad/s^2]"),
        ):
            ax.plot(np.asarray(tr.t), np.asarray(f[:, 1] - fh[:, 1]), lw=0.8, label=name)
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
    axes[0].legend()
    axes[-1].set_xlabel("t [s]")
    fig.suptitle("UDE estimation errors, pitch channel (cf. Fig. 7)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _figures(folder: str, sc, out) -> None:
    """Figs. 3-7 (Fig. 5 from Table 2's runs ``out``) into ``folder``."""
    g1, g3 = DSUDEGains.table1(), DSUDEGains.table3()
    import matplotlib

    matplotlib.use("Agg")

    t = np.asarray(out.t[0])
    err = np.degrees(np.asarray(out.error))
    curves = [(f"Ts = {ts:g}", t, err[i]) for i, ts in enumerate(TABLE2_TS)]
    _error_figure(
        curves,
        "DSUDE tracking errors for Table 2's Ts (cf. the paper's Fig. 5)",
        os.path.join(folder, "ts_sweep.png"),
    )

    # Fig. 3: the desired trajectories.
    tr1 = simulate(sc, g1)
    _error_figure(
        [("desired", np.asarray(tr1.t), np.degrees(np.asarray(tr1.Theta_d)))],
        "Desired trajectories (cf. Fig. 3)",
        os.path.join(folder, "fig3_references.png"),
        ylabel="{} [deg]",
    )

    # Fig. 4: DSUDE vs RDSUDE for several Ta (one batch per controller).
    tas = np.array([[0.02], [0.05], [0.1]])
    curves = []
    for ctrl in ("dsude", "rdsude"):
        tr = simulate(sc.replace(Ta=tas), g1, ctrl)
        for k, ta in enumerate(tas[:, 0]):
            curves.append((f"{ctrl.upper()} Ta = {ta:g}", np.asarray(tr.t[k]), np.degrees(np.asarray(tr.error[k]))))
    _error_figure(curves, "Tracking errors with different Ta (cf. Fig. 4)", os.path.join(folder, "fig4_ta_sweep.png"))

    # Fig. 6: Table 1 vs Table 3 gains, each at its recommended dt.
    tr3 = simulate(sc.replace(dt=recommended_dt(sc, g3)), g3)
    _error_figure(
        [
            ("Table 1", np.asarray(tr1.t), np.degrees(np.asarray(tr1.error))),
            ("Table 3", np.asarray(tr3.t), np.degrees(np.asarray(tr3.error))),
        ],
        "DSUDE with Table 1 and Table 3 gains (cf. Fig. 6)",
        os.path.join(folder, "fig6_tables.png"),
    )

    _fig7({"Table 1": tr1, "Table 3": tr3}, os.path.join(folder, "fig7_ude_errors.png"))


def _print_table2():
    """Table 2 beside the paper's, and its sensitivity to what the paper leaves unstated; returns its runs."""
    rms, out, dt = table2()
    print(
        f"Table 2: RMS of the attitude tracking error over 14-16 s [deg], DSUDE, Table 1 gains, "
        f"Ta = 0.05 s (assumed), td = 0.04 s, dt = {dt:g} s"
    )
    print(f"{'Ts':>7s} | {'roll':>18s} {'pitch':>18s} {'yaw':>18s}   (ours / paper / rel. diff)")
    for i, ts in enumerate(TABLE2_TS):
        cells = [
            f"{rms[i, c]:.4f}/{TABLE2_PAPER[i, c]:.4f}/{rms[i, c] / TABLE2_PAPER[i, c] - 1:+5.0%}" for c in range(3)
        ]
        print(f"{ts:7.3f} | " + " ".join(f"{c:>18s}" for c in cells))
    print("\nTable 2's sensitivity to what the paper leaves unstated: mean |relative difference| to its 12 values")
    print(f"{'setting':>36s} | {'roll':>6s} {'pitch':>6s} {'yaw':>6s} | all 12")
    for r in table2_sensitivity(runs=(rms, out, dt)):
        print(f"{r['setting']:>36s} | " + " ".join(f"{x:6.1%}" for x in r["mean_abs"]) + f" | {r['mean_abs_all']:6.1%}")

    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="out/paper", help="folder for the figures (default: out/paper)")
    ap.add_argument("--claims", action="store_true", help="print only the claims as docs/paper_claims.md's table")
    add_airframe_argument(ap)
    args = ap.parse_args(argv)
    from ..validation import DSUDEInputError

    try:
        af = airframe_from({}, args.airframe)
    except DSUDEInputError as e:
        print(f"paper: {e}", file=sys.stderr)
        return 2
    if args.claims and not af.is_paper():
        print("paper: --claims checks the paper's own airframe; leave out --airframe", file=sys.stderr)
        return 2
    runtime.configure(cpu_flags=True, compilation_cache=True)
    if not af.is_paper():
        return _other_airframe(af, args.out)
    if args.claims:
        print(claims_table(claims()))
        return 0
    os.makedirs(args.out, exist_ok=True)

    t0 = time.perf_counter()
    out = _print_table2()
    sc = paper_scenario()
    g1, g3 = DSUDEGains.table1(), DSUDEGains.table3()
    m1 = evaluate(sc, g1)
    m3 = evaluate(sc.replace(dt=recommended_dt(sc, g3)), g3)
    print("\nTable 1 vs Table 3 gains: RMS 14-16 s [deg] and peak |error| after 5 s [deg]")
    for name, m in (("Table 1", m1), ("Table 3", m3)):
        r, p = np.degrees(np.asarray(m.rms)), np.degrees(np.asarray(m.peak))
        print(f"  {name}: RMS {r.round(4)}  peak {p.round(3)}  ({m.summary()})")
    print("\nSection 4's claims, checked here (docs/paper_claims.md):")
    for c in claims():
        print(f"  [{c['verdict']}] {c['claim']}\n      here: {c['here']}")
    print("Not checked, and why:")
    for c in NOT_REPRODUCIBLE:
        print(f"  - {c['claim']}\n      {c['here']}")
    print(f"\n(simulated in {time.perf_counter() - t0:.1f} s including compilation)")

    _figures(args.out, sc, out)
    print(
        f"wrote {args.out}/ts_sweep.png, fig3_references.png, fig4_ta_sweep.png, fig6_tables.png, fig7_ude_errors.png"
    )
    return 0


def _other_airframe(af, out_dir: str) -> int:
    """The paper's study on another airframe: Table 2's Ts sweep and Table 1 vs Table 3, no
    paper numbers beside them."""
    os.makedirs(out_dir, exist_ok=True)
    sc = af.scenario
    t0 = time.perf_counter()
    rms, out, dt = table2(sc)
    lo, hi = sc.rms_window
    print(af.describe())
    print(f"Table 2's Ts sweep on this airframe: RMS {lo:g}-{hi:g} s [deg], DSUDE, Table 1 gains, dt = {dt:g} s")
    print(f"{'Ts':>7s} | {'roll':>9s} {'pitch':>9s} {'yaw':>9s}")
    for i, ts in enumerate(TABLE2_TS):
        print(f"{ts:7.3f} | " + " ".join(f"{rms[i, c]:9.4f}" for c in range(3)))
    g1, g3 = DSUDEGains.table1(), DSUDEGains.table3()
    print(f"\nTable 1 vs Table 3 gains: RMS {lo:g}-{hi:g} s [deg] and peak |error| after {sc.peak_after:g} s [deg]")
    for name, g in (("Table 1", g1), ("Table 3", g3)):
        m = evaluate(sc.replace(dt=recommended_dt(sc, g)), g)
        r, p = np.degrees(np.asarray(m.rms)), np.degrees(np.asarray(m.peak))
        print(f"  {name}: RMS {r.round(4)}  peak {p.round(3)}  ({m.summary()})")
    print(f"\n(simulated in {time.perf_counter() - t0:.1f} s including compilation)")
    _figures(out_dir, sc, out)
    print(f"wrote {out_dir}/ts_sweep.png, fig3_references.png, fig4_ta_sweep.png, fig6_tables.png, fig7_ude_errors.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
