"""Compile strapnav's numba kernels into the on-disk cache before the tests start.

On a fresh checkout the cache is empty, and the first test in each pytest-xdist worker
would compile the same kernels (about 2 minutes on a 2-core CI machine) while its
timing-sensitive neighbours (live links, the fuzzer's streams) wait on a busy CPU. The
conftest runs ``python tests/_warm.py engine MARK`` and ``... kernel MARK`` side by side
once, in the controller, before any worker starts. The measurement step
(:func:`strapnav.ekf.step.fuse`, about 20 s) is the longest single compile and both the
filterpy engine and the replay kernel call it, so it is compiled once:

* ``engine`` compiles ``fuse`` first, touches ``MARK``, then runs the filterpy engine on
  a short flight (loading ``fuse`` and the IMU step from the cache);
* ``kernel`` meanwhile compiles what does not need ``fuse`` (the IMU step, the
  smoother's backward pass, the DataFlash scanners, the no-magnetometer aligner's
  EKF-GSF and rest test, the standalone EKF-GSF over a log), waits for ``MARK``, then
  runs the replay kernel, which links the cached ``fuse``.

``tests/test_engine_kernel.py`` checks that the dummy arguments have the types the
engine and the kernel pass (else ``fuse`` would be compiled twice, silently).

Without ``MARK`` (run by hand) ``kernel`` does not wait. With a warm cache each part
takes a few seconds (import and load).
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path
from typing import Any


def _dummies() -> dict[str, Any]:
    """Arrays of the shapes and types the engine and the kernel pass to the step functions."""
    import numpy as np

    from strapnav.ekf.packing import pack
    from strapnav.ekf.state import N_AUX, N_ERROR, N_NOMINAL
    from strapnav.ekf.step import new_memory
    from strapnav.params import FilterParams

    w, hist_t, hist_x = new_memory(None)
    return {"x": np.zeros(N_NOMINAL), "P": np.eye(N_ERROR), "aux": np.zeros(N_AUX), "w": w, "hist_t": hist_t,
            "hist_x": hist_x, "p": pack(FilterParams()), "z": np.zeros(3), "r": np.ones(3),
            "ref_e": np.zeros(3), "c_ref": np.eye(3), "phi": np.zeros((0, 0))}


def compile_fuse() -> None:
    """Compile :func:`strapnav.ekf.step.fuse` for the engine's and the kernel's argument
    types. The call returns at once: a magnetometer event after a yaw reset is skipped."""
    from strapnav.ekf.state import K_MAG, W_MAG_OFF
    from strapnav.ekf.step import fuse

    d = _dummies()
    d["w"][W_MAG_OFF] = 1.0
    fuse(d["x"], d["P"], d["aux"], d["w"], d["hist_t"], d["hist_x"], 0, K_MAG, 0, d["z"], d["r"], 1, d["p"],
         d["ref_e"], d["c_ref"], False, d["phi"])


def compile_without_fuse() -> None:
    """The kernels that do not call ``fuse``: the IMU step and an output row (through the
    engine's constructor), the smoother's backward pass, the DataFlash scanners."""
    import tempfile

    import numpy as np

    from strapnav.ekf.engine import StrapdownEKF
    from strapnav.ekf.smoother import rts_backward
    from strapnav.ekf.state import N_ERROR
    from strapnav.io import open_log
    from strapnav.io.dataflash_writer import write_dataflash
    from strapnav.params import FilterParams
    from strapnav.sim import simulate

    d = _dummies()
    ekf = StrapdownEKF(FilterParams(), d["ref_e"], d["c_ref"], d["x"], d["P"], d["aux"], 0)
    ekf.output()
    eye = np.tile(np.eye(N_ERROR), (2, 1, 1))
    rts_backward(np.zeros((2, N_ERROR)), eye, np.zeros((2, N_ERROR)), eye.copy(), eye.copy(), 2)
    log = simulate("multirotor", seed=0, duration_s=5.0, imu_rate_hz=50.0).log
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "warm.bin"
        write_dataflash(path, log.imu, log.gps, log.mag, log.baro)
        open_log(path, quiet=True)


def kernel(mark: str | None = None) -> None:
    from strapnav.params import FilterParams
    from strapnav.pipeline import replay
    from strapnav.pipeline.replay import align_log
    from strapnav.sim import simulate

    compile_without_fuse()
    nomag = simulate("multirotor", seed=0, duration_s=20.0, imu_rate_hz=50.0, with_mag=False).log
    align_log(nomag, FilterParams())  # no magnetometer: the aligner's EKF-GSF and rest test
    from strapnav.ekf.gsf import run_gsf_log

    run_gsf_log(nomag)  # the standalone EKF-GSF over a log (tests/test_gsf.py, scripts/gsf_study.py)
    from strapnav.ekf.gsf import YawGsf, gsf_ready, gsf_yaw

    bank = YawGsf()  # its streaming wrapper's read-outs, called from Python
    gsf_yaw(bank.state)
    gsf_ready(bank.state, bank.cfg)
    if mark is not None:  # the engine part compiles fuse into the cache meanwhile
        t_end = time.monotonic() + 600.0
        while not os.path.exists(mark) and time.monotonic() < t_end:
            time.sleep(0.1)
    log = simulate("multirotor", seed=0, duration_s=20.0, imu_rate_hz=50.0).log
    replay(log, FilterParams(), rate_hz=1.0)
    replay(log, FilterParams(), rate_hz=1.0, smooth=True)
    replay(nomag)


def engine(mark: str | None = None) -> None:
    from strapnav.params import FilterParams
    from strapnav.pipeline.stream import Navigator, feed
    from strapnav.sim import simulate

    compile_fuse()
    if mark is not None:
        Path(mark).touch()
    log = simulate("multirotor", seed=0, duration_s=20.0, imu_rate_hz=50.0).log
    nav = Navigator(FilterParams(), rate_hz=10.0, year=2025.0)
    feed(nav, log)
    if nav.ekf is not None:
        nav.ekf.flush()
    nav.solution()


if __name__ == "__main__":
    {"kernel": kernel, "engine": engine}[sys.argv[1]](*sys.argv[2:3])
