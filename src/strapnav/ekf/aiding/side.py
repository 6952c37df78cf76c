"""Zero side force of a fixed wing in forward flight -- everything about when and how
it is fused.

A fixed wing flies coordinated: its aerodynamic side force is near zero (no sideslip),
in straight flight and in banked turns alike, so the lateral (body y) specific force
its accelerometer measures is, on average over a second, its y bias alone. This is
the "ball in the middle" of the turn coordinator; PX4 EKF2 and ArduPilot EKF3 fuse the
related synthetic sideslip (beta = 0) on fixed wings for their wind states. strapnav
has no wind states, and the side force does not depend on the wind.

Why it matters: levelled at rest, the lateral bias is taken as roll (roll error
b_y / g), and in straight, level flight a roll error and the lateral bias make the
same horizontal acceleration error, so GPS cannot split them until the first bank.
The simulated fixed wings (b_y 0.09-0.10 m/s^2 on seeds 0 and 4) flew their first
30-45 s of level flight 0.5-0.8 deg off in roll.

**Events** (:func:`events`, :class:`Windows`): windows of ``imu.side_force_window_s``
on the grid of :mod:`.windows`; a window with at least :data:`MIN_SAMPLES` finite
samples gives its mean body-y specific force, with the variance of that mean (the
samples' variance over their count).

**Fusion**: ``z = mean f_y``, ``h(x) = b_y`` (``H`` = 1 on the y accelerometer bias),
``R = var / n + imu.side_force_sigma^2`` (sideslip in gusts, uncoordinated turns),
chi-square gated (1 dof, ``imu.side_force_gate``).

**When**: only on fixed wings (``imu.fixed_wing``, from the log's vehicle type:
:func:`strapnav.pipeline.profile.fixed_wing`), not for sparse IMU logs, and only while
the filter's horizontal speed is at least ``imu.side_force_min_speed`` (a plane
taxiing through a turn on its wheels has a side force).
"""

from __future__ import annotations

import numpy as np

from ...params import FilterParams
from ...sensors import ImuSamples
from .._jit import jit
from ..events import Events
from ..packing import P_GATE_SIDE, P_SIDE_MIN_SPEED, P_SIDE_SIGMA, P_USE_SIDE
from ..state import E_BAY, I_BAY, I_VE, I_VN, K_SIDE
from . import windows
from .record import blank

#: fewest IMU samples in a window for it to count
MIN_SAMPLES = 10


def window_events(accel: np.ndarray, starts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(usable, mean lateral specific force, variance of that mean) of the windows of
    ``accel`` that begin at ``starts`` (each runs to the next start, the last to the end)."""
    a = np.asarray(accel, dtype=np.float64)[:, 1]
    starts = np.asarray(starts, dtype=np.int64)
    n = np.append(starts[1:], a.shape[0]) - starts
    if not starts.size:
        return np.zeros(0, np.bool_), np.zeros(0), np.zeros(0)
    mean, var, finite = windows.moments(a, starts, n)
    return (n >= MIN_SAMPLES) & finite, mean, var


def _close(gyro: np.ndarray, accel: np.ndarray, t_us: int) -> Events | None:
    ok, mean, var = window_events(accel, np.zeros(1, dtype=np.int64))
    if not ok[0]:
        return None
    return windows.one(K_SIDE, t_us, np.array([mean[0], 0.0, 0.0]), np.array([var[0], 0.0, 0.0]), 1)


class Windows(windows.Windows):
    """The streaming builder (:class:`strapnav.ekf.aiding.windows.Windows`) of this source."""

    def __init__(self, window_s: float) -> None:
        super().__init__(window_s, _close)


def events(imu: ImuSamples, params: FilterParams) -> Events:
    """The side-force windows of a whole log (:class:`Windows`' events, from its arrays)."""
    if not params.imu.side_force_active or len(imu) == 0:
        return Events.empty()
    t = np.asarray(imu.t_us, dtype=np.int64)
    starts, closes = windows.grid(t, params.imu.side_force_window_s)
    if closes.size == 0:
        return Events.empty()
    ok, mean, var = window_events(imu.accel[: closes[-1]], starts)
    ts = t[closes[ok]]
    m = ts.shape[0]
    z = np.zeros((m, 3))
    r = np.zeros((m, 3))
    z[:, 0], r[:, 0] = mean[ok], var[ok]
    return Events(np.full(m, K_SIDE, np.int64), ts, z, r, np.ones(m, np.int64), ts.copy())


@jit
def due(t_s: float, aux: np.ndarray, p: np.ndarray) -> bool:
    return p[P_USE_SIDE] != 0.0


@jit
def measure(
    x: np.ndarray, P: np.ndarray, x_eval: np.ndarray, z_in: np.ndarray, r_in: np.ndarray,
    dim: int, t_s: float, aux: np.ndarray, p: np.ndarray, ref_e: np.ndarray, c_ref: np.ndarray
) -> tuple[bool, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float, int]:
    z, zp, H, R = blank()
    if x[I_VN] ** 2 + x[I_VE] ** 2 < p[P_SIDE_MIN_SPEED] ** 2:
        return False, z, zp, H, R, 0.0, 0
    z[0] = z_in[0]
    zp[0] = x[I_BAY]
    H[0, E_BAY] = 1.0
    R[0, 0] = r_in[0] + p[P_SIDE_SIGMA] ** 2
    return True, z, zp, H, R, p[P_GATE_SIDE], 1
