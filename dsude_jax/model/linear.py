"""Linear error dynamics of one DSUDE channel (docs/model.md section 5), in numpy.

Error coordinates ``e = (s1, f1~, y2, s2, f2~, y3, s3, fa~)`` with
``f~ = f - f_hat``, ``y2 = x2z - x2d``, ``y3 = xiz - xid``. The ``y2'/Ts2``
term in ``y3'`` is the coupling that the paper's block (33) omits.

Used here to size the integration step (the fastest mode sets the stiffness);
the stability module builds its verdicts on the closed loop's own Jacobian.
"""

from __future__ import annotations

import numpy as np


def error_matrix(k1, Tf1, Ts2, k2, Tf2, Ts3, k3, Tfa, Ta) -> np.ndarray:
    """The 8 x 8 matrix A of ``e' = A e + (disturbance derivatives)``; broadcasts, (..., 8, 8)."""
    args = np.broadcast_arrays(*(np.asarray(x, np.float64) for x in (k1, Tf1, Ts2, k2, Tf2, Ts3, k3, Tfa, Ta)))
    k1, Tf1, Ts2, k2, Tf2, Ts3, k3, Tfa, Ta = args
    m1 = k1 + 1.0 / Tf1
    m2 = k2 + 1.0 / Tf2
    A = np.zeros(k1.shape + (8, 8))
    # s1' = -k1 s1 - f1~ + y2 + s2
    A[..., 0, 0], A[..., 0, 1], A[..., 0, 2], A[..., 0, 3] = -k1, -1.0, 1.0, 1.0
    # f1~' = (-f1~ + y2 + s2) / Tf1
    A[..., 1, 1], A[..., 1, 2], A[..., 1, 3] = -1.0 / Tf1, 1.0 / Tf1, 1.0 / Tf1
    # y2' = -k1^2 s1 - m1 f1~ + (m1 - 1/Ts2) y2 + m1 s2
    A[..., 2, 0], A[..., 2, 1], A[..., 2, 2], A[..., 2, 3] = -(k1**2), -m1, m1 - 1.0 / Ts2, m1
    # s2' = -k2 s2 - f2~ + y3 + s3
    A[..., 3, 3], A[..., 3, 4], A[..., 3, 5], A[..., 3, 6] = -k2, -1.0, 1.0, 1.0
    # f2~' = (-f2~ + y3 + s3) / Tf2
    A[..., 4, 4], A[..., 4, 5], A[..., 4, 6] = -1.0 / Tf2, 1.0 / Tf2, 1.0 / Tf2
    # y3' = y2'/Ts2 - k2^2 s2 - m2 f2~ + (m2 - 1/Ts3) y3 + m2 s3
    A[..., 5, :] = A[..., 2, :] / Ts2[..., None]
    A[..., 5, 3] += -(k2**2)
    A[..., 5, 4] += -m2
    A[..., 5, 5] += m2 - 1.0 / Ts3
    A[..., 5, 6] += m2
    # s3' = -k3 s3 - fa~/Ta ;  fa~' = -fa~/Tfa
    A[..., 6, 6], A[..., 6, 7] = -k3, -1.0 / Ta
    A[..., 7, 7] = -1.0 / Tfa
    return A


def fastest_rate(gains, Ta) -> np.ndarray:
    """Largest |eigenvalue| of the error dynamics per channel, including the actuator pole 1/Ta.

    ``gains`` is a DSUDEGains of (3,) or (B, 3) arrays; returns (3,) or (B, 3) [1/s].
    """
    A = error_matrix(*gains, Ta)
    lam = np.abs(np.linalg.eigvals(A)).max(axis=-1)
    return np.maximum(lam, 1.0 / np.asarray(Ta, np.float64))
