"""The one time order in which samples reach the filter.

Samples are merged by their boot-clock stamp; samples with the same stamp go GPS,
magnetometer, barometer, then IMU (:data:`STREAM_ORDER`), so a measurement stamped at
an IMU sample's time is available when that IMU step runs. Measurements waiting for
one IMU step are then processed in :data:`strapnav.ekf.events.EVENT_ORDER`. Replay,
the streaming navigator and the live session all take their order from here.
"""

from __future__ import annotations

import numpy as np

from ..sensors import SensorLog

#: tie order of samples with equal stamps
STREAM_ORDER = {"GPS": 0, "MAG": 1, "BARO": 2, "IMU": 3}
GPS, MAG, BARO, IMU = (STREAM_ORDER[k] for k in ("GPS", "MAG", "BARO", "IMU"))


def merged_order(log: SensorLog) -> tuple[np.ndarray, np.ndarray]:
    """(stream id, index) of every sample of a log in time order (ids: :data:`GPS`,
    :data:`MAG`, :data:`BARO`, :data:`IMU`)."""
    sid, ix, _ = merged_samples(log)
    return sid, ix


def merged_samples(log: SensorLog) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`merged_order` and each sample's stamp [us]."""
    ids, idx, ts = [], [], []
    for sid, s in ((GPS, log.gps), (MAG, log.mag), (BARO, log.baro), (IMU, log.imu)):
        if s is None or len(s) == 0:
            continue
        ids.append(np.full(len(s), sid, dtype=np.int8))
        idx.append(np.arange(len(s), dtype=np.int64))
        ts.append(s.t_us)
    sid = np.concatenate(ids)
    ix = np.concatenate(idx)
    t = np.concatenate(ts)
    order = np.lexsort((sid, t))
    return sid[order], ix[order], t[order]
