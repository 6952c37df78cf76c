"""Monte-Carlo consistency: over 20 simulated flights with known truth, the filter's
attitude and velocity errors are as large as its covariance says (normalised estimation
error squared, Bar-Shalom et al., *Estimation with Applications to Tracking and
Navigation*, 2001, sec. 5.4). The run streams each flight through the Navigator
(the filterpy engine: the same step functions as the compiled kernel) and takes the
full 3x3 covariance blocks, not just the sigmas, once a second."""

from __future__ import annotations

import numpy as np
from scipy.stats import chi2

from strapnav.ekf.events import averaged_mask
from strapnav.ekf.state import ATT, E_ATT, E_VEL, VEL
from strapnav.frames import wrap_pi
from strapnav.params import FilterParams
from strapnav.pipeline.order import BARO, GPS, IMU, MAG, merged_order
from strapnav.pipeline.stream import Navigator
from strapnav.sim import simulate

SEEDS = range(20)
DURATION_S = 45.0
#: smallest acceptable mean NEES (dof 3): a sigma at most ~2.5x too wide
MIN_MEAN_NEES = 0.45
EPOCHS_S = np.arange(25.0, DURATION_S - 1.0, 1.0)


def _run(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(attitude NEES, velocity NEES) at EPOCHS_S for one simulated flight."""
    r = simulate("multirotor", seed=seed, duration_s=DURATION_S, imu_rate_hz=50.0)
    log, truth = r.log, r.truth
    nav = Navigator(FilterParams(), rate_hz=10.0, year=2025.0)
    sid, ix = merged_order(log)
    avg = averaged_mask(log.imu)
    want = (truth.t_us[0] + EPOCHS_S * 1e6).astype(np.int64)
    out_att, out_vel = [], []
    j = 0
    for s, i in zip(sid.tolist(), ix.tolist(), strict=True):
        if s == IMU:
            t = int(log.imu.t_us[i])
            nav.push_imu(t, log.imu.gyro[i], log.imu.accel[i], bool(avg[i]))
            if j < want.size and t >= want[j] and nav.ekf is not None:
                k = int(np.searchsorted(truth.t_us, t))
                ekf = nav.ekf
                ekf.flush()
                e_att = wrap_pi(ekf.x[ATT] - truth.euler[k])
                e_vel = ekf.x[VEL] - truth.vel_ned[k]
                out_att.append(e_att @ np.linalg.solve(ekf.P[E_ATT, E_ATT], e_att))
                out_vel.append(e_vel @ np.linalg.solve(ekf.P[E_VEL, E_VEL], e_vel))
                j += 1
        elif s == GPS:
            nav.push_gps(log.gps.select(slice(i, i + 1)))
        elif s == MAG:
            nav.push_mag(int(log.mag.t_us[i]), log.mag.field_b[i])
        elif s == BARO:
            nav.push_baro(int(log.baro.t_us[i]), float(log.baro.alt_m[i]))
    assert j == want.size, "the filter must be running at every epoch"
    return np.array(out_att), np.array(out_vel)


def test_monte_carlo_nees_attitude_and_velocity() -> None:
    runs = [_run(s) for s in SEEDS]
    att = np.array([a for a, _ in runs])  # (runs, epochs)
    vel = np.array([v for _, v in runs])
    n = len(SEEDS)
    lo, hi = chi2.ppf([0.025, 0.975], 3 * n) / n  # band of the mean of n NEES (dof 3)
    for name, nees in (("attitude", att), ("velocity", vel)):
        mean_k = nees.mean(axis=0)
        grand = float(mean_k.mean())
        # never over-confident: the run mean stays under the band's top at (nearly) every
        # epoch, and on average
        over = float(np.mean(mean_k > hi))
        assert over <= 0.05, f"{name}: run-mean NEES above {hi:.2f} at {100 * over:.0f} % of epochs"
        assert grand <= hi, f"{name}: mean NEES {grand:.2f} above the 95 % band {lo:.2f}-{hi:.2f}"
        # and not grossly conservative: sigma at most ~2.5x the error it claims to bound
        # (reaching the band's lower edge too is the target of the heading work)
        assert grand >= MIN_MEAN_NEES, f"{name}: mean NEES {grand:.2f}: sigma far too large"
