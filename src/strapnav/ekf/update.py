"""The gated error-state Kalman update (Joseph form) every aiding source goes through."""

from __future__ import annotations

import numpy as np

from ._jit import jit, jit_inline
from .model import boxplus
from .state import E_PITCH, E_ROLL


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
def _times_ht(A: np.ndarray, H: np.ndarray) -> np.ndarray:
    """A @ H^T for an N_ERROR x N_ERROR ``A`` and a sparse (m, N_ERROR) ``H``, over H's
    non-zeros only."""
    m = H.shape[0]
    n = A.shape[0]
    out = np.zeros((n, m))
    for a in range(m):
        for k in range(n):
            hk = H[a, k]
            if hk != 0.0:
                for i in range(n):
                    out[i, a] += A[i, k] * hk
    return out


@jit
def _times_small(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """(n, m) @ (m, m) written out: m <= 3, where loops beat a BLAS call."""
    m = B.shape[0]
    out = np.zeros((A.shape[0], m))
    for i in range(A.shape[0]):
        for a in range(m):
            v = 0.0
            for b in range(m):
                v += A[i, b] * B[b, a]
            out[i, a] = v
    return out


@jit
def kalman_update(
    x: np.ndarray, P: np.ndarray, y: np.ndarray, H: np.ndarray, R: np.ndarray, gate: float,
    hold_tilt: bool = False,
) -> tuple[float, bool, np.ndarray, np.ndarray]:
    """Chi-square-gated EKF update in error-state form.

    ``y`` (m,), ``H`` (m, N_ERROR), ``R`` (m,m). Returns (NIS, accepted, S, K). When
    accepted, ``x`` receives dx = K y through :func:`strapnav.ekf.model.boxplus` and
    ``P`` the Joseph form (I - K H) P (I - K H)^T + K R K^T, symmetrised.

    ``hold_tilt``: roll and pitch are "consider" states of this update (Schmidt): their
    gain rows are zero, so the measurement does not move them, while H still carries
    their uncertainty into S. The Joseph form is the exact covariance for any gain, so
    P stays consistent.
    """
    n = P.shape[0]
    m = y.shape[0]
    PHt = _times_ht(P, H)
    S = np.empty((m, m))
    for a in range(m):
        for b in range(m):
            v = R[a, b]
            for k in range(n):
                v += H[a, k] * PHt[k, b]
            S[a, b] = v
    S = 0.5 * (S + S.T)
    Si = inv_small(S)
    nis = quad_form(y, Si)
    K = _times_small(PHt, Si)
    if not (nis <= gate):  # also rejects NaN
        return nis, False, S, K
    if hold_tilt:
        for a in range(m):
            K[E_ROLL, a] = 0.0
            K[E_PITCH, a] = 0.0
    dx = np.zeros(n)
    for i in range(n):
        v = 0.0
        for a in range(m):
            v += K[i, a] * y[a]
        dx[i] = v
    boxplus(x, dx)
    # Joseph form (I - K H) P (I - K H)^T + K R K^T, in one O(n^2 m) pass. With
    # M = P - K H P (H P = (P H^T)^T, P symmetric) it is M - (M H^T) K^T + K R K^T, and
    # M H^T = P H^T - K (S - R), so entry (i, j) is P_ij - sum_a K_ia (P H^T)_ja + G_ia K_ja
    # with G = P H^T - K S: zero for the exact gain P H^T S^-1, so G carries what
    # rounding in K leaves (what the Joseph form guards against).
    # (the sums run over a in the same order as written above; the loops are arranged
    # so that the innermost one runs along a row of P, with K and P H^T transposed)
    G = np.empty((n, m))
    Kt = np.empty((m, n))
    PHtt = np.empty((m, n))
    for i in range(n):
        for a in range(m):
            v = PHt[i, a]
            for b in range(m):
                v -= K[i, b] * S[b, a]
            G[i, a] = v
            Kt[a, i] = K[i, a]
            PHtt[a, i] = PHt[i, a]
    for i in range(n):
        for a in range(m):
            kia, gia = K[i, a], G[i, a]
            for j in range(i, n):
                P[i, j] -= kia * PHtt[a, j] + gia * Kt[a, j]
    for i in range(n):
        for j in range(i):
            P[i, j] = P[j, i]
    return nis, True, S, K


