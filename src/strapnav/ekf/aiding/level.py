"""Level prior (sparse IMU logs only) -- everything about when and how it is fused.

Below ``imu.min_strapdown_rate_hz`` the specific force is not integrated; a weak prior
that the vehicle is roughly level, from the direction of each sample's specific force
(quasi-static levelling, :func:`strapnav.frames.level_from_specific_force`), bounds
roll and pitch. Sigma :data:`LEVEL_SIGMA`, never gated.
"""

from __future__ import annotations

import numpy as np

from ...params import FilterParams
from .._jit import jit
from ..events import Events
from ..model import angle_first_residual
from ..state import (
    E_PITCH,
    E_ROLL,
    I_PITCH,
    I_ROLL,
    K_LEVEL,
)
from .record import blank

#: 1-sigma of the level prior [rad]
LEVEL_SIGMA = 0.3


def events(t_us: np.ndarray, accel: np.ndarray, params: FilterParams) -> Events:
    """Roll/pitch from each IMU sample's specific force (only when the log is sparse)."""
    from ...frames import level_from_specific_force

    n = t_us.shape[0]
    if not params.imu.sparse or n == 0:
        return Events.empty()
    accel = np.asarray(accel, dtype=np.float64).reshape(n, 3)
    z = np.zeros((n, 3))
    z[:, :2] = level_from_specific_force(accel)
    ok = np.linalg.norm(accel, axis=1) > 1.0
    return Events(np.full(n, K_LEVEL, np.int64), np.asarray(t_us, dtype=np.int64), z, np.zeros((n, 3)),
                  np.full(n, 2, np.int64)).select(ok)


@jit
def due(t_s: float, aux: np.ndarray, p: np.ndarray) -> bool:
    return True


@jit
def measure(
    x: np.ndarray, P: np.ndarray, x_eval: np.ndarray, z_in: np.ndarray, r_in: np.ndarray,
    dim: int, t_s: float, aux: np.ndarray, p: np.ndarray, ref_e: np.ndarray, c_ref: np.ndarray
) -> tuple[bool, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float, int]:
    z, zp, H, R = blank()
    z[0], z[1] = z_in[0], z_in[1]
    zp[0], zp[1] = x_eval[I_ROLL], x_eval[I_PITCH]
    H[0, E_ROLL] = 1.0
    H[1, E_PITCH] = 1.0
    R[0, 0] = R[1, 1] = LEVEL_SIGMA**2
    return True, z, zp, H, R, 1e12, 2


#: the innovation: its first component is an angle
residual = angle_first_residual
