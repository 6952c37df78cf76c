"""The comparison with the onboard estimate: what strapnav's accelerometer bias says
about the roll/pitch differences (:func:`strapnav.compare.tilt_from_bias`)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from strapnav.compare import compare, format_stats, tilt_from_bias
from strapnav.ekf.state import I_H, I_LAT, I_LON
from strapnav.frames import level_from_specific_force
from strapnav.params import FilterParams
from strapnav.pipeline import replay
from strapnav.sensors import ReferenceSolution
from strapnav.sim import SimErrors, simulate
from strapnav.tuning.fit import set_param

G = 9.80665


def test_tilt_from_bias_is_the_levelling_change() -> None:
    """Levelling the biased specific force at rest moves roll/pitch by -tilt_from_bias
    (to first order): checked against frames.level_from_specific_force at random
    attitudes up to 50 deg and biases of 0.005 m/s^2 (the first-order term ~5e-4 rad,
    what is left of second order ~1e-6)."""
    rng = np.random.default_rng(5)
    euler = np.column_stack([rng.uniform(-0.87, 0.87, 200), rng.uniform(-0.87, 0.87, 200), rng.uniform(-3, 3, 200)])
    b = rng.normal(0.0, 0.005, (200, 3))
    sr, cr, sp, cp = np.sin(euler[:, 0]), np.cos(euler[:, 0]), np.sin(euler[:, 1]), np.cos(euler[:, 1])
    f = -G * np.column_stack([-sp, sr * cp, cr * cp])  # the specific force at rest (eq. 2.35)
    np.testing.assert_allclose(level_from_specific_force(f), euler[:, :2], atol=1e-12)
    moved = level_from_specific_force(f + b) - euler[:, :2]
    np.testing.assert_allclose(tilt_from_bias(euler, b, G), -moved, atol=3e-6)
    assert np.abs(moved).max() > 1e-3  # not a test of zeros
    # at level: a y bias is a roll, an x bias a pitch of the other sign
    np.testing.assert_allclose(tilt_from_bias(np.zeros(3), np.array([0.1, 0.2, 0.3]), G),
                               [0.2 / G, -0.1 / G], rtol=1e-12)


@pytest.fixture(scope="module")
def dcm_like():
    """A simulated multirotor (accelerometer biases 0.2 m/s^2 1-sigma; seed 4: x -0.08,
    y +0.20, z -0.12) and, as its "onboard" attitude, the filter run with its
    accelerometer-bias states frozen at 0, as ArduPilot's DCM has none."""
    res = simulate("multirotor", seed=4, errors=SimErrors(accel_bias_sigma=0.2))
    frozen = set_param(set_param(FilterParams(), "init.accel_bias_sigma", 1e-4), "imu.accel_bias_walk", 1e-7)
    ref = replay(res.log, frozen)
    onboard = ReferenceSolution(ref.t_us, ref.x[:, I_LAT], ref.x[:, I_LON], ref.x[:, I_H], ref.vel_ned, ref.euler)
    log = dataclasses.replace(res.log, reference={"ATT": onboard},
                              meta={**res.log.meta, "params": {"AHRS_EKF_USE": 0.0}})
    return res, log, replay(log)


def test_an_estimator_without_bias_states_differs_by_the_tilt_of_the_bias(dcm_like) -> None:  # noqa: ANN001
    res, log, sol = dcm_like
    cmp = compare(sol, log)
    lines = format_stats(cmp)
    assert "ATT (ArduPilot DCM) has no accelerometer-bias states: it takes the bias for tilt" in lines[-1]
    sel = (cmp.t_s >= cmp.window[0]) & (cmp.t_s <= cmp.window[1])
    diff = np.array([np.nanmean(cmp.diffs["roll_deg"][sel]), np.nanmean(cmp.diffs["pitch_deg"][sel])])
    said = np.nanmean(cmp.bias_tilt[sel], axis=0)
    # the differences are the tilt of strapnav's bias (measured: 0.86/0.45 vs 0.93/0.48 deg)
    np.testing.assert_allclose(diff, said, atol=0.15)
    assert abs(diff[0]) > 0.7  # a difference worth explaining
    # and that tilt is the true bias's, as far as strapnav has learnt it (1.15/0.47 deg)
    true = np.degrees(tilt_from_bias(res.truth.euler, res.truth.accel_bias, G)).mean(axis=0)
    np.testing.assert_allclose(said, true, rtol=0.3)
    assert f"roll {diff[0]:+.2f}, pitch {diff[1]:+.2f} deg" in lines[-1]
    assert f"roll {said[0]:+.2f}, pitch {said[1]:+.2f} deg of tilt" in lines[-2]


def test_a_reference_with_all_bias_axes_and_an_unknown_one_are_said_so(dcm_like) -> None:  # noqa: ANN001
    _, log, sol = dcm_like
    for name, phrase in (("XKF1", "XKF1 (ArduPilot EKF3) estimates it on all three axes itself"),
                         ("NKF1", "NKF1 (ArduPilot EKF2) has a z accelerometer bias only: it takes the x/y bias"),
                         ("ATTITUDE", "whether ATTITUDE estimates it is not known here")):
        other = dataclasses.replace(log, reference={name: log.reference["ATT"]}, meta={**log.meta, "params": {}})
        cmp = compare(sol, other)
        lines = format_stats(cmp)
        assert phrase in lines[-1], lines[-2:]
        if name == "NKF1":  # its own z bias is not in its tilt, nor in what is shown
            assert ", z " not in lines[-2]
            full = compare(sol, dataclasses.replace(other, reference={"ATTITUDE": log.reference["ATT"]}))
            assert not np.allclose(cmp.bias_tilt, full.bias_tilt)


