"""Monte Carlo robustness runs: many sampled airframes, one or several controllers, statistics.

``run`` draws N airframes from a ``uncertainty.Population`` and evaluates every
controller configuration (gains + controller kind) on the same samples, in
chunks of fixed size that are sharded over all devices (``rollout.evaluate``).
Each finished chunk is written to ``out/chunks/`` at once (atomically), so an
interrupted run loses at most the chunk in progress and ``resume=True``
continues where it stopped. Sample i depends only on (seed, i): chunk size and
device count do not change any result.

``summarize`` turns the per-run metrics into the statistics a reviewer asks for:
mean, std and quantiles over the runs that stayed bounded, the failure rate with
a Wilson 95% interval, the worst cases with the parameters that caused them, and
the failure rate (and median RMS) binned along every sampled parameter.

Several hosts: start one process per host under ``jax.distributed`` with the
same arguments; every process draws the same chunk (cheap), ``evaluate`` shards
it over the global device mesh, results are gathered to every process and only
process 0 writes files. The job's text, summary file and plots: ``cli.montecarlo_report``.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable
from typing import NamedTuple

import jax
import numpy as np

from ..model.actuator import ring_slots
from ..model.controllers import CONTROLLERS, DSUDEGains
from ..sim.metrics import OK, RUN_STATUSES, Status
from ..sim.rollout import evaluate, to_host
from ..sim.scenario import Scenario, nice_dt, prepare, recommended_dt
from ..validation import DSUDEInputError, on_grid
from .uncertainty import Population, Sampler, apply, sample_batch

METRIC_FIELDS = ("rms", "peak", "iae", "effort", "u_max")
CHANNELS = ("roll", "pitch", "yaw")


class Config(NamedTuple):
    """One controller to assess: its name in the outputs, gains, kind, and the dt it runs at."""

    name: str
    gains: DSUDEGains
    controller: str = "dsude"
    dt: float | None = None  # None: the scenario's dt, or finer if recommended_dt asks for it


def resolve_dt(sc: Scenario, cfg: Config, pop: Population) -> float:
    """The dt a configuration runs at: as given, else the scenario's unless its gains need finer.

    Every sampled dead time must lie on the grid, so the choice is refused (with
    the sampler named) when the population's td grid is not a multiple of it.
    """
    steps = [(type(c).__name__, g) for c in pop.components if isinstance(c, Sampler) and (g := c.time_grid())]
    if sc.noise_period is not None:
        steps.append(("noise_period", float(sc.noise_period)))
    fits = lambda dt: all(on_grid(st, dt) for _, st in steps)  # noqa: E731
    if cfg.dt is not None:
        dt = float(cfg.dt)
    elif not CONTROLLERS[cfg.controller].has_rates:  # no linear analysis: the scenario's dt
        dt = float(sc.dt)
    else:
        rec = recommended_dt(sc.replace(dt_check="off"), cfg.gains, cfg.controller)
        dt = min(float(sc.dt), rec)
        # The largest "nice" dt at or below that which also puts every sampled td on the grid.
        if not fits(dt):
            dt = nice_dt(dt, [st for _, st in steps]) or dt
    for sampler, step in steps:
        if not fits(dt):
            raise DSUDEInputError(
                f"{'Scenario' if sampler == 'noise_period' else 'population.' + sampler}."
                f"{'noise_period' if sampler == 'noise_period' else 'step'} = {step:g} s must be a multiple of "
                f"config {cfg.name!r}'s dt = {dt:g} s"
            )
    return dt


def max_delay_steps(pop: Population, sc: Scenario, dt: float) -> int:
    """One ring-buffer length for every chunk (no recompiles): the population's largest td."""
    return ring_slots(math.ceil(max(pop.max_td, float(np.max(np.asarray(sc.td)))) / dt - 1e-9))


def _fingerprint(sc: Scenario, configs, pop: Population, n: int, seed: int, chunk: int) -> dict:
    """What a resumed run must share with the interrupted one."""
    return dict(
        n=n,
        seed=seed,
        chunk=chunk,
        population=pop.describe(),
        configs=[
            dict(
                name=c.name,
                controller=c.controller,
                dt=c.dt,
                gains={k: v.tolist() for k, v in c.gains.per_channel()._asdict().items()},
            )
            for c in configs
        ],
        scenario=repr(sc),
    )


