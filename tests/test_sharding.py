"""Sharding the batch over several devices changes nothing but speed.

JAX fixes its device count at start-up, so the multi-device run happens in a
subprocess with two host CPU devices (the same code path as several GPUs or
hosts under jax.distributed) and is compared with this process's one device.
"""

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from conftest import host_devices_env

import dsude_jax as dj
from dsude_jax import montecarlo as mc
from dsude_jax import uncertainty as U

pytestmark = [pytest.mark.slow, pytest.mark.x64]  # subprocesses and compilations: outside the fast subset

SCRIPT = textwrap.dedent(
    """
    import os, sys, json, re
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np, dsude_jax as dj
    # the cache: each program's AOT compile (for its HLO) and its jitted call compile once
    dj.runtime.configure(compilation_cache=True)
    from dsude_jax import montecarlo as mc, uncertainty as U
    from dsude_jax.sim import rollout
    assert jax.device_count() == 2
    sc, g = dj.paper_scenario(**json.loads(sys.argv[1])), dj.DSUDEGains.table1()
    td = np.array([[0.0], [0.02], [0.04], [0.06], [0.2]])  # B = 5: padded to 6 on 2 devices
    gb = g._replace(k1=np.linspace(1.5, 2.5, 5)[:, None])
    m = dj.evaluate(sc.replace(td=td), gb)
    pattern = r"(all-reduce|all-gather|collective-permute|all-to-all|reduce-scatter)(-start)?\\("
    count = lambda h: (len(re.findall(pattern, h)), "num_partitions=2" in h)
    # the programs evaluate runs: this batch, a Monte Carlo chunk (7 airframes), a map's cells
    draws, key = U.sample_batch(U.default_population(), sc, 0, np.arange(7))
    mc_sc = U.apply(sc.replace(max_delay_steps=64), draws, key)
    cells = g._replace(Ts2=np.geomspace(1e-3, 0.9, 9)[:, None], Tf1=np.geomspace(1e-3, 1.0, 9)[:, None])
    programs = {
        "evaluate": count(rollout.compiled_text(sc.replace(td=td), gb)),
        "montecarlo": count(rollout.compiled_text(mc_sc, g)),
        "region_map": count(rollout.compiled_text(sc.replace(dt=1.25e-3, dt_check="off"), cells)),
    }
    # and the pattern does find one: a sum over a sharded array all-reduces
    mesh = rollout.batch_mesh()
    x = jax.device_put(np.arange(4.0), jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch")))
    control = count(jax.jit(lambda v: v.sum()).lower(x).compile().as_text())[0]
    # a Monte Carlo run in chunks of 7, each split over the two devices
    res = mc.run(sc, [mc.Config("table1", g)], U.default_population(), 21, seed=4, chunk=7)
    print(json.dumps({"rms": np.asarray(m.rms).tolist(), "status": np.asarray(m.status).tolist(),
                      "host": isinstance(m.rms, np.ndarray), "programs": programs, "control": control,
                      "mc": {k: np.asarray(v).tolist() for k, v in res.items() if k.startswith("table1/")}}))
    """
)
KW = dict(T=3.0, rms_window=(2.0, 3.0), peak_after=1.0, dtype="float64")


def test_two_devices_equal_one_and_no_collectives():
    """evaluate on two host devices equals one device's, and so does a Monte Carlo run whose
    chunks (7 airframes) are split over them (one device here: one chunk of 21)."""
    env = host_devices_env(2)
    res = subprocess.run(
        [sys.executable, "-c", SCRIPT, json.dumps(KW)], capture_output=True, text=True, env=env, timeout=300
    )
    assert res.returncode == 0, res.stderr[-2000:]
    two = json.loads(res.stdout.strip().splitlines()[-1])
    # No compiled collective in any of them, each partitioned over both devices; the padded
    # batch is cut on the host.
    assert two["programs"] == {k: [0, True] for k in ("evaluate", "montecarlo", "region_map")}
    assert two["host"] and two["control"] > 0
    td = np.array([[0.0], [0.02], [0.04], [0.06], [0.2]])
    one = dj.evaluate(
        dj.paper_scenario(**KW).replace(td=td), dj.DSUDEGains.table1()._replace(k1=np.linspace(1.5, 2.5, 5)[:, None])
    )
    assert two["status"] == np.asarray(one.status).tolist()
    rms_one = np.asarray(one.rms)
    ok = np.isfinite(rms_one)
    np.testing.assert_allclose(np.array(two["rms"])[ok], rms_one[ok], rtol=1e-12)
    res = mc.run(dj.paper_scenario(**KW), [mc.Config("table1", dj.DSUDEGains.table1())], U.default_population(), 21,
                 seed=4, chunk=21)  # fmt: skip
    assert set(two["mc"]) == {k for k in res if k.startswith("table1/")}
    for k, v in two["mc"].items():
        np.testing.assert_allclose(np.asarray(v), res[k], rtol=1e-10, err_msg=k)


