"""Compile strapnav's numba kernels into the on-disk cache before the tests start.

On a fresh checkout the cache is empty, and the first test in each pytest-xdist worker
would compile the same kernels (about 2 minutes on a 2-core CI machine) while its
timing-sensitive neighbours (live links, the fuzzer's streams) wait on a busy CPU. The
conftest runs ``python tests/_warm.py kernel`` and ``... engine`` side by side once, in
the controller, before any worker starts: the compiled replay kernel on one core, the
step functions the filterpy engine calls one by one (and the DataFlash scanners) on the
other. With a warm cache
each takes a few seconds (import and load).
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any


def kernel() -> None:
    from strapnav.params import FilterParams
    from strapnav.pipeline import replay
    from strapnav.sim import simulate

    log = simulate("multirotor", seed=0, duration_s=20.0, imu_rate_hz=50.0).log
    replay(log, FilterParams(), rate_hz=1.0)
    replay(log, FilterParams(), rate_hz=1.0, smooth=True)
    # no magnetometer: the aligner's EKF-GSF, called from Python
    replay(simulate("multirotor", seed=0, duration_s=20.0, imu_rate_hz=50.0, with_mag=False).log)


def feed(nav: Any, log: Any, after_imu: Callable[[int], None] | None = None) -> None:
    """Push every sample of ``log`` into the Navigator ``nav`` in the pipeline's merged
    order; ``after_imu(t_us)`` runs after each IMU sample."""
    from strapnav.ekf.events import averaged_mask
    from strapnav.pipeline.order import BARO, GPS, IMU, MAG, merged_order

    sid, ix = merged_order(log)
    avg = averaged_mask(log.imu)
    for s, i in zip(sid.tolist(), ix.tolist(), strict=True):
        if s == IMU:
            t = int(log.imu.t_us[i])
            nav.push_imu(t, log.imu.gyro[i], log.imu.accel[i], bool(avg[i]))
            if after_imu is not None:
                after_imu(t)
        elif s == GPS:
            nav.push_gps(log.gps.select(slice(i, i + 1)))
        elif s == MAG:
            nav.push_mag(int(log.mag.t_us[i]), log.mag.field_b[i])
        elif s == BARO:
            nav.push_baro(int(log.baro.t_us[i]), float(log.baro.alt_m[i]))


def engine() -> None:
    import tempfile
    from pathlib import Path

    from strapnav.io import open_log
    from strapnav.io.dataflash_writer import write_dataflash
    from strapnav.params import FilterParams
    from strapnav.pipeline.stream import Navigator
    from strapnav.sim import simulate

    log = simulate("multirotor", seed=0, duration_s=20.0, imu_rate_hz=50.0).log
    nav = Navigator(FilterParams(), rate_hz=10.0, year=2025.0)
    feed(nav, log)
    if nav.ekf is not None:
        nav.ekf.flush()
    nav.solution()
    # the DataFlash reader's compiled scanners (here: the kernel's side compiles longer)
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "warm.bin"
        write_dataflash(path, log.imu, log.gps, log.mag, log.baro)
        open_log(path, quiet=True)


if __name__ == "__main__":
    {"kernel": kernel, "engine": engine}[sys.argv[1]]()