def _stop_everywhere(should_stop) -> bool:
    """``should_stop()``, agreed by every process: a Ctrl-C that reached one process a
    moment before the others stops them all before the same chunk (else the others would
    wait in that chunk's gather for a process that left)."""
    stop = bool(should_stop and should_stop())
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        stop = bool(np.any(multihost_utils.process_allgather(np.array([stop]))))
    return stop


def _write_npz(path: str, arrays: dict) -> None:
    tmp = path + ".tmp.npz"
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def run(
    sc: Scenario,
    configs: list[Config],
    pop: Population,
    n: int,
    seed: int = 0,
    out: str | None = None,
    chunk: int = 4096,
    resume: bool = False,
    devices=None,
    progress: Callable[[int, dict], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> dict:
    """Evaluate every config on samples 0..n-1 of ``pop``; returns the merged results.

    Results: ``index`` (n,), ``param/<field>`` (n, 3) sampled values, and per
    config ``<name>/<metric>`` (n, 3) / ``<name>/status``, ``<name>/t_fail`` (n,);
    plus ``complete`` (bool). With ``out``, chunks go to ``out/chunks/`` and the
    merged arrays to ``out/results.npz``. ``progress(done, last_chunk_results)``
    is called after each chunk; ``should_stop()`` is polled between chunks.
    ``chunk`` is the most samples per chunk; the run uses ceil(n / chunk) chunks
    of equal size (the last one padded up to it).
    """
    _check_run(sc, configs, pop, n, chunk)
    # As many chunks as ``chunk`` asks for, all of one size (one compile), that
    # size as small as covers n: 100,000 in chunks of 8192 would otherwise run
    # 13 x 8192 = 106,496 samples, the last chunk mostly padding.
    chunk = -(-n // -(-n // chunk))
    configs = [c._replace(dt=resolve_dt(sc, c, pop)) for c in configs]
    # The runner keeps neither overshoot nor rate (METRIC_FIELDS): the step need not accumulate them.
    scen = {
        c.name: sc.replace(dt=c.dt, max_delay_steps=max_delay_steps(pop, sc, c.dt), transient=False) for c in configs
    }
    n_chunks = -(-n // chunk)
    writer = out is not None and jax.process_index() == 0
    chunk_dir = os.path.join(out, "chunks") if out else None
    done_chunks = {}
    if out is not None:
        done_chunks = _open_run_folder(out, _fingerprint(sc, configs, pop, n, seed, chunk), resume, n_chunks, writer)

    done = sum(len(v["index"]) for v in done_chunks.values())
    if progress and done:
        progress(done, {})
    for k in range(n_chunks):
        if k in done_chunks:
            continue
        if _stop_everywhere(should_stop):
            break
        res = _run_chunk(sc, configs, scen, pop, seed, k * chunk, min(n, (k + 1) * chunk), chunk, devices)
        if writer:
            _write_npz(os.path.join(chunk_dir, f"{k:06d}.npz"), res)
        done_chunks[k] = res
        done += len(res["index"])
        if progress:
            progress(done, res)
    merged = _merge([done_chunks[k] for k in sorted(done_chunks)])
    merged["complete"] = np.array(len(done_chunks) == n_chunks)
    if writer:
        _write_npz(os.path.join(out, "results.npz"), merged)
    return merged


def _check_run(sc: Scenario, configs: list[Config], pop: Population, n: int, chunk: int) -> None:
    if not isinstance(n, int) or n < 1:
        raise DSUDEInputError(f"n: must be an integer >= 1, got {n!r}")
    if not isinstance(chunk, int) or chunk < 1:
        raise DSUDEInputError(f"chunk: must be an integer >= 1, got {chunk!r}")
    if not configs:
        raise DSUDEInputError("configs: give at least one controller configuration")
    names = [c.name for c in configs]
    if len(set(names)) != len(names) or any("/" in x or not x for x in names):
        raise DSUDEInputError(f"configs: names must be unique, non-empty and without '/', got {names}")
    if prepare(sc.replace(dt_check="off"), configs[0].gains, configs[0].controller).batch is not None:
        raise DSUDEInputError("scenario: a Monte Carlo run's nominal scenario must be one airframe (no batch axis)")
    pop.check(sc)


def _open_run_folder(out: str, fp: dict, resume: bool, n_chunks: int, writer: bool) -> dict[int, dict]:
    """Check ``out`` against the run (a resumed one must share its fingerprint), write the
    manifest, and return the chunks already done (index -> results)."""
    manifest, chunk_dir = os.path.join(out, "manifest.json"), os.path.join(out, "chunks")
    done_chunks: dict[int, dict] = {}
    if resume and os.path.exists(manifest):
        with open(manifest) as f:
            old = json.load(f)
        diff = [k for k in fp if json.dumps(old.get(k), sort_keys=True) != json.dumps(fp[k], sort_keys=True)]
        if diff:
            raise DSUDEInputError(f"resume: {manifest} was written with different {', '.join(diff)}")
        for k in range(n_chunks):
            path = os.path.join(chunk_dir, f"{k:06d}.npz")
            if os.path.exists(path):
                with np.load(path) as z:
                    done_chunks[k] = dict(z)
    elif resume:
        raise DSUDEInputError(f"resume: no run to resume in {out} (no manifest.json)")
    elif os.path.exists(manifest):
        raise DSUDEInputError(f"out: {out} already holds a run; pass resume=True (--resume) or another folder")
    if jax.process_count() > 1:
        # every process has looked at the folder before process 0 writes to it
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices("dsude_jax.studies.montecarlo.run: out checked")
    if writer:
        os.makedirs(chunk_dir, exist_ok=True)
        with open(manifest, "w") as f:
            json.dump(fp, f, indent=1)
    return done_chunks


def _run_chunk(sc, configs, scen, pop, seed: int, lo: int, hi: int, chunk: int, devices) -> dict:
    """Samples lo..hi-1 under every config. Every chunk has the same size (the last one
    padded with samples past n and cut afterwards): one compile per configuration."""
    index = np.arange(lo, lo + chunk)
    draws, noise_key = sample_batch(pop, sc, seed, index)
    res = {"index": index[: hi - lo]}
    res.update({f"param/{f}": v[: hi - lo] for f, v in draws.items()})
    for c in configs:
        m = evaluate(apply(scen[c.name], draws, noise_key), c.gains, c.controller, devices=devices)
        for field in (*METRIC_FIELDS, "status", "t_fail"):
            res[f"{c.name}/{field}"] = to_host(getattr(m, field))[: hi - lo]
    return res


def step_check(sc: Scenario, configs: list[Config], pop: Population, n: int, seed: int = 0, devices=None) -> dict:
    """Estimate the step-size error of a run: samples 0..n-1 at each config's dt and at dt / 2.

    ``resolve_dt`` sizes dt from the linear closed-loop modes. The torque and
    slew limits put kinks inside steps, where Runge-Kutta loses its order, so
    under a population with limits that dt can miss the 0.5% accuracy bar on
    peaks (benchmarks/mc_accuracy.py: RK4 at 5 ms, up to 1.2% for 5.7% of the
    default population). The relative difference between dt and dt / 2
    estimates the error at dt. Returns per config: dt and ``compare_metrics``
    of the dt run against the dt / 2 one.
    """
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise DSUDEInputError(f"step_check: n must be an integer >= 1, got {n!r}")
    draws, noise_key = sample_batch(pop, sc, seed, np.arange(n))
    out = {}
    for c in configs:
        dt = resolve_dt(sc, c, pop)
        m = [
            evaluate(
                apply(sc.replace(dt=h, max_delay_steps=max_delay_steps(pop, sc, h)), draws, noise_key),
                c.gains,
                c.controller,
                devices=devices,
            )
            for h in (dt, dt / 2)
        ]
        out[c.name] = {"dt": dt, **compare_metrics(m[0], m[1])}
    return out


# Samplers whose clips put kinks inside steps (see step_check).
KINKED = ("TorqueLimit", "RateLimit")


def accuracy_note(pop: Population, step_check: int) -> str | None:
    """A line for the summary of a run with torque or slew limits and no step check, else None.

    resolve_dt does not see the kinks, so the run's own step-size error is
    unknown unless it was measured; the note says how.
    """
    kinked = [type(c).__name__ for c in pop.components if type(c).__name__ in KINKED]
    if not kinked or step_check:
        return None
    return (
        f"note: {' and '.join(kinked)} put kinks inside steps, where Runge-Kutta loses its order, so peaks "
        "can carry a step-size error above the 0.5% bar (docs/montecarlo.md: Accuracy under the population); "
        "--step-check K measures it for this run"
    )


def compare_metrics(m, ref, bar: float = 5e-3) -> dict:
    """Relative difference of two runs of the same samples (``Metrics``), ``m`` against ``ref``.

    Over the samples OK in both: for "rms" and "peak" the largest and the 99th
    percentile relative difference (every sample and channel) and the share of
    samples with a channel over ``bar``; also n_compared, status_changed, and
    worst_peak = [sample, channel] of the largest peak difference (None when
    no sample compares).
    """
    ok = np.asarray(m.ok) & np.asarray(ref.ok)
    out = {
        "n_compared": int(ok.sum()),
        "status_changed": int(np.sum(np.asarray(m.status) != np.asarray(ref.status))),
    }
    for field in ("rms", "peak"):
        a, b = (np.asarray(getattr(x, field), np.float64)[ok] for x in (m, ref))
        rel = np.abs(a / np.where(b == 0, 1.0, b) - 1)
        out[field] = (
            {
                "max": float(rel.max()),
                "p99": float(np.quantile(rel, 0.99)),
                f"share_over_{bar * 100:g}%": float(np.mean(rel.max(axis=1) > bar)),
            }
            if rel.size
            else None
        )
        if field == "peak":
            i, ch = np.unravel_index(np.argmax(rel), rel.shape) if rel.size else (None, None)
            out["worst_peak"] = None if i is None else [int(np.flatnonzero(ok)[i]), int(ch)]
    return out


def _merge(chunks: list[dict]) -> dict:
    if not chunks:
        return {}
    return {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]}


def config_names(results: dict) -> list[str]:
    return sorted({k.split("/")[0] for k in results if k.endswith("/status")})


def param_columns(results: dict) -> dict[str, np.ndarray]:
    """Sampled parameters as scalar columns: per-channel fields split (``J[pitch]``), fields equal
    on all channels kept as one column, constant ones dropped."""
    cols = {}
    for key in sorted(k for k in results if k.startswith("param/")):
        v, name = np.asarray(results[key]), key[len("param/") :]
        if np.ptp(v) == 0:
            continue
        if np.all(v == v[:, :1]):
            cols[name] = v[:, 0]
        else:
            for c, ch in enumerate(CHANNELS):
                if np.ptp(v[:, c]) > 0:
                    cols[f"{name}[{ch}]"] = v[:, c]
    return cols


def wilson(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval for k successes in n trials (95% by default)."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    den = 1 + z * z / n
    center = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, center - half), min(1.0, center + half)


def _stats(x: np.ndarray) -> dict | None:
    """Mean, std, p50/p95/p99 per channel of the finite values; None if there are none."""
    if x.shape[0] == 0:
        return None
    q = np.percentile(x, [50, 95, 99], axis=0)
    r = lambda a: [float(v) for v in np.atleast_1d(a)]  # noqa: E731
    return dict(mean=r(x.mean(0)), std=r(x.std(0)), p50=r(q[0]), p95=r(q[1]), p99=r(q[2]), max=r(x.max(0)))


def failed(results: dict, name: str, peak_limit_deg: float | None = None) -> np.ndarray:
    """Per run: diverged, left the domain, or (with ``peak_limit_deg``) a peak above the spec."""
    bad = results[f"{name}/status"] != OK
    if peak_limit_deg is not None:
        bad |= np.max(np.degrees(results[f"{name}/peak"]), axis=1) > peak_limit_deg
    return bad


def summarize(results: dict, peak_limit_deg: float | None = None, n_worst: int = 10, n_bins: int = 8) -> dict:
    """Statistics per configuration (see the module docstring); JSON-serializable, never NaN.

    Angles are reported in degrees (rms_deg, peak_deg); effort [N^2 m^2 s], u_max [N m].
    """
    cols = param_columns(results)
    out = {"n": int(len(results["index"])), "complete": bool(results.get("complete", True)), "configs": {}}
    for name in config_names(results):
        status = results[f"{name}/status"]
        ok = status == OK
        bad = failed(results, name, peak_limit_deg)
        k, n = int(bad.sum()), int(bad.size)
        lo, hi = wilson(k, n)
        conv = {"rms": ("rms_deg", np.degrees), "peak": ("peak_deg", np.degrees)}
        metrics = {}
        for f in METRIC_FIELDS:
            label, fn = conv.get(f, (f, lambda a: a))
            metrics[label] = _stats(fn(np.asarray(results[f"{name}/{f}"])[ok]))
        worst = _worst(results, name, ok, cols, n_worst)
        total_rms = np.where(ok, np.degrees(results[f"{name}/rms"]).sum(1), np.nan)
        sens = _sensitivity(cols, bad, ok, total_rms, n_bins)
        out["configs"][name] = dict(
            n=n,
            failures=k,
            failure_rate=k / n,
            wilson95=[lo, hi],
            status={s.label: int(np.sum(status == s)) for s in RUN_STATUSES},
            out_of_spec=int(np.sum(bad & ok)),
            metrics=metrics,
            worst=worst,
            sensitivity=sens,
        )
    if peak_limit_deg is not None:
        out["peak_limit_deg"] = peak_limit_deg
    return out


def _worst(results: dict, name: str, ok: np.ndarray, cols: dict, n_worst: int) -> list[dict]:
    """The worst samples of a configuration: failures by how early they failed, then the largest peak."""
    status = results[f"{name}/status"]
    score = np.where(ok, np.max(np.degrees(results[f"{name}/peak"]), axis=1), np.inf)
    order = np.lexsort((-score, np.where(ok, np.inf, results[f"{name}/t_fail"])))[:n_worst]
    return [
        dict(
            index=int(results["index"][i]),
            status=Status(int(status[i])).label,
            t_fail=None if ok[i] else float(results[f"{name}/t_fail"][i]),
            peak_deg=[float(v) for v in np.degrees(results[f"{name}/peak"][i])] if ok[i] else None,
            rms_deg=[float(v) for v in np.degrees(results[f"{name}/rms"][i])] if ok[i] else None,
            params={c: float(v[i]) for c, v in cols.items()},
        )
        for i in order
    ]


def _sensitivity(cols: dict, bad: np.ndarray, ok: np.ndarray, total_rms: np.ndarray, n_bins: int) -> dict:
    """Per sampled parameter: the failure rate and median RMS in its quantile bins, the rates'
    spread, and the rank correlation of the parameter with the total RMS."""
    sens = {}
    for c, v in cols.items():
        edges = np.unique(np.quantile(v, np.linspace(0, 1, n_bins + 1)))
        if edges.size < 2:
            continue
        b = np.clip(np.searchsorted(edges, v, side="right") - 1, 0, edges.size - 2)
        rows = []
        for j in range(edges.size - 1):
            sel = b == j
            kj, nj = int(bad[sel].sum()), int(sel.sum())
            ok_j = sel & ok
            rows.append(
                dict(
                    low=float(edges[j]),
                    high=float(edges[j + 1]),
                    n=nj,
                    failures=kj,
                    rate=kj / nj if nj else 0.0,
                    wilson95=list(wilson(kj, nj)),
                    median_rms_deg=float(np.median(total_rms[ok_j])) if ok_j.any() else None,
                )
            )
        rates = [r["rate"] for r in rows]
        sens[c] = dict(bins=rows, spread=float(max(rates) - min(rates)), rank_corr_rms=_spearman(v[ok], total_rms[ok]))
    return sens


def _spearman(x: np.ndarray, y: np.ndarray) -> float | None:
    """Rank correlation of a parameter with the summed RMS over the bounded runs."""
    if x.size < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return None
    rx, ry = np.argsort(np.argsort(x)), np.argsort(np.argsort(y))
    return float(np.corrcoef(rx, ry)[0, 1])


def load_results(out: str) -> dict:
    with np.load(os.path.join(out, "results.npz")) as z:
        return dict(z)


__all__ = [
    "Config",
    "run",
    "summarize",
    "wilson",
    "failed",
    "param_columns",
    "load_results",
    "resolve_dt",
]
