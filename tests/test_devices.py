"""The persistent compilation cache: a second process loads the compiled rollout instead of compiling."""

import os
import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent(
    """
    import jax
    hits = []
    jax.monitoring.register_event_listener(lambda name, **kw: hits.append(name))
    import dsude_jax as dj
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
