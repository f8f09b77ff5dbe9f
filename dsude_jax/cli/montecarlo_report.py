"""What ``tuning/montecarlo.py`` writes besides the results: the comparison table, the
step-size check's lines, summary.json and the plots (cdf.png, failure_vs_param.png,
worst_cases.png), from ``studies.montecarlo``'s results and summary."""

from __future__ import annotations

import json
import os

import numpy as np

from ..sim.metrics import OK
from ..studies.montecarlo import CHANNELS, failed, param_columns


def format_step_check(check: dict) -> str:
    """One line per config: the dt vs dt / 2 differences (see ``step_check``)."""
    lines = ["step-size check: relative difference of the metrics at dt and dt / 2 (the accuracy bar is 0.5%)"]
    for name, e in check.items():
        if e["rms"] is None:
            lines.append(f"{name:12s} dt {e['dt']:g} s: no sample stayed OK at both steps")
            continue
        lines.append(
            f"{name:12s} dt {e['dt']:g} s, {e['n_compared']} samples: RMS max {e['rms']['max']:.2e}, "
            f"peak max {e['peak']['max']:.2e} (p99 {e['peak']['p99']:.2e}, "
            f"{e['peak']['share_over_0.5%']:.1%} of samples over 0.5%); status changed in {e['status_changed']}"
        )
    return "\n".join(lines)


def format_table(summary: dict) -> str:
    """A plain-text comparison: failure rate and RMS / peak quantiles per configuration."""
    w, pa = summary.get("rms_window", (14.0, 16.0)), summary.get("peak_after", 5.0)
    lim = summary.get("peak_limit_deg")
    lines = [
        f"{summary['n']} runs{'' if summary['complete'] else ' (incomplete)'}; failure = diverged or left the "
        f"domain{f', or peak > {lim:g} deg' if lim else ''} (rates with Wilson 95% intervals)",
        f"{'config':<14}{'failures [95% CI]':>22}  {f'RMS {w[0]:g}-{w[1]:g} s p50/p95 [deg] roll pitch yaw':<48}"
        f"peak after {pa:g} s p95 [deg]",
    ]
    for name, s in summary["configs"].items():
        fr = f"{s['failure_rate'] * 100:.2f}% [{s['wilson95'][0] * 100:.2f}, {s['wilson95'][1] * 100:.2f}]"
        r, p = s["metrics"]["rms_deg"], s["metrics"]["peak_deg"]
        rms = " ".join(f"{a:.3f}/{b:.3f}" for a, b in zip(r["p50"], r["p95"])) if r else "-"
        pk = " ".join(f"{b:.3f}" for b in p["p95"]) if p else "-"
        lines.append(f"{name:<14}{fr:>22}  {rms:<48}{pk:<26}")
    return "\n".join(lines)


def plots(results: dict, summary: dict, out: str, max_params: int = 9) -> list[str]:
    """cdf.png (RMS and peak CDFs per channel), failure_vs_param.png (failure rate, Wilson bars,
    and median RMS per bin for the most influential parameters), worst_cases.png."""
    import matplotlib

    matplotlib.use("Agg")
    files = [_cdf_figure(results, summary, os.path.join(out, "cdf.png"))]
    cols = param_columns(results)
    chosen = _influential(summary, cols, max_params)
    if chosen:
        files.append(_failure_figure(summary, chosen, os.path.join(out, "failure_vs_param.png")))
    if len(chosen) >= 2:
        files.append(_worst_figure(results, summary, cols, chosen[:2], os.path.join(out, "worst_cases.png")))
    return files


