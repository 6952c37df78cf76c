"""Zero angular rate update (ZARU) -- everything about when and how it is fused.

At rest the gyro measures its bias plus the earth's rate, so a stationary vehicle
shows the gyro bias directly, on all three axes (Groves, *Principles of GNSS,
Inertial, and Multisensor Integrated Navigation Systems*, 2nd ed., 2013, sec. 15.3.3).
The aligner starts the filter after its first levelling window (1 s): before this
source, the gyro-z bias then kept its power-on 1-sigma ``init.gyro_bias_sigma`` (10
mrad/s) through every second on the ground, because a heading fused at 0.5 rad tells
nothing about it. The shared real copter logs took off with 7-10 mrad/s, and 3-axis
magnetometer fusion then moved the gyro-z bias by several mrad/s in the first turn,
turning the yaw with a compass deviation instead of following the gyro.

**Events** (:func:`events`, :class:`Windows`): the IMU samples are cut into windows
of ``imu.zaru_window_s`` on a grid from the first sample (:mod:`.windows`). A window is at rest when it
holds at least :data:`MIN_SAMPLES` samples, the norm of its specific force varies by
less than ``STILL_ACCEL_STD`` (1-sigma) and the mean rate of each of its
:data:`BLOCKS` stretches is under ``STILL_RATE`` (the aligner's thresholds,
:mod:`strapnav.ekf.rest`; the aligner tests 20 stretches). Its event is the mean body rate, with the
variance of that mean per axis (the samples' variance over their count), stamped with
the first sample of the next window, the one that closes it.

**Fusion**: ``z = mean rate``, ``h(x) = b_g + C_b/n w_ie^n`` (the earth rate in body
axes when ``earth_rate`` is on; its derivative by the attitude, 7e-5 rad/s per rad, is
left out of H), ``R = diag(var / n) + imu.zaru_sigma^2`` (the floor covers rocking
and vibration on the ground, which are not white), chi-square gated (3 dof,
``imu.zaru_gate``).

**When**: only before the vehicle has moved (the filter's speed once above
``mag.takeoff_speed``, latched in ``aux[A_MOVED]`` by the IMU step) and while its speed
is under ``STILL_SPEED``: a hovering multirotor passes the IMU test, and its
real rates would go into the bias. A violent IMU step (a crash) drops the latch, so a
vehicle at rest after it is used again. Off for sparse (telemetry-rate) IMU logs and
with ``imu.zaru = false``.
"""

from __future__ import annotations

import numpy as np

from ...params import FilterParams
from ...sensors import ImuSamples
from .._jit import jit
from ..events import Events
from ..model import nav_rotation_rate_body
from ..packing import P_EARTH_RATE, P_GATE_ZARU, P_USE_ZARU, P_ZARU_SIGMA
from ..rest import STILL_ACCEL_STD, STILL_RATE, STILL_SPEED
from ..state import A_MOVED, A_ZARU_FUSED, E_BG0, I_BG0, I_VD, I_VE, I_VN, K_ZARU
from . import windows
from .record import blank

#: fewest IMU samples in a window for it to count
MIN_SAMPLES = 10
#: stretches of a window whose mean rates are tested (each under the aligner's
#: STILL_RATE; the norm of the specific force within STILL_ACCEL_STD; the filter's speed
#: under STILL_SPEED: :mod:`strapnav.ekf.rest`)
BLOCKS = 5


def window_events(gyro: np.ndarray, accel: np.ndarray, starts: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                                  np.ndarray]:
    """(at rest, mean rate, variance of the mean per axis) of the windows of ``gyro`` /
    ``accel`` that begin at ``starts`` (each runs to the next start, the last to the end).

    Sums per window with ``np.add.reduceat``, which reduces each segment on its own: a
    live stream that calls this on one window's samples gets the same bits as replay
    calling it on the whole log."""
    g = np.asarray(gyro, dtype=np.float64)
    a = np.asarray(accel, dtype=np.float64)
    starts = np.asarray(starts, dtype=np.int64)
    total = g.shape[0]
    ends = np.append(starts[1:], total)
    n = ends - starts
    k = starts.shape[0]
    rest = n >= MIN_SAMPLES
    mean = np.zeros((k, 3))
    var = np.zeros((k, 3))
    if not rest.any():
        return rest, mean, var
    norms = np.sqrt(np.einsum("ij,ij->i", a, a))
    nf = n.astype(np.float64)
    s_n = np.add.reduceat(norms, starts)
    s_n2 = np.add.reduceat(norms * norms, starts)
    var_n = np.maximum(s_n2 / nf - (s_n / nf) ** 2, 0.0)
    mean, var, finite = windows.moments(g, starts, n)
    finite &= np.isfinite(s_n2)
    rest &= finite & (var_n < STILL_ACCEL_STD**2)
    # the mean rate of each of the last BLOCKS * (n // BLOCKS) samples' BLOCKS stretches,
    # for every candidate window in one reduceat: per window its BLOCKS edges and then
    # its end (the end's own "segment" is discarded; it stops the last stretch there)
    cand = np.flatnonzero(rest)
    if cand.size:
        length = n[cand] // BLOCKS  # samples per stretch (>= 2: n >= MIN_SAMPLES)
        b0 = ends[cand] - length * BLOCKS
        idx = np.empty((cand.size, BLOCKS + 1), dtype=np.int64)
        idx[:, :BLOCKS] = b0[:, None] + np.arange(BLOCKS) * length[:, None]
        idx[:, BLOCKS] = ends[cand]
        flat = idx.ravel()
        if flat[-1] == total:  # the last window runs to the end of the arrays
            flat = flat[:-1]
        sums = np.add.reduceat(g, flat, axis=0)
        stretch = np.arange(cand.size)[:, None] * (BLOCKS + 1) + np.arange(BLOCKS)  # not the ends' rows
        blocks = sums[stretch] / length[:, None, None]
        fast = np.max(np.einsum("ijk,ijk->ij", blocks, blocks), axis=1) >= STILL_RATE**2
        rest[cand[fast]] = False
    return rest, mean, var


