"""Arithmetic per time step in the compiled forward and gradient, loop by loop: a noise-free
companion to benchmarks/gradients.py.

Compiles (does not run) the jitted forward and reverse-mode gradient of the
summed 14-16 s RMS, as benchmarks/gradients.py does, and counts in the
optimized HLO of each scan loop body the elementwise operations times the
elements they produce (inside fusions too): what the loop computes per step,
whatever XLA duplicated into several fusions included. Also the sin/cos/tan
elements, the fusions and the dynamic-update-slices (one per stacked residual)
per step. Timings on a shared CPU drift by +-5%; these counts do not, so a
change to the gradient can be judged by them before it is timed.

    python benchmarks/dev/gradient_hlo.py [--batch 128] [--reverse adjoint|checkpoint]

The count is an estimate of work, not of time: it leaves out memory traffic
and weighs a division like an addition.
"""

import argparse
import collections
import platform
import re
import warnings

ELEMENTWISE = set(
    "add subtract multiply divide sine cosine tan exponential log sqrt rsqrt negate select compare "
    "maximum minimum abs clamp power tanh floor round-nearest-even is-finite".split()
)
TRIG = ("sine", "cosine", "tan")


def _computations(hlo: str) -> dict[str, list[str]]:
    comps, cur = {}, None
    for line in hlo.splitlines():
        m = re.match(r"^(ENTRY )?%?([\w.\-]+) .*\{$", line)
        if m and not line.startswith(" "):
            cur = m.group(2)
            comps[cur] = []
        elif cur and line.startswith("  "):
            comps[cur].append(line)
    return comps


def _elements(line: str) -> int:
    m = re.search(r"= \w+\[([\d,]*)\]", line)
    if not m:
        return 0
    n = 1
    for d in m.group(1).split(","):
        n *= int(d) if d else 1
    return n


def _count(comps, name, memo):
    """Counter of element-ops by opcode, plus '#fusion' and '#dus', for one computation and its callees."""
    if name in memo:
        return memo[name]
    c = collections.Counter()
    for line in comps.get(name, []):
        m = re.search(r"= \S+ ([\w\-]+)\(", line)
        if m:
            op = m.group(1)
            if op in ELEMENTWISE:
                c[op] += _elements(line)
            elif op == "fusion":
                c["#fusion"] += 1
            elif op == "dynamic-update-slice":
                c["#dus"] += 1
        for sub in re.findall(r"(?:calls|to_apply)=%([\w.\-]+)", line):
            c += _count(comps, sub, memo)
    memo[name] = c
    return c


def loops(hlo: str, min_ops: int):
    """(while name, counter) for every while loop whose body does at least min_ops element-ops."""
    comps, memo, out = _computations(hlo), {}, []
    for lines in comps.values():
        for line in lines:
            m = re.search(r"%([\w.\-]+) = .* while\(.*body=%([\w.\-]+)", line)
            if m:
                c = _count(comps, m.group(2), memo)
                if sum(v for k, v in c.items() if not k.startswith("#")) >= min_ops:
                    out.append((m.group(1), c))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=128, help="samples (one CPU chunk by default)")
    ap.add_argument(
        "--reverse",
        choices=("adjoint", "checkpoint"),
        default="adjoint",
        help="reverse-mode scheme (dsude_jax.Options.reverse; adjoint: what tune.py runs)",
    )
    args = ap.parse_args()
    import jax
    import jax.numpy as jnp
    import numpy as np

    import dsude_jax as dj

    dj.runtime.configure(cpu_flags=True, compilation_cache=True)
    warnings.simplefilter("ignore", dj.DtWarning)
    opts = dj.Options(reverse=args.reverse)
    sc = dj.paper_scenario()
    rng = np.random.default_rng(0)
    g = dj.DSUDEGains(
        *(jnp.asarray(v * np.exp(rng.uniform(-0.2, 0.2, (args.batch, 3))), jnp.float32) for v in dj.DSUDEGains.table1())
    )
    loss = lambda g: jnp.sum(dj.evaluate(sc, g, options=opts).rms)  # noqa: E731
    print(
        f"# {platform.node()}: jax {jax.__version__} ({jax.devices()[0].platform}); batch {args.batch}; "
        f"paper scenario at dt = {sc.dt:g} s, {sc.integrator}, {sc.dtype}; reverse mode {args.reverse}; "
        "per time step, per loop"
    )
    head = f"{'element-ops':>12s} {'per sample':>10s} {'sin/cos/tan':>11s} {'fusions':>8s} {'DUS':>5s}"
    print(f"{'':9s} {'loop':12s} {head}")
    totals = {}
    for name, fn in (("forward", jax.jit(loss)), ("gradient", jax.jit(jax.grad(loss)))):
        # the per-step scan bodies; the outer loop over chunks does ~60 element-ops per sample
        found = loops(fn.lower(g).compile().as_text(), min_ops=200 * args.batch)
        totals[name] = 0
        for loop, c in found:
            ops = sum(v for k, v in c.items() if not k.startswith("#"))
            totals[name] += ops
            print(
                f"{name:9s} {loop:12s} {ops:12d} {ops / args.batch:10.0f} {sum(c[t] for t in TRIG):11d} "
                f"{c['#fusion']:8d} {c['#dus']:5d}"
            )
    print(f"gradient / forward element-ops per step: {totals['gradient'] / totals['forward']:.2f}x")


if __name__ == "__main__":
    main()
