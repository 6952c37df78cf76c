"""The filterpy engine (step by step, the reference path) and the compiled replay kernel
give the same solution; so does the kernel's source run as plain Python/numpy."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from conftest import shared_log
from strapnav.earth import geodetic_to_ned
from strapnav.ekf.engine import StrapdownEKF
from strapnav.params import FilterParams
from strapnav.pipeline import replay
from strapnav.sim import simulate


def _compare(a, b, min_rows: int = 100) -> None:  # noqa: ANN001
    assert len(a) == len(b) > min_rows
    np.testing.assert_array_equal(a.t_us, b.t_us)
    ned_a = geodetic_to_ned(a.llh, a.origin_llh)
    ned_b = geodetic_to_ned(b.llh, a.origin_llh)
    assert np.abs(ned_a - ned_b).max() <= 1e-6
    assert np.abs(a.vel_ned - b.vel_ned).max() <= 1e-6
    assert np.abs(a.euler - b.euler).max() <= 1e-8
    np.testing.assert_allclose(a.sd, b.sd, rtol=1e-6, atol=1e-9)
    np.testing.assert_array_equal(a.flags, b.flags)


def test_filterpy_engine_matches_kernel() -> None:
    r = simulate("multirotor", seed=4, duration_s=70.0, imu_rate_hz=100.0)
    params = FilterParams()
    params.gps.delay_s = 0.08  # exercise the delayed-measurement history too
    k = replay(r.log, params, engine="kernel")
    f = replay(r.log, params, engine="filterpy")
    _compare(k, f)
    ik, jf = k.innovations, f.innovations
    sel = ik.used
    assert sel.sum() == jf.used.sum() > 300
    np.testing.assert_allclose(ik.nis[sel], jf.nis[jf.used], rtol=1e-6, atol=1e-9)
    np.testing.assert_array_equal(ik.accepted[sel], jf.accepted[jf.used])


def test_the_solution_does_not_depend_on_the_output_rate() -> None:
    """Rows are read off the filter; asking for more or fewer of them does not step it
    differently. The covariance is propagated at the boot-clock bins of
    ``covariance_rate_hz`` (50 Hz) and at the measurements, both fixed by the log, so
    runs at 10, 30 (a rate that does not divide 50), 50 and 200 Hz agree wherever they
    share a row, on both paths, filtered and smoothed. (When every row propagated the
    covariance, ``--rate 10`` moved the demo flight's yaw by up to 1.5 deg from the
    default, and ASCEND's by 2.5 deg.)"""
    r = simulate("multirotor", seed=4, duration_s=40.0, imu_rate_hz=200.0)
    p = FilterParams()
    ref = replay(r.log, p, rate_hz=50.0)
    for rate, engine in ((10.0, "kernel"), (30.0, "kernel"), (200.0, "kernel"), (10.0, "filterpy")):
        sol = replay(r.log, p, rate_hz=rate, engine=engine)
        _, i, j = np.intersect1d(sol.t_us, ref.t_us, return_indices=True)
        assert i.size > 200 and i.size >= min(len(sol), len(ref)) // 6, (rate, i.size)  # 30 Hz: every 100 ms
        if engine == "kernel":  # the same arithmetic: the same bits
            np.testing.assert_array_equal(sol.x[i], ref.x[j], err_msg=f"{rate} Hz")
            np.testing.assert_array_equal(sol.sd[i], ref.sd[j], err_msg=f"{rate} Hz")
        else:
            assert np.abs(sol.euler[i] - ref.euler[j]).max() <= 1e-8
            np.testing.assert_allclose(sol.sd[i], ref.sd[j], rtol=1e-6, atol=1e-9)
        # a row's flags hold what happened since the previous row: a coarser row, over the
        # longer span, has every flag of the finer one at the same step
        coarse, fine = (sol.flags[i], ref.flags[j]) if rate < 50.0 else (ref.flags[j], sol.flags[i])
        np.testing.assert_array_equal(coarse & fine, fine, err_msg=f"{rate} Hz")
    # the smoother: a row without a measurement is an epoch that adds nothing
    s10, s50 = replay(r.log, p, rate_hz=10.0, smooth=True), replay(r.log, p, rate_hz=50.0, smooth=True)
    _, i, j = np.intersect1d(s10.t_us, s50.t_us, return_indices=True)
    assert i.size == len(s10)
    assert np.abs(s10.euler[i] - s50.euler[j]).max() <= 1e-9
    np.testing.assert_allclose(s10.sd[i], s50.sd[j], rtol=1e-7, atol=1e-12)


def test_both_paths_turn_a_lagged_compass_at_the_same_rate() -> None:
    """With a compass lag (``mag.delay_s``) each sample is turned at the rate of the IMU
    sample whose step fuses it: replay when it builds its events, the live link (the
    filterpy engine) when it fuses them, so a sample stamped with an IMU sample, which
    the live link receives before that IMU sample, is turned at the same rate."""
    r = simulate("multirotor", seed=4, duration_s=70.0, imu_rate_hz=100.0)
    params = FilterParams()
    params.mag.delay_s = 0.05
    k = replay(r.log, params, engine="kernel")
    _compare(k, replay(r.log, params, engine="filterpy"))
    assert np.abs(k.euler - replay(r.log, FilterParams(), engine="kernel").euler).max() > 1e-4  # it turned


def test_the_warm_up_compiles_the_step_the_engine_calls() -> None:
    """The test warm-up (tests/_warm.py) compiles ``fuse`` ahead of the filterpy engine
    and the replay kernel from dummy arguments; they must have the engine's types, or
    every fresh checkout compiles ``fuse`` (20 s) twice. Both steps end with one
    signature. (The kernel's calls, compiled into the cached kernel, do not show up in
    ``signatures``: that they match too was measured, the cold kernel compile falling from
    36 to 10 s with ``fuse`` in the cache.)"""
    from strapnav._jit import HAVE_NUMBA
    from strapnav.ekf.step import fuse, imu_step

    if not HAVE_NUMBA:
        pytest.skip("numba not in use (STRAPNAV_NO_NUMBA)")
    import _warm

    _warm.compile_fuse()
    r = simulate("multirotor", seed=2, duration_s=20.0, imu_rate_hz=50.0)
    k = replay(r.log, FilterParams(), engine="kernel")
    f = replay(r.log, FilterParams(), engine="filterpy")
    assert len(k) == len(f) > 10
    assert len(fuse.signatures) == 1, fuse.signatures
    assert len(imu_step.signatures) == 1, imu_step.signatures


def test_engine_is_a_filterpy_ekf() -> None:
    from filterpy.kalman import ExtendedKalmanFilter

    r = simulate("multirotor", seed=0, duration_s=30.0, imu_rate_hz=100.0)
    from strapnav.pipeline import Navigator

    nav = Navigator(FilterParams())
    log = r.log
    gi = 0
    for i in range(len(log.imu)):
        t = int(log.imu.t_us[i])
        while gi < len(log.gps) and log.gps.t_us[gi] <= t:
            nav.push_gps(log.gps.select(slice(gi, gi + 1)))
            gi += 1
        if log.mag is not None:
            j = np.searchsorted(log.mag.t_us, t)
            if j < len(log.mag) and log.mag.t_us[j] == t:
                nav.push_mag(t, log.mag.field_b[j])
        nav.push_imu(t, log.imu.gyro[i], log.imu.accel[i])
    ekf = nav.ekf
    assert isinstance(ekf, StrapdownEKF) and isinstance(ekf, ExtendedKalmanFilter)
    # filterpy's likelihood machinery works on the last update
    assert np.isfinite(ekf.log_likelihood)
    assert ekf.S.shape[0] == ekf.y.shape[0]
    assert np.all(np.linalg.eigvalsh(ekf.P) > 0)


def test_plain_python_kernel_matches_compiled(tmp_path) -> None:  # noqa: ANN001
    code = (
        "import json,sys,numpy as np\n"
        "from strapnav.sim import simulate\n"
        "from strapnav.pipeline import replay\n"
        "r=simulate('multirotor',seed=5,duration_s=25.0,imu_rate_hz=50.0)\n"
        "s=replay(r.log)\n"
        "json.dump({'x':s.x.tolist(),'t':s.t_us.tolist()},open(sys.argv[1],'w'))\n"
    )
    out = tmp_path / "plain.json"
    env = dict(os.environ, STRAPNAV_NO_NUMBA="1")
    subprocess.run([sys.executable, "-c", code, str(out)], check=True, env=env, timeout=300)
    plain = json.loads(out.read_text())
    r = simulate("multirotor", seed=5, duration_s=25.0, imu_rate_hz=50.0)
    s = replay(r.log)
    np.testing.assert_array_equal(np.array(plain["t"]), s.t_us)
    np.testing.assert_allclose(np.array(plain["x"]), s.x, rtol=0, atol=1e-9)


@pytest.mark.parametrize("name", ["PHX_2018-09-17_16-44-06.tlog", "UAVLV_vtol.tlog"])
def test_filterpy_engine_matches_kernel_on_sparse_real_logs(name: str) -> None:
    """The low-rate telemetry logs exercise sparse mode (level prior, raised motion
    noise), rejects and resets: both paths must still give the same rows."""
    from strapnav.io import open_log

    log = open_log(shared_log(name), quiet=True)
    k = replay(log, engine="kernel")
    f = replay(log, engine="filterpy")
    _compare(k, f, min_rows=400)
    for name_, s in k.innovations.summary().items():
        assert f.innovations.summary()[name_] == s


def test_reinitialisation_same_on_both_paths() -> None:
    """A 4 s hole in the IMU data (longer than imu.max_gap_s): the filter re-initialises
    from a fresh alignment at the same row on the kernel and the streaming path."""
    from dataclasses import replace

    r = simulate("multirotor", seed=3, duration_s=90.0, imu_rate_hz=50.0)
    log = r.log
    keep = (log.imu.t_us < 40_000_000) | (log.imu.t_us >= 44_000_000)
    log = replace(log, imu=log.imu.select(keep))
    k = replay(log, engine="kernel")
    f = replay(log, engine="filterpy")
    assert k.meta["reinit_s"], "the scenario must make the filter re-initialise"
    assert k.meta["reinit_s"] == f.meta["reinit_s"]
    _compare(k, f)