def _save(fig, path: str) -> str:
    import matplotlib.pyplot as plt

    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _cdf_figure(results: dict, summary: dict, path: str) -> str:
    """The RMS and peak CDFs, one panel per channel, one curve per configuration (OK runs)."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(12, 6.5), constrained_layout=True)
    for row, (field, label) in enumerate((("rms", "RMS 14-16 s [deg]"), ("peak", "peak |error| after 5 s [deg]"))):
        for c, ch in enumerate(CHANNELS):
            ax = axes[row, c]
            for name in summary["configs"]:
                ok = results[f"{name}/status"] == OK
                x = np.sort(np.degrees(results[f"{name}/{field}"][ok, c]))
                if x.size:
                    ax.step(x, np.arange(1, x.size + 1) / ok.size, where="post", label=name)
            ax.set_xscale("log")
            ax.set_xlabel(f"{ch} {label}")
            ax.set_ylabel("fraction of runs")
            ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(f"{summary['n']} sampled airframes (curves end below 1 by the failure rate)")
    return _save(fig, path)


def _influential(summary: dict, cols: dict, max_params: int) -> list[str]:
    """The parameters whose bins' failure rates spread most (then the largest rank correlation
    with the RMS), over every configuration."""
    names = list(summary["configs"])
    sens = lambda m, c: summary["configs"][m]["sensitivity"].get(c, {})  # noqa: E731
    influence = {c: max(sens(m, c).get("spread", 0.0) for m in names) for c in cols}
    corr = {c: max(abs(sens(m, c).get("rank_corr_rms") or 0.0) for m in names) for c in cols}
    return sorted(cols, key=lambda c: (-influence[c], -corr[c]))[:max_params]


def _failure_figure(summary: dict, chosen: list[str], path: str) -> str:
    """Per chosen parameter: the failure rate per bin with its Wilson interval, and the median RMS."""
    import matplotlib.pyplot as plt

    ncol = 3
    nrow = -(-len(chosen) // ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(12, 3.0 * nrow), constrained_layout=True, squeeze=False)
    for ax, c in zip(axes.flat, chosen):
        ax2 = ax.twinx()
        for j, name in enumerate(summary["configs"]):
            bins = summary["configs"][name]["sensitivity"][c]["bins"]
            mid = np.array([0.5 * (b["low"] + b["high"]) for b in bins])
            rate = np.array([b["rate"] for b in bins]) * 100
            lo = rate - np.array([b["wilson95"][0] for b in bins]) * 100
            hi = np.array([b["wilson95"][1] for b in bins]) * 100 - rate
            yerr = [np.maximum(lo, 0), np.maximum(hi, 0)]
            ax.errorbar(mid, rate, yerr=yerr, marker="o", ms=3, capsize=2, color=f"C{j}", label=name)
            med = [b["median_rms_deg"] if b["median_rms_deg"] is not None else np.nan for b in bins]
            ax2.plot(mid, med, ls=":", color=f"C{j}")
        ax.set_xlabel(c)
        ax.set_ylabel("failure rate [%] (o)")
        ax2.set_ylabel("median summed RMS [deg] (:)")
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(chosen) :]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=8)
    return _save(fig, path)


def _worst_figure(results: dict, summary: dict, cols: dict, pair: list[str], path: str) -> str:
    """The airframes in the plane of the two most influential parameters, per configuration:
    OK, failed, and the worst ten circled."""
    import matplotlib.pyplot as plt

    a, b = pair
    names = list(summary["configs"])
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 3.8), constrained_layout=True, squeeze=False)
    idx = {int(i): p for p, i in enumerate(results["index"])}
    for ax, name in zip(axes[0], names):
        bad = failed(results, name, summary.get("peak_limit_deg"))
        ax.scatter(cols[a][~bad], cols[b][~bad], s=2, c="0.75", label="ok", rasterized=True)
        ax.scatter(cols[a][bad], cols[b][bad], s=8, c="C3", marker="x", label="failed")
        w = [idx[r["index"]] for r in summary["configs"][name]["worst"]]
        ax.scatter(cols[a][w], cols[b][w], s=40, facecolors="none", edgecolors="k", label="worst 10")
        ax.set_xlabel(a)
        ax.set_ylabel(b)
        ax.set_title(name)
    axes[0, 0].legend(fontsize=8, loc="best")
    return _save(fig, path)


def write_summary(summary: dict, out: str) -> str:
    path = os.path.join(out, "summary.json")
    with open(path, "w") as f:
        json.dump(summary, f, indent=1, allow_nan=False)
    return path
