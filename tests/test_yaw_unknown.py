"""A filter started without any heading (``yaw_source`` "none": no compass, and no
horizontal motion for the EKF-GSF) keeps its yaw unknown until a heading arrives
(strapnav.ekf.aiding.holds_yaw), instead of reading one out of the accelerometer noise.

Reference: ASCEND_test.ulg (a real PX4 flight, a vertical climb of ~10 m and 0.3 m
horizontally) replayed without its compass, against PX4's own estimate in the log
(which had the compass). Before the hold, the yaw 1-sigma fell from 90 deg to 3.4 deg
while the yaw was 142 deg off PX4's (3 % of the rows within 3 sigma)."""

from __future__ import annotations

import numpy as np

from conftest import shared_log
from strapnav.api import open_log, replay
from strapnav.ekf.aiding import YAW_UNKNOWN_SIGMA
from strapnav.params import FilterParams


def test_a_start_without_heading_keeps_the_yaw_unknown_and_the_rest_of_the_solution() -> None:
    log = open_log(shared_log("ASCEND_test.ulg"))
    p = FilterParams()
    p.mag.use = False
    sol = replay(log, p, rate_hz=10)
    assert sol.init.yaw_source == "none"
    sd_yaw = sol.sd_euler[:, 2]
    assert np.all(sd_yaw >= YAW_UNKNOWN_SIGMA), f"yaw 1-sigma fell to {np.degrees(sd_yaw.min()):.1f} deg"
    cmp = sol.comparison()
    # within 3 sigma of PX4's yaw everywhere (with a 1-sigma of 46+ deg, what the data allow)
    sd_at = np.degrees(np.interp(cmp.index.to_numpy(), sol.t_us * 1e-6, sd_yaw))
    assert np.all(np.abs(cmp["yaw_deg"].to_numpy()) <= 3 * sd_at)
    # the unknown yaw leaves position, velocity and tilt as they were (0.17 m, 0.05 m/s;
    # roll/pitch follow the accelerometer, not the heading)
    assert float(np.sqrt(np.mean(cmp["horiz_m"] ** 2))) < 0.3
    assert float(np.sqrt(np.mean(cmp["vn_mps"] ** 2))) < 0.1
    assert float(np.sqrt(np.mean(cmp["roll_deg"] ** 2))) < 1.0
