"""The tune job's figures: loss.png, response.png, margins.png."""

from __future__ import annotations

import os

import numpy as np

from ..sim.metrics import OK
from ..sim.rollout import simulate
from ..sim.scenario import Scenario
from ..studies import stability as st
from .result import TuneResult


def plots(out: str, sc: Scenario, history: list[dict], named: dict, rep: TuneResult, controller: str) -> list[str]:
    """loss.png (the best loss by step), response.png (nominal errors and commands), margins.png
    (the linear loop's rightmost root against td with the simulated verdicts, and the dominant
    roots); returns the names written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    if history:
        _loss(plt, out, history)
        written.append("loss.png")
    _response(plt, out, sc, named, controller)
    written.append("response.png")
    if rep.linear:
        _margins(plt, out, sc, named, rep, controller)
        written.append("margins.png")
    return written


def _loss(plt, out: str, history: list[dict]) -> None:
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.semilogy([int(r["step"]) for r in history], [float(r["best_loss"]) for r in history])
    ax.set_xlabel("step")
    ax.set_ylabel("best loss")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(os.path.join(out, "loss.png"), dpi=100)
    plt.close(fig)


def _response(plt, out: str, sc: Scenario, named: dict, controller: str) -> None:
    fig, axes = plt.subplots(3, 2, figsize=(11, 7), sharex=True)
    for name, g in named.items():
        tr = simulate(sc.replace(dt_check="off"), g, controller)
        err, u = np.degrees(np.asarray(tr.error)), np.asarray(tr.u_a)
        for c in range(3):
            axes[c, 0].plot(np.asarray(tr.t), err[:, c], lw=0.8, label=name)
            axes[c, 1].plot(np.asarray(tr.t), u[:, c], lw=0.8, label=name)
    for c in range(3):  # a spike (Table 3's yaw command at the switch: ~1.6 kN m) would flatten the rest
        lines = np.concatenate([ln.get_ydata() for ln in axes[c, 1].get_lines()])
        lo, hi = np.percentile(lines, [0.5, 99.5])
        axes[c, 1].set_ylim(lo - 0.2 * (hi - lo), hi + 0.2 * (hi - lo))
    for c, ch in enumerate(("roll", "pitch", "yaw")):
        axes[c, 0].set_ylabel(f"{ch} error [deg]")
        axes[c, 1].set_ylabel(f"{ch} command [N m]")
        for ax in axes[c]:
            ax.grid(alpha=0.3)
    axes[0, 0].legend()
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle("nominal run: tracking error and command (command axes clipped to 99% of the samples)", fontsize=10)
    fig.tight_layout()
    fig.savefig(os.path.join(out, "response.png"), dpi=100)
    plt.close(fig)


def _margins(plt, out: str, sc: Scenario, named: dict, rep: TuneResult, controller: str) -> None:
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4))
    tds = np.arange(0.005, 0.2001, 0.005)
    for name, g in named.items():
        A0, A1, _ = st.hover_loop(sc, g, controller)
        alpha = [float(st.rightmost_root(A0, A1, float(td)).max()) for td in tds]
        (line,) = a1.plot(tds * 1e3, alpha, label=name)
        d = rep.delay[name]
        sim_bad = [td for td, v in zip(d["td"], d["verdict"]) if v != OK and td <= 0.2]
        a1.plot(np.array(sim_bad) * 1e3, np.zeros(len(sim_bad)), "x", color=line.get_color(), ms=4)
        r = rep.linear[name]["roots"].ravel()
        r = r[(np.abs(r) <= st.OMEGA_DOMINANT) & (r.imag >= 0)]
        a2.plot(r.real, r.imag, "o", color=line.get_color(), ms=4, label=name)
    a1.axhline(0, color="k", lw=0.6)
    a1.axvline(rep.td * 1e3, color="k", ls=":", lw=0.8)
    a1.axvline(rep.delay_factor * rep.td * 1e3, color="k", ls="--", lw=0.8)
    a1.set_xlabel(f"td [ms] (dotted: nominal, dashed: the target, {rep.delay_factor:g}x)")
    a1.set_ylabel("rightmost root [1/s]  (x: simulation not converged)")
    a1.set_ylim(-3, 5)
    a1.grid(alpha=0.3)
    a1.legend()
    w = np.linspace(0, st.OMEGA_DOMINANT, 50)
    a2.plot(-0.3 / np.sqrt(1 - 0.09) * w, w, "k--", lw=0.8, label="zeta = 0.3")
    a2.set_xlabel("Re s [1/s]")
    a2.set_ylabel("Im s [rad/s]")
    a2.set_title(f"dominant roots (|s| <= {st.OMEGA_DOMINANT:g}) at the nominal td", fontsize=9)
    a2.grid(alpha=0.3)
    a2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(os.path.join(out, "margins.png"), dpi=100)
    plt.close(fig)
