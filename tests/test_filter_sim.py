"""The filter against simulated flights with known truth (issue: core acceptance).

The simulator's truth includes earth rate, Coriolis and transport rate, which the
filter (following the seed) omits, and GPS errors with a 30 s correlation time.

"After alignment" means from 45 s after the start: the multirotor sits still for its
first 16 s, where heading rests on the magnetometer alone (hard iron and declination
put it ~10 deg off, inside its 3-sigma); yaw becomes observable from GPS once the
vehicle manoeuvres. The fixed-wing flies straight from its take-off roll until its
first turn at ~65 s; heading is unobservable from GPS on a straight line, so there
"after alignment" starts at 70 s. Seeds are fixed here; see the README for all seeds.
"""

from __future__ import annotations

import numpy as np
import pytest

from strapnav.params import FilterParams
from strapnav.pipeline import replay
from strapnav.sim import simulate
from strapnav.sim.evaluate import CHANNELS, score

AFTER_ALIGNMENT_S = 44.0
FIXEDWING_AFTER_FIRST_TURN_S = 70.0


def _check_accuracy(sc, label: str) -> None:  # noqa: ANN001
    assert sc.horiz_rms < sc.gps_horiz_rms, f"{label}: horizontal RMS {sc.horiz_rms:.2f} >= raw GPS {sc.gps_horiz_rms:.2f}"
    assert sc.vel_rms <= 0.1, f"{label}: velocity RMS {sc.vel_rms:.3f} m/s"
    roll, pitch = sc.tilt_rms_deg
    assert roll <= 0.5 and pitch <= 0.5, f"{label}: roll/pitch RMS {roll:.2f}/{pitch:.2f} deg"
    assert sc.yaw_rms_deg <= 2.0, f"{label}: yaw RMS {sc.yaw_rms_deg:.2f} deg"
    within = sc.within_3sigma()
    for name, w in zip(CHANNELS, within, strict=True):
        assert w >= 0.95, f"{label}: only {100 * w:.1f} % of {name} errors within 3 sigma"


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_multirotor_accuracy_and_consistency(seed: int) -> None:
    r = simulate("multirotor", seed=seed)
    sol = replay(r.log, FilterParams())
    assert sol.init.yaw_source == "magnetometer"
    _check_accuracy(score(sol, r.truth, skip_s=AFTER_ALIGNMENT_S), f"multirotor seed {seed}")


@pytest.mark.parametrize("seed", [1, 2])
def test_fixedwing_accuracy_and_consistency(seed: int) -> None:
    r = simulate("fixedwing", seed=seed)
    sol = replay(r.log, FilterParams())
    _check_accuracy(score(sol, r.truth, skip_s=FIXEDWING_AFTER_FIRST_TURN_S), f"fixedwing seed {seed}")


def test_multirotor_without_magnetometer_aligns_in_motion() -> None:
    """No magnetometer and the EKF-GSF off (the fallback): heading from matching IMU and
    GPS velocity changes (SPEC §6)."""
    r = simulate("multirotor", seed=2)
    params = FilterParams()
    params.mag.use = False
    params.gsf.use = False
    sol = replay(r.log, params)
    assert sol.init.yaw_source == "motion"
    # the vehicle starts moving at ~17 s; alignment needs a few m/s of velocity change
    assert sol.init.t_us * 1e-6 < 40.0
    sc = score(sol, r.truth, skip_s=20.0)
    _check_accuracy(sc, "multirotor without magnetometer")


def test_gps_outage_drift_and_reconvergence(capsys: pytest.CaptureFixture[str]) -> None:
    """30 s without GPS: report the drift; within 5 s of GPS returning the error is back
    to raw-GPS level (the correlated GPS error has to be re-learnt, so the pre-outage
    smoothing is not regained at once) and inside the filter's 3-sigma."""
    r = simulate("outage", seed=1)
    a, b = r.truth.outage
    t0 = r.truth.t_us[0] * 1e-6
    a, b = a + t0, b + t0
    g = r.truth.gps_t_us * 1e-6
    assert not r.truth.gps_valid[(g > a + 0.1) & (g < b - 0.1)].any()
    sol = replay(r.log, FilterParams())
    sc = score(sol, r.truth, skip_s=0.0)
    horiz = np.hypot(sc.err[:, 0], sc.err[:, 1])
    sd_h = np.hypot(sc.sd[:, 0], sc.sd[:, 1])  # not-state: Score columns
    before = (sc.t_s > a - 30) & (sc.t_s < a)
    pre_rms = float(np.sqrt(np.mean(horiz[before] ** 2)))
    i_end = np.searchsorted(sc.t_s, b) - 1
    drift = float(horiz[i_end])
    with capsys.disabled():
        print(f"\n  GPS outage {b - a:.0f} s: horizontal drift {drift:.2f} m (1-sigma {sd_h[i_end]:.1f} m), "
              f"pre-outage RMS {pre_rms:.2f} m")
    assert drift > 2 * pre_rms, "the outage should visibly degrade the solution (is GPS really off?)"
    assert drift < 3 * sd_h[i_end], "drift outside the filter's own 3-sigma"
    after = (sc.t_s >= b + 5.0) & (sc.t_s <= b + 30.0)
    assert np.all(horiz[after] <= min(2.0 * sc.gps_horiz_rms, drift / 3))
    assert np.all(horiz[after] <= 3.0 * sd_h[after])
