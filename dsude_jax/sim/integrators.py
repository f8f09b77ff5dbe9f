"""Explicit Runge-Kutta tableaus for the fixed-step rollout.

The rollout needs the stage layout (c, a, b) rather than a black-box step,
because the dead-time buffer stores the command at every stage of every step
(see ``actuator``): stage k of a step reads stage k of the step one delay back.
"""

from __future__ import annotations

from typing import NamedTuple


class Tableau(NamedTuple):
    c: tuple[float, ...]
    a: tuple[tuple[float, ...], ...]
    b: tuple[float, ...]
    order: int

    @property
    def stages(self) -> int:
        return len(self.b)


TABLEAUS = {
    "euler": Tableau(c=(0.0,), a=((),), b=(1.0,), order=1),
    "heun": Tableau(c=(0.0, 1.0), a=((), (1.0,)), b=(0.5, 0.5), order=2),
    "rk3": Tableau(c=(0.0, 0.5, 1.0), a=((), (0.5,), (-1.0, 2.0)), b=(1 / 6, 2 / 3, 1 / 6), order=3),
    "rk4": Tableau(
        c=(0.0, 0.5, 0.5, 1.0),
        a=((), (0.5,), (0.0, 0.5), (0.0, 0.0, 1.0)),
        b=(1 / 6, 1 / 3, 1 / 3, 1 / 6),
        order=4,
    ),
}


def rk_step(tableau: Tableau, f, y, h):
    """One explicit Runge-Kutta step of y' = f(y, s) from y over h, s the time into the step (for
    a model whose inputs are known inside the step; the rollout's own stages carry the dead-time
    buffer instead)."""
    ks = []
    for c, row in zip(tableau.c, tableau.a):
        yi = y
        for a, k in zip(row, ks):
            if a:
                yi = yi + (a * h) * k
        ks.append(f(yi, c * h))
    return y + h * sum(b * k for b, k in zip(tableau.b, ks) if b)
