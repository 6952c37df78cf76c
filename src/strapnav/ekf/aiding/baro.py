"""Barometric altitude -- everything about when and how it is fused.

* **Events.** Every finite pressure altitude.
* **When.** At most ``baro.max_rate_hz``.
* **Model.** Height h (eq. 2.27: h = -down) plus the baro offset state (pressure
  altitude minus the GPS height reference), which the filter estimates; sigma
  ``baro.sigma``. The first sample initialises the offset (and its covariance from the
  height's).
* **Gate.** Chi-square at ``baro.gate``.
"""

from __future__ import annotations

import numpy as np

from ...sensors import BaroSamples
from .._jit import jit
from ..events import Events
from ..packing import P_BARO_PERIOD, P_BARO_SIGMA, P_GATE_BARO, P_USE_BARO
from ..state import (
    A_BARO_VALID,
    A_LAST_BARO,
    A_LAST_BARO_OK,
    E_BB,
    E_D,
    I_BB,
    I_H,
    K_BARO,
    M_MAX,
    N_ERROR,
)


def events(baro: BaroSamples | None) -> Events:
    if baro is None or len(baro) == 0:
        return Events.empty()
    return events_from(baro.t_us, baro.alt_m)


def events_at(t_us: int, alt_m: float) -> Events:
    """The event of one streamed sample (empty if not finite)."""
    return events_from(np.array([t_us], np.int64), np.array([alt_m], np.float64))


def events_from(t_us: np.ndarray, alt_m: np.ndarray) -> Events:
    """Every finite pressure altitude."""
    n = t_us.shape[0]
    z = np.zeros((n, 3))
    z[:, 0] = alt_m
    return Events(np.full(n, K_BARO, np.int64), t_us, z, np.zeros((n, 3)),
                  np.ones(n, np.int64)).select(np.isfinite(alt_m))


@jit
def height_model(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Predicted baro altitude and its Jacobian: h changes by -dD, the offset adds."""
    z = np.zeros(M_MAX)
    h = np.zeros((M_MAX, N_ERROR))
    z[0] = x[I_H] + x[I_BB]
    h[0, E_D] = -1.0
    h[0, E_BB] = 1.0
    return z, h


@jit
def due(t_s: float, aux: np.ndarray, p: np.ndarray) -> bool:
    return p[P_USE_BARO] != 0.0 and t_s - aux[A_LAST_BARO] >= p[P_BARO_PERIOD] - 1e-9


@jit
def mark(t_s: float, aux: np.ndarray) -> None:
    aux[A_LAST_BARO] = t_s


@jit
def measure(
    x: np.ndarray, P: np.ndarray, x_eval: np.ndarray, z_in: np.ndarray, r_in: np.ndarray,
    dim: int, t_s: float, aux: np.ndarray, p: np.ndarray, ref_e: np.ndarray, c_ref: np.ndarray
) -> tuple[bool, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float, int]:
    if aux[A_BARO_VALID] == 0.0:
        # offset = baro - h; its error equals the height error (dD) plus baro noise
        x[I_BB] = z_in[0] - x[I_H]
        x_eval[I_BB] = x[I_BB]
        for j in range(N_ERROR):
            P[E_BB, j] = P[E_D, j]
            P[j, E_BB] = P[j, E_D]
        P[E_BB, E_BB] = P[E_D, E_D] + p[P_BARO_SIGMA] ** 2
        aux[A_BARO_VALID] = 1.0
    z = np.zeros(M_MAX)
    R = np.zeros((M_MAX, M_MAX))
    z[0] = z_in[0]
    zp, H = height_model(x_eval)
    R[0, 0] = p[P_BARO_SIGMA] ** 2
    return True, z, zp, H, R, p[P_GATE_BARO], 1


@jit
def after(
    accepted: bool, x: np.ndarray, P: np.ndarray, z: np.ndarray, z_in: np.ndarray, r_in: np.ndarray,
    dim: int, t_s: float, aux: np.ndarray, p: np.ndarray, ref_e: np.ndarray, c_ref: np.ndarray,
) -> bool:
    mark(t_s, aux)
    if accepted:
        aux[A_LAST_BARO_OK] = t_s
    return False
