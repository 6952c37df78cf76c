"""The receiver's down-velocity bias, measured offline and removed before fusion
(``gps.vel_down_bias``, ``gps.vel_down_bias_auto``; strapnav.ekf.aiding.gps)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from conftest import shared_log
from strapnav.ekf.aiding.gps import measured_down_bias
from strapnav.io import open_log
from strapnav.params import FilterParams
from strapnav.pipeline import replay
from strapnav.pipeline.profile import log_down_bias
from strapnav.sim import simulate

BIAS = 0.08  # m/s, down positive: about ERLE copter's receiver (0.073)


@pytest.fixture(scope="module")
def flight():  # noqa: ANN201
    return simulate("multirotor", seed=4, duration_s=200.0, imu_rate_hz=50.0)


def _with_gps(log, **cols):  # noqa: ANN001, ANN202
    gps = dataclasses.replace(log.gps, **cols)
    return dataclasses.replace(log, gps=gps, gpss=[gps])


def _height_rms(sol, truth) -> float:  # noqa: ANN001
    h = np.interp(truth.t_us * 1e-6, sol.t_us * 1e-6, sol.llh[:, 2])
    t = truth.t_us * 1e-6
    m = t > t[0] + 20
    return float(np.sqrt(np.mean((h[m] - truth.llh[m, 2]) ** 2)))


def test_a_biased_down_velocity_is_measured_and_removed(flight) -> None:  # noqa: ANN001
    """0.08 m/s added to the simulated receiver's v_down: the GPS altitude and the
    barometer both show it, replay removes it (the kernel and the filterpy engine
    alike), and with a tight velocity sigma (a tuned gps.vel_scale of 0.2, ERLE's
    0.19) the height error against the truth falls back to the unbiased flight's
    level. Without the removal the height follows the integral of the bias."""
    log = flight.log
    vel = log.gps.vel_ned.copy()
    vel[:, 2] += BIAS
    biased = _with_gps(log, vel_ned=vel)
    assert log_down_bias(log, FilterParams()) is None  # nothing to remove
    got = log_down_bias(biased, FilterParams())
    assert got == pytest.approx(BIAS, abs=0.01)

    tight = FilterParams()
    tight.gps.vel_scale = 0.2
    off = FilterParams()
    off.gps.vel_scale = 0.2
    off.gps.vel_down_bias_auto = False
    clean = _height_rms(replay(log, tight), flight.truth)
    sol = replay(biased, tight)
    assert sol.meta["gps_vel_down_bias"] == pytest.approx(got)
    fixed = _height_rms(sol, flight.truth)
    left = _height_rms(replay(biased, off), flight.truth)
    print(f"height RMS: unbiased {clean:.2f} m, bias removed {fixed:.2f} m, left in {left:.2f} m")
    assert fixed < 1.3 * clean + 0.1, (clean, fixed, left)
    assert left > 2.0 * fixed, (clean, fixed, left)
    eng = replay(biased, tight, engine="filterpy", rate_hz=1.0)
    assert eng.meta["gps_vel_down_bias"] == pytest.approx(got)


def test_only_when_two_heights_agree(flight) -> None:  # noqa: ANN001
    """A receiver whose altitude drifts (0.08 m/s) while its velocity is right: the
    GPS altitude alone would call it a velocity bias of -0.08 m/s; the barometer
    disagrees, so nothing is removed. Without a barometer nothing is either."""
    log = flight.log
    t = (log.gps.t_us - log.gps.t_us[0]) * 1e-6
    drifting = _with_gps(log, alt_m=log.gps.alt_m + BIAS * t)
    assert log_down_bias(drifting, FilterParams()) is None
    vel = log.gps.vel_ned.copy()
    vel[:, 2] += BIAS
    assert measured_down_bias(dataclasses.replace(log.gps, vel_ned=vel), None, None) is None
    short = _with_gps(log, vel_ned=vel).gps.select(t < 100)  # under 120 s of fixes
    assert measured_down_bias(short, log.baro.t_us, log.baro.alt_m) is None


def test_erle_copter_receiver(tmp_path) -> None:  # noqa: ANN001
    """ERLE copter's receiver: +7.3 cm/s against its own altitude, +8.5 cm/s against
    the barometer (measured by hand from the log, see tests/test_real_logs.py), so
    replay removes 7.3 cm/s and says so."""
    from conftest import run_cli_in_process

    log = open_log(shared_log("ERLE_pxf_copter_5-12-2014_218.BIN"), quiet=True)
    assert log_down_bias(log, FilterParams()) == pytest.approx(0.073, abs=0.003)
    dkla = open_log(shared_log("DKLA_log171.bin"), quiet=True)
    assert log_down_bias(dkla, FilterParams()) is None  # -1.7 cm/s: under the 3 cm/s
    res = run_cli_in_process("replay", str(shared_log("ERLE_pxf_copter_5-12-2014_218.BIN")), "-o",
                             str(tmp_path / "erle.csv"), "--rate", "1", "--no-mag-cal")
    assert res.returncode == 0, res.stderr
    assert "GPS down velocity: a bias of +7.3 cm/s removed" in res.stderr