def test_cpu_chunking_equals_one_pass():
    """Batches above Options.cpu_chunk run in sequential chunks (padded); results equal chunk-free runs."""
    chunk = dj.Options().cpu_chunk
    B = chunk + 5
    k1 = np.linspace(1.5, 2.5, B)[:, None]
    sc = dj.paper_scenario(**KW)
    m = dj.evaluate(sc, dj.DSUDEGains.table1()._replace(k1=k1))
    assert m.rms.shape == (B, 3)
    for i in (0, chunk - 1, chunk, B - 1):
        one = dj.evaluate(sc, dj.DSUDEGains.table1()._replace(k1=float(k1[i, 0])))
        np.testing.assert_allclose(m.rms[i], one.rms, rtol=1e-12)


TUNER_SCRIPT = textwrap.dedent(
    """
    import os, sys, json, re
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np, dsude_jax as dj
    # the cache: each program's AOT compile (for its HLO) and its jitted call compile once
    dj.runtime.configure(compilation_cache=True)
    from dsude_jax.studies import tuning as tu
    sc, g = dj.paper_scenario(**json.loads(sys.argv[1])), dj.DSUDEGains.table1()
    starts = [g, g._replace(Tf2=0.3), g._replace(k1=1.5)]  # 3 starts: padded to 4 on 2 devices
    pattern = r"(all-reduce|all-gather|collective-permute|all-to-all|reduce-scatter)(-start)?\\("
    out = {}
    for n in (2, 1):
        tn = tu.Tuner(sc, steps=3, learning_rate=0.05, devices=jax.devices()[:n])
        s = tn.init(starts)
        if n == 2:  # the programs as Tuner runs them: forward on the starts padded to 4, gradient 2 at a time,
            # the damping term's pullback on the 3
            S_pad, S_grad = tn._pad(3), tn._pad(1)
            padded = type(s.z)(*(np.concatenate([np.asarray(v), np.asarray(v)[-1:]]) for v in s.z))
            first = type(s.z)(*(np.asarray(v)[:S_grad] for v in s.z))
            hlo = [tn._program(S_grad)[0].lower(first).compile().as_text()]
            hlo.append(tn._program(S_pad)[1].lower(padded).compile().as_text())
            _, (A0, A1), (C0, C1) = tn._linearize(tn.constraint.gains(s.z))  # the damping term's pullback, S rows
            cot = tuple(np.zeros(np.shape(a), np.float32) for a in (A0, A1, C0, C1))
            hlo.append(tn._mats_pull.lower(s.z, cot).compile().as_text())
            collectives = sum(len(re.findall(pattern, h)) for h in hlo)
            calls = tn._dispatch(s.z, grad=True)[0]
            sharded = min(len(c[2].k1.sharding.device_set) for c in calls) if len(calls) == 2 else 0
        for _ in range(3):
            s, info = tn.step(s)
        out[n] = [np.asarray(v).tolist() for v in s.z] + [np.asarray(s.best_loss).tolist()]
    print(json.dumps(dict(collectives=collectives, sharded=sharded, two=out[2], one=out[1])))
    """
)


def test_tuner_shards_its_starts_without_collectives():
    """Tuner runs its starts sharded over the devices (one per core under tune.py). Its
    programs must hold no collective (a summed loss's all-reduce hung XLA CPU, and so did
    an eager op on sharded outputs: hence Tuner._dispatch / _collect, which pad on one
    device and cut on the host), and the steps match one device's."""
    env = host_devices_env(2)
    res = subprocess.run(
        [sys.executable, "-c", TUNER_SCRIPT, json.dumps(KW)], capture_output=True, text=True, env=env, timeout=300
    )
    assert res.returncode == 0, res.stderr[-2000:]
    r = json.loads(res.stdout.strip().splitlines()[-1])
    assert r["collectives"] == 0 and r["sharded"] == 2
    for a, b in zip(r["two"], r["one"]):
        np.testing.assert_allclose(np.array(a), np.array(b), rtol=1e-9)
