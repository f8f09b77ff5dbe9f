"""Sharding the batch over several devices changes nothing but speed.

JAX fixes its device count at start-up, so the multi-device run happens in a
subprocess with two host CPU devices (the same code path as several GPUs or
hosts under jax.distributed) and is compared with this process's one device.
"""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np

import dsude_jax as dj

SCRIPT = textwrap.dedent(
    """
    import os, sys, json
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np, dsude_jax as dj
    assert jax.device_count() == 2
    sc, g = dj.paper_scenario(**json.loads(sys.argv[1])), dj.DSUDEGains.table1()
    td = np.array([[0.0], [0.02], [0.04], [0.06], [0.2]])  # B = 5: padded to 6 on 2 devices
    m = dj.evaluate(sc.replace(td=td), g._replace(k1=np.linspace(1.5, 2.5, 5)[:, None]))
    assert len(m.rms.sharding.device_set) == 2
    print(json.dumps({"rms": np.asarray(m.rms).tolist(), "status": np.asarray(m.status).tolist()}))
    """
)
KW = dict(T=3.0, rms_window=(2.0, 3.0), peak_after=1.0, dtype="float64")


def test_two_devices_equal_one():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    res = subprocess.run(
        [sys.executable, "-c", SCRIPT, json.dumps(KW)], capture_output=True, text=True, env=env, timeout=300
    )
    assert res.returncode == 0, res.stderr[-2000:]
    two = json.loads(res.stdout.strip().splitlines()[-1])
    td = np.array([[0.0], [0.02], [0.04], [0.06], [0.2]])
    one = dj.evaluate(
        dj.paper_scenario(**KW).replace(td=td), dj.DSUDEGains.table1()._replace(k1=np.linspace(1.5, 2.5, 5)[:, None])
    )
    assert two["status"] == np.asarray(one.status).tolist()
    rms_one = np.asarray(one.rms)
    ok = np.isfinite(rms_one)
    np.testing.assert_allclose(np.array(two["rms"])[ok], rms_one[ok], rtol=1e-12)


def test_cpu_chunking_equals_one_pass():
    """Batches above CPU_CHUNK run in sequential chunks (padded); results equal chunk-free runs."""
    from dsude_jax import rollout

    B = rollout.CPU_CHUNK + 5
    k1 = np.linspace(1.5, 2.5, B)[:, None]
    sc = dj.paper_scenario(**KW)
    m = dj.evaluate(sc, dj.DSUDEGains.table1()._replace(k1=k1))
    assert m.rms.shape == (B, 3)
    for i in (0, rollout.CPU_CHUNK - 1, rollout.CPU_CHUNK, B - 1):
        one = dj.evaluate(sc, dj.DSUDEGains.table1()._replace(k1=float(k1[i, 0])))
        np.testing.assert_allclose(m.rms[i], one.rms, rtol=1e-12)
