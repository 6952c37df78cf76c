"""Monte-Carlo consistency: over 20 simulated flights with known truth, the filter's
attitude and velocity errors are as large as its covariance says (normalised estimation
error squared, Bar-Shalom et al., *Estimation with Applications to Tracking and
Navigation*, 2001, sec. 5.4). The run streams each flight through the Navigator
(the filterpy engine: the same step functions as the compiled kernel) and takes the
full 3x3 covariance blocks, not just the sigmas, once a second.

The filter is given the simulator's own noise values (IMU white noise and bias walks,
the magnetometer's field noise), as a consistency test must: the defaults are sized
for real vehicles (accelerometer noise 4x, magnetometer 25x the simulator's) and give
mean NEES 0.61 (attitude) and 1.70 (velocity) here, below the band, i.e. conservative.
With the simulator's values the grand means are 3.43 and 2.71 (band 2.02-4.16); per
seed, attitude NEES ranges 0.8-10.5 (the hard iron is estimated, the magnetometer's
field noise is taken as the only magnetometer error), so the per-epoch run mean of the
attitude can be above the band's top (at 1 of the 19 epochs: 4.50 at 43 s; at about a
quarter of them before the zero-rate updates). The velocity's
highest epoch is 4.03 (36 s): seed 15, whose hard iron (12 % of the field) is 2.4
times the filter's bias prior, starts 18 deg off in yaw and corrects it at its first
manoeuvre, with a velocity NEES of 25 there. (With the WMM declination prior and
before the zero-rate updates that epoch was at 4.21, over the band.)"""

from __future__ import annotations

import numpy as np
from scipy.stats import chi2

from strapnav.ekf.state import ATT, E_ATT, E_VEL, VEL
from strapnav.frames import wrap_pi
from strapnav.params import FilterParams
from strapnav.pipeline.stream import Navigator, feed
from strapnav.sim import SimErrors, simulate

SEEDS = range(20)
DURATION_S = 45.0
EPOCHS_S = np.arange(25.0, DURATION_S - 1.0, 1.0)


def _sim_params() -> FilterParams:
    """FilterParams with the simulator's noise values (strapnav.sim.SimErrors defaults)."""
    e = SimErrors()
    p = FilterParams()
    p.imu.accel_noise, p.imu.gyro_noise = e.accel_noise, e.gyro_noise
    p.imu.accel_bias_walk, p.imu.gyro_bias_walk = e.accel_bias_walk, e.gyro_bias_walk
    p.imu.accel_motion = p.imu.gyro_motion = 0.0  # the simulated IMU has no vibration
    p.mag.field_sigma = e.mag_noise
    return p


def _run(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(attitude NEES, velocity NEES) at EPOCHS_S for one simulated flight."""
    r = simulate("multirotor", seed=seed, duration_s=DURATION_S, imu_rate_hz=50.0)
    log, truth = r.log, r.truth
    nav = Navigator(_sim_params(), rate_hz=10.0, year=2025.0)
    want = (truth.t_us[0] + EPOCHS_S * 1e6).astype(np.int64)
    out_att: list[float] = []
    out_vel: list[float] = []

    def at_epoch(t: int) -> None:
        j = len(out_att)
        if j < want.size and t >= want[j] and nav.ekf is not None:
            k = int(np.searchsorted(truth.t_us, t))
            ekf = nav.ekf
            ekf.flush()
            e_att = wrap_pi(ekf.x[ATT] - truth.euler[k])
            e_vel = ekf.x[VEL] - truth.vel_ned[k]
            out_att.append(e_att @ np.linalg.solve(ekf.P[E_ATT, E_ATT], e_att))
            out_vel.append(e_vel @ np.linalg.solve(ekf.P[E_VEL, E_VEL], e_vel))

    feed(nav, log, at_epoch)
    j = len(out_att)
    assert j == want.size, "the filter must be running at every epoch"
    return np.array(out_att), np.array(out_vel)


def test_monte_carlo_nees_attitude_and_velocity() -> None:
    runs = [_run(s) for s in SEEDS]
    att = np.array([a for a, _ in runs])  # (runs, epochs)
    vel = np.array([v for _, v in runs])
    n = len(SEEDS)
    lo, hi = chi2.ppf([0.025, 0.975], 3 * n) / n  # band of the mean of n NEES (dof 3)
    for name, nees, max_over in (("attitude", att, 0.4), ("velocity", vel, 0.05)):
        mean_k = nees.mean(axis=0)
        grand = float(mean_k.mean())
        assert lo <= grand <= hi, f"{name}: mean NEES {grand:.2f} outside the 95 % band {lo:.2f}-{hi:.2f}"
        # over-confident epochs: the run mean above the band's top (attitude: see above)
        over = float(np.mean(mean_k > hi))
        assert over <= max_over, f"{name}: run-mean NEES above {hi:.2f} at {100 * over:.0f} % of epochs"
