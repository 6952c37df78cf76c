"""The RTS smoother (replay --smooth) against simulated truth."""

from __future__ import annotations

import numpy as np

from strapnav.ekf.state import E_BB
from strapnav.pipeline import replay
from strapnav.sim import simulate
from strapnav.sim.evaluate import CHANNELS, score


def test_smoother_beats_the_filter_and_stays_consistent() -> None:
    r = simulate("multirotor", seed=2)
    f = replay(r.log)
    s = replay(r.log, smooth=True)
    np.testing.assert_array_equal(f.t_us, s.t_us)
    sf, ss = score(f, r.truth, skip_s=44.0), score(s, r.truth, skip_s=44.0)
    # horizontally both are bounded by the slowly varying GPS error, which no smoothing
    # removes; the smoother must not make it worse
    assert ss.horiz_rms < 1.1 * sf.horiz_rms
    assert ss.vel_rms < 0.8 * sf.vel_rms
    assert max(ss.tilt_rms_deg) < max(sf.tilt_rms_deg)
    assert ss.yaw_rms_deg < sf.yaw_rms_deg
    for name, w in zip(CHANNELS, ss.within_3sigma(), strict=True):
        assert w >= 0.95, f"smoothed {name}: {100 * w:.1f} % within 3 sigma"
    # a smoothed estimate uses more data: its sigma is never larger than the filter's
    # (the baro offset state is left out: before the first baro sample it is a
    # placeholder that the first sample replaces, not a propagated state)
    assert np.all(s.sd[:, :E_BB] <= f.sd[:, :E_BB] * (1 + 1e-6) + 1e-12)
    # the last row has no later data: there both are the same estimate
    np.testing.assert_allclose(s.x[-1, :], f.x[-1, :], rtol=0, atol=1e-12)


def test_smoother_bridges_a_gps_outage() -> None:
    r = simulate("outage", seed=1)
    f = replay(r.log)
    s = replay(r.log, smooth=True)
    a, b = r.truth.outage
    t0 = r.truth.t_us[0] * 1e-6
    win = (a + t0, b + t0)
    hf = score(f, r.truth, t_range=win)
    hs = score(s, r.truth, t_range=win)
    drift_f = np.hypot(hf.err[:, 0], hf.err[:, 1]).max()
    drift_s = np.hypot(hs.err[:, 0], hs.err[:, 1]).max()
    assert drift_s < drift_f / 3, (drift_s, drift_f)
    assert np.all(np.abs(hs.err[:, :2]) <= 3 * hs.sd[:, :2])  # not-state: Score columns
