"""The thresholds of the rest test, shared by the aligner's levelling
(:mod:`strapnav.ekf.align`) and the zero-rate updates (:mod:`strapnav.ekf.aiding.zaru`):
a vehicle at rest turns slower than ``STILL_RATE`` over each stretch of a window, the
norm of its specific force varies by less than ``STILL_ACCEL_STD``, and it moves slower
than ``STILL_SPEED``; and the IMU half of the aligner's test over a window
(:data:`imu_window_static`: compiled, with :func:`imu_window_static_reference` in
numpy as its reference)."""

from __future__ import annotations

import math

import numpy as np

from ._jit import HAVE_NUMBA, jit

#: horizontal speed at rest, at most [m/s] (the aligner: every GPS fix of the window; the
#: zero-rate updates: the filter's speed)
STILL_SPEED = 0.5
#: mean rate of each stretch of a window at rest, at most [rad/s]
STILL_RATE = 0.05
#: 1-sigma of the specific force's norm over a window at rest, at most [m/s^2]
STILL_ACCEL_STD = 0.5


def imu_window_static_reference(accel: np.ndarray, gyro: np.ndarray, blocks: int, rate_max: float,
                                rate_sample_max: float, accel_std_max: float) -> bool:
    """The IMU half of the aligner's rest test over one window (``(n, 3)`` specific force
    [m/s^2] and rate [rad/s], oldest first), in numpy: the 1-sigma of the specific
    force's norm under ``accel_std_max``, and the mean rate of each of ``blocks`` equal
    stretches ending at the newest sample (the oldest ``n mod blocks`` samples left out)
    under ``rate_max``; with fewer samples than blocks, every sample's rate under
    ``rate_sample_max``. NaN anywhere is not at rest."""
    if accel.shape[0] == 0 or gyro.shape[0] == 0:
        return False
    norms = np.linalg.norm(accel, axis=1)
    n = gyro.shape[0] // blocks * blocks
    if n:
        means, top = gyro[gyro.shape[0] - n:].reshape(blocks, -1, 3).mean(axis=1), rate_max
    else:
        means, top = gyro, rate_sample_max
    return bool(np.std(norms) < accel_std_max and np.max(np.linalg.norm(means, axis=1)) < top)


@jit
def _imu_window_static_compiled(accel: np.ndarray, gyro: np.ndarray, blocks: int, rate_max: float,
                                rate_sample_max: float, accel_std_max: float) -> bool:
    """:func:`imu_window_static_reference` in loops, for numba (the aligner calls it at
    every IMU sample until the filter starts; the numpy version costs about 50 us a call
    on a 200-sample window, most of the aligner's time)."""
    n = accel.shape[0]
    m = gyro.shape[0]
    if n == 0 or m == 0:
        return False
    norms = np.empty(n)
    s = 0.0
    for i in range(n):
        v = math.sqrt(accel[i, 0] * accel[i, 0] + accel[i, 1] * accel[i, 1] + accel[i, 2] * accel[i, 2])
        norms[i] = v
        s += v
    mean = s / n
    ss = 0.0
    for i in range(n):
        d = norms[i] - mean
        ss += d * d
    if not math.sqrt(ss / n) < accel_std_max:
        return False
    used = m // blocks * blocks
    if used == 0:
        for i in range(m):
            if not math.sqrt(gyro[i, 0] * gyro[i, 0] + gyro[i, 1] * gyro[i, 1] + gyro[i, 2] * gyro[i, 2]) < rate_sample_max:
                return False
        return True
    k = used // blocks
    start = m - used
    for b in range(blocks):
        sx = 0.0
        sy = 0.0
        sz = 0.0
        for i in range(start + b * k, start + (b + 1) * k):
            sx += gyro[i, 0]
            sy += gyro[i, 1]
            sz += gyro[i, 2]
        sx /= k
        sy /= k
        sz /= k
        if not math.sqrt(sx * sx + sy * sy + sz * sz) < rate_max:
            return False
    return True


#: the rest test's IMU half as the aligner runs it: compiled where numba is, else numpy
imu_window_static = _imu_window_static_compiled if HAVE_NUMBA else imu_window_static_reference
