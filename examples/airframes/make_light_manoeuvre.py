#!/usr/bin/env python3
"""Writes light_manoeuvre.csv, light_delay.toml's reference: a roll doublet (1-5 s), a pitch weave
(6-10 s) and a 45 deg yaw turn (8-12 s), smooth (C2) pieces, sampled at 50 Hz over 16 s.

    python examples/airframes/make_light_manoeuvre.py
"""

import os

import numpy as np


def smoothstep(x):
    """0 before 0, 1 after 1, C2 in between (the quintic 6x^5 - 15x^4 + 10x^3)."""
    x = np.clip(x, 0.0, 1.0)
    return x**3 * (10 - 15 * x + 6 * x**2)


def main() -> None:
    t = np.round(np.arange(0.0, 16.0 + 1e-9, 0.02), 6)
    deg = np.pi / 180
    phi = 12 * deg * (smoothstep((t - 1) / 1) - 2 * smoothstep((t - 2.5) / 1) + smoothstep((t - 4) / 1))
    window = smoothstep((t - 6) / 1) * (1 - smoothstep((t - 9) / 1))
    theta = 8 * deg * window * np.sin(2 * np.pi * 0.5 * (t - 6))
    psi = 45 * deg * smoothstep((t - 8) / 4)
    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "light_manoeuvre.csv")
    with open(path, "w") as f:
        f.write("t,phi_d,theta_d,psi_d\n")
        for row in zip(t, phi, theta, psi):
            f.write(",".join(f"{v:.9g}" for v in row) + "\n")
    print(f"wrote {path} ({t.size} rows)")


if __name__ == "__main__":
    main()
