"""Two processes under jax.distributed on localhost (one CPU device each) equal one process.

The same path as one process per node on a cluster (examples/slurm_montecarlo.sh,
docs/cluster.md): a coordinator on 127.0.0.1 and a free port, every process
given the same arguments. Each launch has a timeout, so a hang fails the test
instead of stalling the suite.
"""

import json
import os
import socket
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from conftest import host_devices_env

import dsude_jax as dj

pytestmark = pytest.mark.slow  # subprocesses and compilations: outside the fast subset

ROOT = os.path.join(os.path.dirname(__file__), "..")
ONE_DEVICE = host_devices_env(1)
TIMEOUT = 240


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _two_processes(argv_of, timeout=TIMEOUT):
    """Run argv_of(process_id) for ids 0 and 1 at once; returns their (returncode, stdout, stderr)."""
    procs = [
        subprocess.Popen(
            argv_of(i), cwd=ROOT, env=ONE_DEVICE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        for i in (0, 1)
    ]
    out = []
    try:
        for p in procs:
            o, e = p.communicate(timeout=timeout)
            out.append((p.returncode, o, e))
    except subprocess.TimeoutExpired:
        for p in procs:
            p.kill()
        raise AssertionError(f"two-process run did not finish in {timeout} s (a hang)") from None
    return out


MC_ARGS = [
    "--n", "40", "--chunk", "16", "--seed", "5", "--configs", "table1", "--no-progress",
    "--set", "scenario.T=4.0", "--set", "scenario.rms_window=[2.0, 4.0]", "--set", "scenario.peak_after=1.0",
]  # fmt: skip


def test_two_process_montecarlo_equals_one_process(tmp_path):
    """tuning/montecarlo.py --distributed: 40 airframes in 3 chunks of 14 (the last padded), each
    chunk split over the two processes' devices; process 0 writes. results.npz equals a
    single-process run of the same seed on two host devices bit for bit, and so does the summary."""
    port = _free_port()
    dist = str(tmp_path / "two")
    runs = _two_processes(
        lambda i: [sys.executable, "tuning/montecarlo.py", *MC_ARGS, "--out", dist, "--distributed",
                   "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", str(i)]
    )  # fmt: skip
    for rc, _, err in runs:
        assert rc == 0, err[-3000:]
    # One process with two host devices does the same work per device (float32: a vector of
    # 14 samples on one device rounds differently from two of 7, by up to 5e-6 relative).
    single = str(tmp_path / "one")
    res = subprocess.run(
        [sys.executable, "tuning/montecarlo.py", *MC_ARGS, "--out", single],
        cwd=ROOT,
        env=host_devices_env(2),
        capture_output=True,
        text=True,
        timeout=TIMEOUT,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    with np.load(os.path.join(dist, "results.npz")) as a, np.load(os.path.join(single, "results.npz")) as b:
        assert sorted(a.files) == sorted(b.files) and len(a["index"]) == 40
        for k in a.files:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    load = lambda d: {k: v for k, v in json.load(open(os.path.join(d, "summary.json"))).items() if "wall" not in k}  # noqa: E731
    assert load(dist) == load(single)
    assert not [f for f in os.listdir(os.path.join(dist, "chunks")) if f.endswith(".tmp.npz")]
    assert "wrote" in runs[0][1] and "wrote" not in runs[1][1]  # only process 0 writes


EVALUATE = textwrap.dedent(
    """
    import json, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np, dsude_jax as dj
    dj.init_distributed(sys.argv[1], 2, int(sys.argv[2]))
    assert jax.device_count() == 2 and jax.local_device_count() == 1
    sc = dj.paper_scenario(T=3.0, rms_window=(2.0, 3.0), peak_after=1.0, dtype="float64")
    td = np.array([[0.0], [0.02], [0.04], [0.06], [0.2]])  # B = 5 on 2 devices: padded to 6 on the host
    m = dj.evaluate(sc.replace(td=td), dj.DSUDEGains.table1()._replace(k1=np.linspace(1.5, 2.5, 5)[:, None]))
    print(json.dumps({"rms": np.asarray(m.rms).tolist(), "status": np.asarray(m.status).tolist()}))
    """
)


@pytest.mark.x64
def test_evaluate_on_a_two_process_mesh_equals_one_process():
    """dj.evaluate over a mesh spanning two processes: every process gets the whole result."""
    port = _free_port()
    runs = _two_processes(lambda i: [sys.executable, "-c", EVALUATE, f"127.0.0.1:{port}", str(i)])
    for rc, _, err in runs:
        assert rc == 0, err[-3000:]
    got = [json.loads(o.strip().splitlines()[-1]) for _, o, _ in runs]
    assert got[0] == got[1]
    sc = dj.paper_scenario(T=3.0, rms_window=(2.0, 3.0), peak_after=1.0, dtype="float64")
    td = np.array([[0.0], [0.02], [0.04], [0.06], [0.2]])
    one = dj.evaluate(sc.replace(td=td), dj.DSUDEGains.table1()._replace(k1=np.linspace(1.5, 2.5, 5)[:, None]))
    assert got[0]["status"] == np.asarray(one.status).tolist()
    ok = np.isfinite(np.asarray(one.rms))
    np.testing.assert_allclose(np.array(got[0]["rms"])[ok], np.asarray(one.rms)[ok], rtol=1e-10)
