"""Where a long job's time goes: wall time by phase, and how much of it JAX spent compiling.

    clock = Phases()
    with clock("tuning"):
        ...
    clock.rows   # [{"phase": "tuning", "wall_s": 99.1, "compile_s": 31.4}, ...]

Compile time is what JAX reports while the phase runs (``jax.monitoring``): tracing,
lowering to MLIR and XLA's compile. A program the persistent compilation cache holds is
not compiled, so a second run of the same job shows less. The listener is registered only
inside a phase, so a process that never opens one is unchanged.
"""

from __future__ import annotations

import contextlib
import time

COMPILE_EVENTS = (
    "/jax/core/compile/jaxpr_trace_duration",
    "/jax/core/compile/jaxpr_to_mlir_module_duration",
    "/jax/core/compile/backend_compile_duration",
)


class Phases:
    """Phases of one job in the order they ran; a phase opened twice (a resumed loop) adds up."""

    def __init__(self):
        self.rows: list[dict] = []
        self._compile = 0.0
        self._open = None

    def _listen(self, event: str, duration_secs: float, **_kw) -> None:
        if event in COMPILE_EVENTS:
            self._compile += duration_secs

    @contextlib.contextmanager
    def __call__(self, name: str):
        import jax.monitoring

        if self._open:
            raise RuntimeError(f"Phases: {name!r} opened inside {self._open!r}; phases do not nest")
        self._open = name
        jax.monitoring.register_event_duration_secs_listener(self._listen)
        c0, t0 = self._compile, time.perf_counter()
        try:
            yield
        finally:
            jax.monitoring.unregister_event_duration_listener(self._listen)
            self._open = None
            row = next((r for r in self.rows if r["phase"] == name), None)
            if row is None:
                row = dict(phase=name, wall_s=0.0, compile_s=0.0)
                self.rows.append(row)
            row["wall_s"] = round(row["wall_s"] + time.perf_counter() - t0, 2)
            row["compile_s"] = round(row["compile_s"] + self._compile - c0, 2)

    def line(self) -> str:
        """The phases in one line: wall time (of it compiling) each, and the total."""
        return line(self.rows)


def line(rows: list[dict]) -> str:
    """``Phases.rows`` in one line: wall time (of it compiling) each, and the total."""
    total = sum(r["wall_s"] for r in rows)
    comp = sum(r["compile_s"] for r in rows)
    each = ", ".join(f"{r['phase']} {r['wall_s']:.0f} s ({r['compile_s']:.0f})" for r in rows)
    return f"time by phase [s] (of it compiling): {each}; total {total:.0f} s ({comp:.0f})"


__all__ = ["COMPILE_EVENTS", "Phases", "line"]
