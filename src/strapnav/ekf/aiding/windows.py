"""IMU windows on a fixed grid, shared by the sources that fuse a window's mean (zero
rate at rest, :mod:`.zaru`; zero side force, :mod:`.side`).

A log's IMU samples are cut into windows of a fixed length on a grid from the first
sample. A window's event is stamped with the first sample of the next window, the one
that closes it: a live stream knows a window is over only then, and replay uses the
same stamp, so both fuse it at the same step. The sums are taken per window with
``np.add.reduceat``, which reduces each segment on its own, so a live stream that
reduces one window's samples gets the same bits as replay reducing the whole log.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ..events import Events

#: (gyro, accel, stamp) of one closed window's samples -> its event, or None
CloseFn = Callable[[np.ndarray, np.ndarray, int], "Events | None"]


def grid(t_us: np.ndarray, window_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(starts, closes) of the closed windows of a whole log: the index of each window's
    first sample and of the sample that closes it (the last, open window is left out)."""
    t = np.asarray(t_us, dtype=np.int64)
    if t.shape[0] == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    w = int(round(window_s * 1e6))
    k = (t - t[0]) // w
    closes = np.flatnonzero(np.diff(k)) + 1  # first sample of each later window
    starts = np.concatenate([[0], closes[:-1]]).astype(np.int64) if closes.size else closes
    return starts, closes


def moments(values: np.ndarray, starts: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mean, variance of that mean, finite) per window of ``values`` ((N,) or (N, 3))
    beginning at ``starts`` with ``n`` samples each: the samples' variance over their
    count, as the windows' events carry it; ``finite``: no NaN or infinity in the
    window's sums (per window, over all axes)."""
    v = np.asarray(values, dtype=np.float64)
    nf = np.maximum(n, 1).astype(np.float64).reshape(-1, *([1] * (v.ndim - 1)))
    s1 = np.add.reduceat(v, starts, axis=0)
    s2 = np.add.reduceat(v * v, starts, axis=0)
    mean = s1 / nf
    var = np.maximum(s2 / nf - mean * mean, 0.0) / nf
    ok = np.isfinite(s1) & np.isfinite(s2)
    return mean, var, ok.reshape(ok.shape[0], -1).all(axis=1)


def one(kind: int, t_us: int, z: np.ndarray, r: np.ndarray, dim: int) -> Events:
    """A single event (z, r: 3-vectors) stamped ``t_us`` (valid and available then)."""
    t = np.array([t_us], np.int64)
    return Events(np.array([kind], np.int64), t, np.asarray(z, np.float64).reshape(1, 3),
                  np.asarray(r, np.float64).reshape(1, 3), np.array([dim], np.int64), t.copy())


class Windows:
    """The streaming builder: push IMU samples one by one; a closed window comes back as
    ``close``'s event (stamped with the closing sample), or None."""

    def __init__(self, window_s: float, close: CloseFn) -> None:
        self.window_us = int(round(window_s * 1e6))
        self.close = close
        self.t0: int | None = None
        self.index = -1
        self.gyro: list[np.ndarray] = []
        self.accel: list[np.ndarray] = []

    def push(self, t_us: int, gyro: np.ndarray, accel: np.ndarray) -> Events | None:
        """Add one sample (float64 3-vectors, kept by reference); the event of the window
        it closes, if any (the common case costs no allocation: this runs for every
        streamed IMU sample)."""
        if self.t0 is None:
            self.t0 = t_us
        k = (t_us - self.t0) // self.window_us
        out = None
        if k != self.index:
            if self.gyro:
                out = self.close(np.array(self.gyro), np.array(self.accel), t_us)
            self.index, self.gyro, self.accel = k, [], []
        self.gyro.append(gyro)
        self.accel.append(accel)
        return out

    def state(self) -> tuple:
        """What :meth:`set_state` needs to resume from here (the sample lists are only
        appended to, or replaced at a new window, so their lengths suffice)."""
        return self.t0, self.index, self.gyro, self.accel, len(self.gyro)

    def set_state(self, s: tuple) -> None:
        self.t0, self.index, self.gyro, self.accel, n = s
        del self.gyro[n:]
        del self.accel[n:]
