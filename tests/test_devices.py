"""Process-wide settings: the persistent compilation cache (a second process loads
the compiled rollout instead of compiling), XLA's CPU multi-output fusion
(same numbers, less arithmetic), its one-kernel loops (same numbers; only
in the loops where they pay) and its code-generation flags (same numbers to
float32 regrouping, fewer copies)."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import dsude_jax as dj

pytestmark = pytest.mark.slow  # subprocesses and compilations: outside the fast subset

SCRIPT = textwrap.dedent(
    """
    import jax
    hits = []
    jax.monitoring.register_event_listener(lambda name, **kw: hits.append(name))
    import dsude_jax as dj
    dj.runtime.configure(compilation_cache=True)
    sc = dj.paper_scenario(T=1.0, rms_window=(0.5, 1.0), peak_after=0.5)
    dj.evaluate(sc, dj.DSUDEGains.table1()).rms.block_until_ready()
    print("HITS", hits.count("/jax/compilation_cache/cache_hits"))
    """
)


def _run(cache):
    env = dict(os.environ, DSUDE_JAX_CACHE=str(cache))
    env.pop("XLA_FLAGS", None)
    res = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    return int(res.stdout.split("HITS")[-1])


def test_second_process_hits_the_cache(tmp_path):
    assert _run(tmp_path) == 0
    assert any(tmp_path.iterdir()), "nothing was written to the cache"
    assert _run(tmp_path) >= 1


# The three CPU options in fresh processes (the cache off, so that every program compiles and
# the numbers come from the compiled objects whose HLO is read): a short scenario, 8 gain sets,
# the jitted metrics, the gradient of the summed RMS, simulate and its gradient (argv[2] names
# the programs to build). One process with every option on, and one with each option off in
# turn, the other two on: each option is judged against the same "all on" process.
OPTIONS_SCRIPT = textwrap.dedent(
    """
    import json, os, re, sys, warnings
    import jax, jax.numpy as jnp, numpy as np
    import dsude_jax as dj
    done = dj.runtime.configure(cpu_flags=True, loop_kernels=True, compilation_cache=True)
    sys.path.insert(0, sys.argv[1])
    from gradient_hlo import _computations, loops
    warnings.simplefilter("ignore", dj.DtWarning)
    build = sys.argv[2].split(",")
    sc = dj.paper_scenario(T=1.0, rms_window=(0.5, 1.0), peak_after=0.5)
    rng = np.random.default_rng(0)
    g = dj.DSUDEGains(*(jnp.asarray(v * np.exp(rng.uniform(-0.2, 0.2, (8, 3))), jnp.float32)
                        for v in dj.DSUDEGains.table1()))
    programs = dict(
        fwd=lambda g: dj.evaluate(sc, g),
        grad=jax.grad(lambda g: jnp.sum(dj.evaluate(sc, g).rms)),
        sim=lambda g: dj.simulate(sc, g).Theta,
        sim_grad=jax.grad(lambda g: jnp.sum(dj.rms(dj.simulate(sc, g), 0.5, 1.0))),
    )
    compiled = {k: jax.jit(programs[k]).lower(g).compile() for k in build}

    def reach(comps, name, follow):
        seen, todo = set(), [name]
        while todo:
            c = todo.pop()
            if c not in seen:
                seen.add(c)
                todo += [m for line in comps.get(c, []) for m in re.findall(follow + r"=%([\\w.\\-]+)", line)]
        return seen

    def kernels(f):
        # (one-kernel loops, whether the loop stacking the most values per step is one of them,
        #  loop bodies left kernel by kernel, loop bodies)
        comps = _computations(f.as_text())
        hoisted = set()
        for lines in comps.values():
            for line in lines:
                m = re.search(r"to_apply=%([\\w.\\-]+)", line)
                if m and 'xla_cpu_small_call="true"' in line and " call(" in line:
                    hoisted |= reach(comps, m.group(1), r"(?:calls|body|condition|to_apply)")
        bodies = [m for lines in comps.values() for line in lines for m in re.findall(r"body=%([\\w.\\-]+)", line)]
        dus = lambda b: sum(line.count("dynamic-update-slice(") for c in reach(comps, b, "calls") for line in comps[c])
        stacker = max(bodies, key=dus)
        n = sum(" call(" in line and 'xla_cpu_small_call="true"' in line for lines in comps.values() for line in lines)
        return n, stacker in hoisted, len(set(bodies) - hoisted), len(set(bodies))

    def copies(f):
        # copies of arrays (not of loop counters) made inside a loop body, once per iteration
        comps = _computations(f.as_text())
        bodies = {m for lines in comps.values() for line in lines for m in re.findall(r"body=%([\\w.\\-]+)", line)}
        return sum(" copy(" in line and not re.search(r"= [a-z0-9]+\\[\\] copy", line)
                   for b in bodies for line in comps[b])

    grad = compiled["grad"]
    out = dict(
        fusion=done["cpu_fusion"], loops=done["loop_kernels"], codegen=done["cpu_codegen"],
        flags=os.environ.get("XLA_FLAGS", ""),
        reverse=dj.sim.rollout.reverse_mode(), kernels={k: kernels(f) for k, f in compiled.items()},
        ops=sum(sum(v for k, v in c.items() if not k.startswith("#")) for _, c in loops(grad.as_text(), 1000)),
        copies=copies(grad), grad=np.concatenate([np.ravel(x) for x in grad(g)]).tolist())
    m = compiled["fwd"](g)
    out.update(rms=np.asarray(m.rms).tolist(), peak=np.asarray(m.peak).tolist())
    if "sim" in compiled:
        out["theta"] = np.asarray(compiled["sim"](g)[:, ::10]).tolist()
    print("OUT", json.dumps(out))
    """
)


def _options_run(build: str, **env_vars: str) -> dict:
    """OPTIONS_SCRIPT in a fresh process (benchmarks/dev/ importable, cache off, XLA_FLAGS left to
    dsude_jax), building the programs named in ``build``; the JSON it prints after "OUT"."""
    env = dict(os.environ, DSUDE_JAX_CACHE="0", **env_vars)
    env.pop("XLA_FLAGS", None)
    bench = str(Path(__file__).resolve().parents[1] / "benchmarks" / "dev")
    res = subprocess.run(
        [sys.executable, "-c", OPTIONS_SCRIPT, bench, build], capture_output=True, text=True, env=env, timeout=300
    )
    assert res.returncode == 0, res.stderr[-2000:]
    return json.loads(res.stdout.split("OUT", 1)[1])


def _same_numbers(a: dict, b: dict, keys, what: str):
    """The option regroups float32 arithmetic, nothing else: the gradient's tiny entries are judged
    against its largest."""
    for key in keys:
        atol = 1e-5 * np.max(np.abs(b[key])) if key == "grad" else 1e-9
        np.testing.assert_allclose(a[key], b[key], rtol=1e-4, atol=atol, err_msg=f"{what}: {key}")


def _this_process() -> dict:
    """OPTIONS_SCRIPT's forward and gradient numbers, computed here (the suite's XLA flags)."""
    import jax
    import jax.numpy as jnp

    sc = dj.paper_scenario(T=1.0, rms_window=(0.5, 1.0), peak_after=0.5)
    rng = np.random.default_rng(0)
    g = dj.DSUDEGains(*(jnp.asarray(v * np.exp(rng.uniform(-0.2, 0.2, (8, 3))), jnp.float32)
                        for v in dj.DSUDEGains.table1()))  # fmt: skip
    m = dj.evaluate(sc, g)
    grad = jax.grad(lambda g: jnp.sum(dj.evaluate(sc, g).rms))(g)
    return dict(rms=np.asarray(m.rms).tolist(), peak=np.asarray(m.peak).tolist(),
                grad=np.concatenate([np.ravel(x) for x in grad]).tolist())  # fmt: skip


def test_cpu_options_each_takes_effect_where_it_pays_with_the_same_numbers():
    """Multi-output fusion: less arithmetic in the gradient. Loop kernels: every loop of the
    forward, the gradient and simulate is one kernel, but not simulate's reverse-mode recording.
    Code-generation flags: fewer copies in the gradient's loops. Each: the same numbers. And
    the same numbers as this process's, whose XLA flags (conftest: XLA's legacy CPU emitters at
    its lowest optimisation, no loop kernels) are what the rest of the suite checks the simulator with."""
    from dsude_jax.sim.devices import CPU_CODEGEN_FLAGS, CPU_CODEGEN_JAXLIB, jaxlib_series

    on = _options_run("fwd,grad,sim,sim_grad")
    assert on["fusion"] and "xla_cpu_use_multi_output_fusion" in on["flags"]
    assert on["loops"] and "xla_cpu_small_while_loop_byte_threshold" in on["flags"]
    assert "xla_cpu_use_fusion_emitters" not in on["flags"]  # the users' emitters...
    assert "xla_backend_optimization_level" not in on["flags"]  # ...at XLA's full optimisation
    _same_numbers(_this_process(), on, ("rms", "peak", "grad"), "the suite's XLA flags")

    fusion_off = _options_run("fwd,grad", DSUDE_JAX_CPU_FUSION="0")
    assert not fusion_off["fusion"] and "xla_cpu_use_multi_output_fusion" not in fusion_off["flags"]
    # XLA takes the option: the gradient's scan bodies do clearly less work
    # (benchmarks/dev/gradient_hlo.py counts it at the paper scenario).
    assert on["ops"] < 0.8 * fusion_off["ops"], (on["ops"], fusion_off["ops"])
    _same_numbers(on, fusion_off, ("rms", "peak", "grad"), "fusion")

    loops_off = _options_run("fwd,grad,sim", DSUDE_JAX_CPU_LOOPS="0")
    assert on["reverse"] == "adjoint"  # rollout.reverse_mode
    # XLA takes the option: every loop of the forward, of the gradient and of
    # simulate becomes one kernel (each writes at most one packed buffer per
    # step, see adjoint and rollout.simulate)...
    k = on["kernels"]
    assert k["fwd"][0] >= 1 and k["fwd"][2] == 0
    assert k["grad"][0] >= 3 and k["grad"][2] == 0
    assert k["sim"][0] >= 1 and k["sim"][2] == 0
    # ...but not reverse mode's residual recording through simulate, where that
    # form is slow (actuator.delay_write).
    assert not k["sim_grad"][1]
    assert not loops_off["loops"] and "xla_cpu_small_while_loop_byte_threshold" not in loops_off["flags"]
    assert all(v[0] == 0 for v in loops_off["kernels"].values())
    assert loops_off["reverse"] == "checkpoint"
    _same_numbers(on, loops_off, ("rms", "peak", "theta", "grad"), "loop kernels")

    if jaxlib_series() not in CPU_CODEGEN_JAXLIB:
        pytest.skip(f"jaxlib {jaxlib_series()}: the code-generation flags are off outside CPU_CODEGEN_JAXLIB")
    codegen_off = _options_run("fwd,grad", DSUDE_JAX_CPU_CODEGEN="0")
    assert codegen_off["codegen"] == [] and not any(k in codegen_off["flags"] for k in CPU_CODEGEN_FLAGS)
    region = "xla_cpu_copy_insertion_use_region_analysis"
    assert region in on["codegen"] and f"--{region}=true" in on["flags"]
    # XLA takes it: the gradient's recording loop no longer copies its carry every
    # step (devices.CPU_CODEGEN_FLAGS).
    assert on["copies"] <= codegen_off["copies"] - 8, (on["copies"], codegen_off["copies"])
    _same_numbers(on, codegen_off, ("rms", "peak", "grad"), "code generation")


def test_cpu_codegen_flags_keep_the_users_value():
    script = "import os, dsude_jax as dj; dj.runtime.configure(cpu_flags=True); print('FLAGS', os.environ['XLA_FLAGS'])"
    env = dict(os.environ, XLA_FLAGS="--xla_cpu_prefer_vector_width=128")
    env.pop("DSUDE_JAX_CPU_CODEGEN", None)
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    flags = res.stdout.split("FLAGS", 1)[1]
    assert "--xla_cpu_prefer_vector_width=128" in flags and "vector_width=512" not in flags


def test_cpu_codegen_flags_only_on_the_checked_jaxlib_series_unless_forced():
    script = textwrap.dedent(
        """
        import os
        import dsude_jax.sim.devices as d  # the import sets nothing
        d.CPU_CODEGEN_JAXLIB = ()  # as if this jaxlib were another series
        del os.environ["DSUDE_JAX_CPU_CODEGEN"]
        print("DEFAULT", d.use_cpu_codegen_flags())
        os.environ["DSUDE_JAX_CPU_CODEGEN"] = "1"
        print("FORCED", d.use_cpu_codegen_flags())
        """
    )
    env = dict(os.environ, DSUDE_JAX_CPU_CODEGEN="0")
    env.pop("XLA_FLAGS", None)
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    out = dict(line.split(" ", 1) for line in res.stdout.splitlines() if line.startswith(("DEFAULT", "FORCED")))
    assert out["DEFAULT"] == "[]"
    from dsude_jax.sim.devices import _xla_knows

    if _xla_knows("xla_cpu_copy_insertion_use_region_analysis"):
        assert "xla_cpu_copy_insertion_use_region_analysis" in out["FORCED"]


def test_import_changes_nothing_about_the_process(tmp_path):
    """``import dsude_jax`` leaves XLA_FLAGS, the compilation cache and JAX's backends alone;
    ``runtime.configure`` is what sets them."""
    script = textwrap.dedent(
        """
        import json, os
        import jax, jax.extend.backend as jb
        before = (os.environ.get("XLA_FLAGS"), jax.config.jax_compilation_cache_dir)
        import dsude_jax as dj
        after = (os.environ.get("XLA_FLAGS"), jax.config.jax_compilation_cache_dir)
        started = jb.get_backend.cache_info().currsize
        import threadpoolctl
        blas = lambda: sorted({i["num_threads"] for i in threadpoolctl.threadpool_info() if i["user_api"] == "blas"})
        blas_before = blas()
        done = dj.runtime.configure(**dj.runtime.CLI)
        print("OUT", json.dumps(dict(before=before, after=after, started=started, done=done,
                                     flags=os.environ.get("XLA_FLAGS", ""), devices=jax.device_count(),
                                     blas=[blas_before, blas()])))
        """
    )
    env = dict(os.environ, DSUDE_JAX_CACHE=str(tmp_path))
    for k in ("XLA_FLAGS", *dj.devices.BLAS_ENV):
        env.pop(k, None)
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    out = json.loads(res.stdout.split("OUT", 1)[1])
    assert out["before"] == out["after"] == [None, None] and out["started"] == 0
    assert out["done"]["cpu_fusion"] and out["done"]["loop_kernels"] and out["done"]["compilation_cache"]
    assert "xla_force_host_platform_device_count" in out["flags"] and out["devices"] == os.cpu_count()
    # numpy's BLAS (loaded before configure ran) on one thread: the call, not an environment variable
    assert out["done"]["blas_threads"] == 1 and out["blas"][1] == [1], out["blas"]


def test_a_blas_thread_count_the_user_set_wins(monkeypatch):
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "4")
    assert dj.devices.limit_blas_threads(1) is None


def test_a_large_unconfigured_cpu_batch_warns_once_with_the_line_to_add(monkeypatch):
    """Host devices and loop kernels are process flags the engine cannot set for a user who did
    not call runtime.configure: a large CPU batch without them warns, once, naming the line."""
    import warnings

    import jax

    from dsude_jax.sim import devices as d

    one = [jax.devices("cpu")[0]]
    monkeypatch.setattr(d, "_warned_unconfigured", False)
    monkeypatch.setattr(d.os, "cpu_count", lambda: 2)
    with warnings.catch_warnings():
        warnings.simplefilter("error", d.PerformanceWarning)
        d.warn_if_unconfigured(d.SLOW_BATCH - 1, one)  # small: silent
    with pytest.warns(d.PerformanceWarning, match=r"dsude_jax\.runtime\.configure\(\*\*dsude_jax\.runtime\.CLI\)"):
        d.warn_if_unconfigured(d.SLOW_BATCH, one)
    with warnings.catch_warnings():
        warnings.simplefilter("error", d.PerformanceWarning)
        d.warn_if_unconfigured(4 * d.SLOW_BATCH, one)  # once per process
