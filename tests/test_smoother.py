"""The RTS smoother (replay --smooth) against simulated truth."""

from __future__ import annotations

import numpy as np

from strapnav.ekf.state import E_BB
from strapnav.params import FilterParams
from strapnav.pipeline import replay
from strapnav.sim import SimErrors, simulate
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


def _rms_pair(scenario: str, seed: int, params: FilterParams, errors: SimErrors) -> tuple[np.ndarray, np.ndarray]:
    """(filtered, smoothed) RMS per channel (N, E, D, vN, vE, vD, roll, pitch, yaw) after 30 s."""
    duration = None if scenario == "outage" else 100.0
    r = simulate(scenario, seed=seed, duration_s=duration, imu_rate_hz=100.0, errors=errors)
    f = score(replay(r.log, params), r.truth, skip_s=30.0).err
    s = score(replay(r.log, params, smooth=True), r.truth, skip_s=30.0).err
    return np.sqrt(np.mean(f**2, axis=0)), np.sqrt(np.mean(s**2, axis=0))


def test_smoother_beats_the_filter_on_every_channel_when_the_gps_error_is_white() -> None:
    """A simulated GPS without the time-correlated (Gauss-Markov) error, and the filter
    told so: the smoothed RMS is below the filter's on all nine channels of every flight
    (measured: ratios 0.10-0.89 over 14 flights)."""
    p = FilterParams()
    p.gps.bias_sigma_h = p.gps.bias_sigma_v = 0.01
    e = SimErrors(gps_pos_gm_h=0.0, gps_pos_gm_v=0.0)
    for scenario, seed in (("multirotor", 1), ("multirotor", 2), ("fixedwing", 1), ("fixedwing", 3),
                           ("outage", 1)):
        rf, rs = _rms_pair(scenario, seed, p, e)
        worse = [f"{c} {a:.3f} -> {b:.3f}" for c, a, b in zip(CHANNELS, rf, rs, strict=True) if b >= a]
        assert not worse, f"{scenario} seed {seed}: smoothed worse on {worse}"


def test_smoother_beats_the_filter_on_average_with_gauss_markov_gps_error() -> None:
    """With the simulator's Gauss-Markov GPS error (0.8 m / 1.5 m, 30 s; the filter's GPS
    error states match it), the error left in a position channel is mostly that error's
    realisation, which neither pass can observe: on one flight the smoother's position
    RMS can come out above the filter's (4 of 8 flights on one channel here). Over the
    flights the smoother's mean squared error is the lower on every channel (measured:
    0.21-0.81 of the filter's), and on every flight velocity and attitude are better."""
    sum_f, sum_s = np.zeros(9), np.zeros(9)
    for seed in range(1, 9):
        rf, rs = _rms_pair("multirotor", seed, FilterParams(), SimErrors())
        assert np.all(rs[3:] < rf[3:]), f"seed {seed}: {np.round(rs / rf, 2)}"
        sum_f += rf**2
        sum_s += rs**2
    ratio = sum_s / sum_f
    assert np.all(ratio < 1.0), dict(zip(CHANNELS, np.round(ratio, 2), strict=True))
