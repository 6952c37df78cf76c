"""Levelling and gyro bias at rest (:mod:`strapnav.ekf.align`), on simulated flights
with truth: a take-off run is not mistaken for rest, and the gyro bias measured at
rest starts the filter with a 1-sigma that matches its error."""

from __future__ import annotations

import math

import numpy as np
import pytest

from strapnav.ekf.state import BG, E_BG, I_PITCH, I_ROLL
from strapnav.params import FilterParams
from strapnav.pipeline.replay import replay
from strapnav.sim import simulate


def _start(scenario: str, seed: int, duration_s: float):  # noqa: ANN202
    r = simulate(scenario, seed=seed, duration_s=duration_s, imu_rate_hz=100.0, with_mag=False)
    sol = replay(r.log, FilterParams(), rate_hz=10.0)
    k = int(np.searchsorted(r.truth.t_us, sol.init.t_us))
    return r.truth, k, sol.init


def test_take_off_run_is_not_levelled_as_rest() -> None:
    """Fixed wing, seed 0: at rest for ~11 s, then a straight take-off run accelerating
    to 2.5 m/s^2, aligned from the GSF at ~14 s. The accelerometer's norm barely moves
    in the run (+0.3 m/s^2), so an IMU-only rest test levels on the acceleration and
    starts the filter with the pitch ~10 deg off; with the GPS velocity in the test the
    last levelling is from before the run."""
    truth, k, init = _start("fixedwing", 0, 20.0)
    assert init.yaw_source == "gsf"
    t_start = (init.t_us - truth.t_us[0]) * 1e-6
    assert 12.0 < t_start < 16.0  # in the run
    assert float(np.hypot(*truth.vel_ned[k, :2])) > 1.0
    pitch_err = math.degrees(init.x0[I_PITCH] - truth.euler[k, 1])
    roll_err = math.degrees(init.x0[I_ROLL] - truth.euler[k, 0])
    assert abs(pitch_err) < 5.0 and abs(roll_err) < 3.0



def test_slow_start_of_the_run_is_rolled_back_out_of_the_tilt() -> None:
    """The take-off run starts slowly (jerk-limited): for a second or two the speed stays
    under the rest test's 0.5 m/s and the GPS acceleration under its 0.3 m/s^2, so the
    last "static" windows hold up to ~0.5 m/s^2 of forward acceleration, and a levelling
    from them is a/g (up to 3 deg) off in pitch. At the first sample in motion the tilt
    is taken from the spell's levelling two windows before its last, carried on by the
    gyro. Start pitch errors over seeds 0-4 were 1.0-3.4 deg, all positive (the run's
    direction); they are now within the accelerometer-bias share of a rest levelling."""
    errs = []
    for seed in range(5):
        truth, k, init = _start("fixedwing", seed, 20.0)
        assert init.yaw_source == "gsf" and init.static_start
        errs.append(math.degrees(init.x0[I_PITCH] - truth.euler[k, 1]))
    errs = np.array(errs)
    assert np.all(np.abs(errs) < 1.2), errs
    assert abs(np.mean(errs)) < 0.6, errs  # no systematic tilt towards the run

@pytest.mark.parametrize(("scenario", "seed"), [("multirotor", 1), ("fixedwing", 2)])
def test_gyro_bias_from_rest_has_an_honest_sigma(scenario: str, seed: int) -> None:
    """Both vehicles wait at rest before moving: the initial gyro bias is the mean over
    the rest (not one 1-s window), its 1-sigma follows from the simulator's white noise
    over that time (well under the 10 mrad/s of a start in motion), and the error is
    within 3 sigma on every axis."""
    truth, k, init = _start(scenario, seed, 35.0 if scenario == "multirotor" else 16.0)
    sd = np.sqrt(np.diag(init.P0)[E_BG])
    err = init.x0[BG] - truth.gyro_bias[k]
    assert np.all(sd < 0.003)
    assert np.all(np.abs(err) <= 3.0 * sd)
