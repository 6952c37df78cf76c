"""The gated error-state Kalman update (Joseph form) every aiding source goes through."""

from __future__ import annotations

import numpy as np

from ._jit import jit, jit_inline
from .model import boxplus
from .state import E_PITCH, E_ROLL, E_YAW


@jit
def inv_small(S: np.ndarray) -> np.ndarray:
    """Inverse of a symmetric 1x1, 2x2 or 3x3 matrix in closed form (NaN if singular)."""
    m = S.shape[0]
    out = np.empty((m, m))
    if m == 1:
        out[0, 0] = 1.0 / S[0, 0]
    elif m == 2:
        d = S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0]
        out[0, 0], out[1, 1] = S[1, 1] / d, S[0, 0] / d
        out[0, 1], out[1, 0] = -S[0, 1] / d, -S[1, 0] / d
    else:
        a, b, c = S[0, 0], S[0, 1], S[0, 2]
        d, e, f = S[1, 0], S[1, 1], S[1, 2]
        g, h, k = S[2, 0], S[2, 1], S[2, 2]
        A, B, C = e * k - f * h, -(d * k - f * g), d * h - e * g
        det = a * A + b * B + c * C
        out[0, 0], out[1, 0], out[2, 0] = A / det, B / det, C / det
        out[0, 1], out[1, 1], out[2, 1] = -(b * k - c * h) / det, (a * k - c * g) / det, -(a * h - b * g) / det
        out[0, 2], out[1, 2], out[2, 2] = (b * f - c * e) / det, -(a * f - c * d) / det, (a * e - b * d) / det
    return out


@jit_inline
def quad_form(y: np.ndarray, A: np.ndarray) -> float:
    """y' A y for a short y (an NIS with A = S^-1), summed row by row."""
    v = 0.0
    for i in range(y.shape[0]):
        for j in range(y.shape[0]):
            v += y[i] * A[i, j] * y[j]
    return v


@jit
def kalman_update(
    x: np.ndarray, P: np.ndarray, y: np.ndarray, H: np.ndarray, R: np.ndarray, gate: float,
    hold_tilt: bool = False, hold_yaw: bool = False,
) -> tuple[float, bool, np.ndarray, np.ndarray]:
    """Chi-square-gated EKF update in error-state form.

    ``y`` (m,), ``H`` (m, N_ERROR), ``R`` (m,m). Returns (NIS, accepted, S, K). When
    accepted, ``x`` receives dx = K y through :func:`strapnav.ekf.model.boxplus` and
    ``P`` the Joseph form (I - K H) P (I - K H)^T + K R K^T, symmetrised.

    ``hold_tilt``: roll and pitch are "consider" states of this update (Schmidt): their
    gain rows are zero, so the measurement does not move them, while H still carries
    their uncertainty into S. The Joseph form is the exact covariance for any gain, so
    P stays consistent. ``hold_yaw``: the yaw likewise.
    """
    n = P.shape[0]
    m = y.shape[0]
    # H P (m x n), over H's non-zeros, a row of P at a time (P symmetric: (P H^T)^T)
    HP = np.zeros((m, n))
    for a in range(m):
        for k in range(n):
            hk = H[a, k]
            if hk != 0.0:
                for j in range(n):
                    HP[a, j] += hk * P[k, j]
    # S = H P H^T + R, symmetrised
    S = np.empty((m, m))
    for a in range(m):
        for b in range(a, m):
            v1, v2 = 0.0, 0.0
            for k in range(n):
                v1 += HP[a, k] * H[b, k]
                v2 += HP[b, k] * H[a, k]
            v = 0.5 * (v1 + v2) + 0.5 * (R[a, b] + R[b, a])
            S[a, b] = v
            S[b, a] = v
    Si = inv_small(S)
    nis = quad_form(y, Si)
    # the gain, transposed: K^T = S^-1 H P (m x n)
    Kt = np.zeros((m, n))
    for a in range(m):
        for b in range(m):
            sab = Si[a, b]
            for j in range(n):
                Kt[a, j] += sab * HP[b, j]
    if not (nis <= gate):  # also rejects NaN
        return nis, False, S, np.ascontiguousarray(Kt.T)
    if hold_tilt:
        for a in range(m):
            Kt[a, E_ROLL] = 0.0
            Kt[a, E_PITCH] = 0.0
    if hold_yaw:
        for a in range(m):
            Kt[a, E_YAW] = 0.0
    dx = np.zeros(n)
    for a in range(m):
        ya = y[a]
        for i in range(n):
            dx[i] += Kt[a, i] * ya
    boxplus(x, dx)
    # Joseph form (I - K H) P (I - K H)^T + K R K^T, in one O(n^2 m) pass. With
    # M = P - K H P it is M - (M H^T) K^T + K R K^T, and M H^T = P H^T - K (S - R), so
    # entry (i, j) is P_ij - sum_a K_ia (H P)_aj + G_ia K_ja with G = P H^T - K S: zero
    # for the exact gain P H^T S^-1, so G carries what rounding in K leaves (what the
    # Joseph form guards against). Everything is held transposed (m x n), so that the
    # innermost loop runs along a row of P.
    Gt = np.empty((m, n))
    for a in range(m):
        for i in range(n):
            v = HP[a, i]
            for b in range(m):
                v -= S[a, b] * Kt[b, i]
            Gt[a, i] = v
    for i in range(n):
        for a in range(m):
            kia, gia = Kt[a, i], Gt[a, i]
            for j in range(i, n):
                P[i, j] -= kia * HP[a, j] + gia * Kt[a, j]
    for i in range(n):
        for j in range(i):
            P[i, j] = P[j, i]
    return nis, True, S, np.ascontiguousarray(Kt.T)