def test_within_3sd_against_the_truth_as_the_onboard_estimate() -> None:
    """With the simulator's truth as the "onboard" estimate, sampled at the solution's
    own rows (so nothing is interpolated), ``Comparison.within`` is the fraction of
    rows whose true error is within 3 of strapnav's sigma, computed here from the truth
    directly; an honest filter has >= 95 % on every channel (measured on this flight:
    100 % on each), and a sigma 5x too small shows (<= 70 %; measured 16 % east)."""
    from strapnav.earth import geodetic_to_ned

    res = simulate("multirotor", seed=2, duration_s=120.0, imu_rate_hz=100.0)
    sol = replay(res.log)
    tr = res.truth
    k = np.searchsorted(tr.t_us, sol.t_us)
    assert np.array_equal(tr.t_us[k], sol.t_us)
    onboard = ReferenceSolution(sol.t_us, tr.llh[k, 0], tr.llh[k, 1], tr.llh[k, 2], tr.vel_ned[k], tr.euler[k])
    log = dataclasses.replace(res.log, reference={"EKF3": onboard})
    cmp = compare(sol, log)
    got = cmp.within(3.0)
    t = sol.t_us * 1e-6
    sel = (t >= cmp.window[0]) & (t <= cmp.window[1])
    err = {}
    ned = geodetic_to_ned(sol.x[:, [I_LAT, I_LON, I_H]], sol.origin_llh) - tr.ned[k]
    for i, c in enumerate(("north_m", "east_m", "down_m")):
        err[c] = (ned[:, i], sol.sd_pos_ned[:, i])
    for i, c in enumerate(("vn_mps", "ve_mps", "vd_mps")):
        err[c] = (sol.vel_ned[:, i] - tr.vel_ned[k, i], sol.sd_vel[:, i])
    d_att = (sol.euler - tr.euler[k] + np.pi) % (2 * np.pi) - np.pi
    for i, c in enumerate(("roll_deg", "pitch_deg", "yaw_deg")):
        err[c] = (np.degrees(d_att[:, i]), np.degrees(sol.sd_euler[:, i]))
    assert set(got) == set(err)  # every channel but horiz_m
    for c, (e, sd) in err.items():
        want = float(np.mean(np.abs(e[sel]) <= 3.0 * sd[sel]))
        assert got[c] == pytest.approx(want, abs=1e-9), c
        assert got[c] >= 0.95, (c, got[c])
    narrow = dataclasses.replace(sol, sd=sol.sd / 5.0)
    low = compare(narrow, log).within(3.0)
    assert min(low.values()) <= 0.7, low
    lines = format_stats(cmp)
    yaw = next(ln for ln in lines if ln.strip().startswith("yaw_deg"))
    assert yaw.rstrip().endswith(f"{100 * got['yaw_deg']:.1f}%")
    assert next(ln for ln in lines if ln.strip().startswith("horiz_m")).rstrip().endswith(str(len(sel.nonzero()[0])))
    # the notebook frames carry the same: the sigma beside each difference, the fraction per channel
    pytest.importorskip("pandas")
    from strapnav.api import comparison_frame, comparison_stats_frame

    df = comparison_frame(sol, log)
    # every row, the first and the last included (the first was NaN before)
    np.testing.assert_allclose(df["yaw_sd_deg"].to_numpy(), np.degrees(sol.sd_euler[:, 2]), rtol=1e-12)
    np.testing.assert_allclose(df["north_sd_m"].to_numpy(), sol.sd_pos_ned[:, 0], rtol=1e-12)
    assert "horiz_sd_m" not in df
    st = comparison_stats_frame(sol, log)
    assert st.loc["yaw_deg", "in_3sd"] == pytest.approx(got["yaw_deg"]) and np.isnan(st.loc["horiz_m", "in_3sd"])


def test_api_statistics_cover_the_window_of_replay_compare() -> None:
    """DKLA crashes at 239 s. ``comparison_stats_frame`` must end its window 1 s before the
    first violent IMU sample (|gyro| > 10 rad/s or |accel| > 5 g, found here from the
    log's own IMU), as ``replay --compare``, the report and docs/compare.md do; with
    ``until_s=None`` it runs to the end, crash included, and the attitude differences
    grow (the tumble). Before, the API's statistics always ran to the end."""
    pytest.importorskip("pandas")
    from conftest import first_violent_imu_s, shared_log
    from strapnav.api import comparison_frame, comparison_stats_frame
    from strapnav.errors import InputError
    from strapnav.io import open_log

    log = open_log(shared_log("DKLA_log171.bin"), quiet=True)
    first = first_violent_imu_s(log.imu)
    sol = replay(log, FilterParams(), rate_hz=2.0)
    auto = comparison_stats_frame(sol, log)
    assert first - 2.0 < auto.attrs["window"][1] <= first - 1.0 + 0.2, (auto.attrs, first)
    whole = comparison_stats_frame(sol, log, until_s=None)
    assert whole.attrs["window"][1] > first + 0.5
    assert whole.loc["roll_deg", "max"] > 5.0 * auto.loc["roll_deg", "max"]
    assert whole.loc["yaw_deg", "n"] > auto.loc["yaw_deg", "n"]
    fixed = comparison_stats_frame(sol, log, until_s=150.0)
    assert fixed.attrs["window"][1] == pytest.approx(150.0)
    # the time series keeps every row; only its window (attrs) follows until_s
    assert len(comparison_frame(sol, log)) == len(comparison_frame(sol, log, until_s=None))
    assert comparison_frame(sol, log).attrs["window"] == auto.attrs["window"]
    with pytest.raises(InputError, match="until_s"):
        comparison_stats_frame(sol, log, until_s="end")