def window_event(gyro: np.ndarray, accel: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """(mean rate, variance of the mean per axis) of one window's samples, or None when
    the window is not at rest (:func:`window_events` for a single window)."""
    rest, mean, var = window_events(gyro, accel, np.zeros(1, dtype=np.int64))
    return (mean[0], var[0]) if rest[0] else None


class Windows(windows.Windows):
    """The streaming builder (:class:`strapnav.ekf.aiding.windows.Windows`): a closed
    window at rest comes back as its event (:func:`window_event`)."""

    def __init__(self, window_s: float) -> None:
        super().__init__(window_s, _close)


def _close(gyro: np.ndarray, accel: np.ndarray, t_us: int) -> Events | None:
    ev = window_event(gyro, accel)
    return None if ev is None else windows.one(K_ZARU, t_us, ev[0], ev[1], 3)


def events(imu: ImuSamples, params: FilterParams) -> Events:
    """The rest windows of a whole log (:class:`Windows`' events, from its arrays)."""
    n = len(imu)
    if not params.imu.zaru_active or n == 0:
        return Events.empty()
    t = np.asarray(imu.t_us, dtype=np.int64)
    starts, closes = windows.grid(t, params.imu.zaru_window_s)
    if closes.size == 0:
        return Events.empty()
    rest, mean, var = window_events(imu.gyro[: closes[-1]], imu.accel[: closes[-1]], starts)
    ts = t[closes[rest]]
    m = ts.shape[0]
    return Events(np.full(m, K_ZARU, np.int64), ts, mean[rest], var[rest], np.full(m, 3, np.int64), ts.copy())


@jit
def due(t_s: float, aux: np.ndarray, p: np.ndarray) -> bool:
    """Switched on and the vehicle has not moved yet (``aux[A_MOVED]``)."""
    return p[P_USE_ZARU] != 0.0 and aux[A_MOVED] == 0.0


@jit
def measure(
    x: np.ndarray, P: np.ndarray, x_eval: np.ndarray, z_in: np.ndarray, r_in: np.ndarray,
    dim: int, t_s: float, aux: np.ndarray, p: np.ndarray, ref_e: np.ndarray, c_ref: np.ndarray
) -> tuple[bool, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float, int]:
    z, zp, H, R = blank()
    if x[I_VN] ** 2 + x[I_VE] ** 2 + x[I_VD] ** 2 >= STILL_SPEED**2:
        return False, z, zp, H, R, 0.0, 0
    w_b = nav_rotation_rate_body(x) if p[P_EARTH_RATE] != 0.0 else np.zeros(3)
    floor = p[P_ZARU_SIGMA] ** 2
    for i in range(3):
        z[i] = z_in[i]
        zp[i] = x[I_BG0 + i] + w_b[i]
        H[i, E_BG0 + i] = 1.0
        R[i, i] = r_in[i] + floor
    return True, z, zp, H, R, p[P_GATE_ZARU], 3


@jit
def after(
    accepted: bool, x: np.ndarray, P: np.ndarray, z: np.ndarray, z_in: np.ndarray, r_in: np.ndarray,
    dim: int, t_s: float, aux: np.ndarray, p: np.ndarray, ref_e: np.ndarray, c_ref: np.ndarray,
) -> bool:
    """An accepted update makes the gyro bias a rest measurement (``aux[A_ZARU_FUSED]``),
    which the first motion widens (:func:`strapnav.ekf.step.takeoff`)."""
    if accepted:
        aux[A_ZARU_FUSED] = 1.0
    return False
