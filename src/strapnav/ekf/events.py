"""The filter's inputs: IMU increments, the NED origin, and measurement events.

* IMU samples -> per-step increments (interval length, mean rate, mean specific force).
* :class:`Origin`: the takeoff origin of the local NED frame.
* :class:`Events`: measurement rows of every aiding source (built by the source's own
  module in :mod:`strapnav.ekf.aiding`), in the one processing order of
  :data:`EVENT_ORDER`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..earth import C_n_e, geodetic_to_ecef
from ..sensors import ImuSamples
from .state import I_LAT, I_LON

#: processing order of the measurements that wait for one IMU step: by availability,
#: then time of validity, then source id (then arrival sequence when streaming)
EVENT_ORDER = ("t_arr", "t_us", "kind")


class Origin:
    """Takeoff origin of the local NED frame (eq. 2.23's P_e,ref)."""

    def __init__(self, llh: np.ndarray) -> None:
        self.llh = np.asarray(llh, dtype=np.float64)

    @property
    def ref_e(self) -> np.ndarray:
        return geodetic_to_ecef(self.llh)

    @property
    def c_ref(self) -> np.ndarray:
        return C_n_e(self.llh[I_LAT], self.llh[I_LON])

    def __repr__(self) -> str:
        return f"Origin(llh={self.llh!r})"


def averaged_mask(imu: ImuSamples) -> np.ndarray:
    """Samples that are means over the whole interval since the previous sample.

    A ULog ``sensor_combined`` sample averages over its ``*_integral_dt``; when the log
    is decimated (e.g. 8 Hz logging of a 250 Hz stream) that covers only a few ms of the
    gap, and the sample is effectively instantaneous.
    """
    t = imu.t_us
    avg = np.isfinite(imu.dt_s)
    if t.shape[0] > 1:
        gap = np.empty(t.shape[0])
        gap[1:] = np.diff(t) * 1e-6
        gap[0] = gap[1] if t.shape[0] > 1 else 0.0
        avg &= imu.dt_s >= 0.8 * gap
    return avg


def imu_increments(imu: ImuSamples) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(dt, mean gyro, mean accel) of the interval ending at each sample.

    Samples that are averages over their whole interval (:func:`averaged_mask`) are
    used as they are; instantaneous samples (DataFlash, MAVLink, decimated ULog) are
    averaged with their predecessor (trapezoidal rule). Row 0 has dt = 0.
    """
    t = imu.t_us
    n = t.shape[0]
    dt = np.zeros(n)
    if n > 1:
        dt[1:] = np.diff(t) * 1e-6
    inst = ~averaged_mask(imu)
    inst[0] = False
    out = []
    for v in (imu.gyro, imu.accel):
        v = np.asarray(v, dtype=np.float64)
        m = v.copy()
        if n > 1:
            mean = 0.5 * (v[1:] + v[:-1])
            np.copyto(m[1:], mean, where=inst[1:, None])
        out.append(m)
    return dt, out[0], out[1]


def imu_increment_one(
    prev: tuple[int, np.ndarray, np.ndarray] | None, t_us: int, gyro: np.ndarray,
    accel: np.ndarray, averaged: bool
) -> tuple[float, np.ndarray, np.ndarray]:
    """The single-sample twin of :func:`imu_increments` for streams."""
    if prev is None:
        return 0.0, np.asarray(gyro, dtype=np.float64), np.asarray(accel, dtype=np.float64)
    t0, g0, a0 = prev
    dt = (int(t_us) - int(t0)) * 1e-6
    if averaged:
        return dt, np.asarray(gyro, dtype=np.float64), np.asarray(accel, dtype=np.float64)
    return dt, 0.5 * (g0 + gyro), 0.5 * (a0 + accel)


_EVENT_FIELDS = ("kind", "t_us", "z", "r", "dim", "t_arr")


@dataclass
class Events:
    """Measurement rows: source id ``kind``, time of validity ``t_us``, raw z (3),
    per-axis variance (3), dim, and the time the measurement is available ``t_arr``
    (its stamp: a GPS fix is stamped ``delay`` after the instant it describes)."""

    kind: np.ndarray
    t_us: np.ndarray
    z: np.ndarray
    r: np.ndarray
    dim: np.ndarray
    t_arr: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.t_arr is None:
            self.t_arr = self.t_us.copy()

    @classmethod
    def empty(cls) -> Events:
        return cls(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)),
                   np.zeros(0, np.int64), np.zeros(0, np.int64))

    @classmethod
    def concat(cls, parts: list[Events]) -> Events:
        parts = [p for p in parts if p.kind.shape[0]]
        if not parts:
            return cls.empty()
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in _EVENT_FIELDS))

    def order(self) -> np.ndarray:
        """The indices that put the rows in :data:`EVENT_ORDER`."""
        return np.lexsort(tuple(getattr(self, f) for f in reversed(EVENT_ORDER)))

    def sorted(self) -> Events:
        """In :data:`EVENT_ORDER`."""
        return self.select(self.order())

    def select(self, mask: np.ndarray) -> Events:
        if mask.dtype == np.bool_ and mask.all():
            return self
        return Events(*(getattr(self, f)[mask] for f in _EVENT_FIELDS))

    def __len__(self) -> int:
        return int(self.kind.shape[0])
