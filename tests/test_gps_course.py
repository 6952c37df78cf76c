"""A GPS velocity made of ground speed and a *held* course (the receiver keeps its last
course at low speed): flagged by the readers, fused with the direction's uncertainty."""

from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import shared_log
from strapnav.sensors import GpsSamples, held_course

ERLE = "ERLE_pxf_copter_5-12-2014_218.BIN"


def test_held_course_marks_exact_repeats_only() -> None:
    c = np.radians([10.0, 10.0, 10.0, 10.01, np.nan, np.nan, 20.0, 20.0])
    np.testing.assert_array_equal(held_course(c), [False, True, True, False, False, False, False, True])
    # a stream read one fix at a time passes the course before
    assert held_course(c[:1], previous=c[0])[0]
    assert not held_course(c[:1], previous=math.nan)[0]
    assert held_course(np.empty(0)).shape == (0,)


def test_a_repeat_at_speed_is_a_coincidence_not_a_held_course() -> None:
    """A course quantised to 0.01 deg repeats by chance now and then in flight (a 20-min
    simulated tlog: 8 of 6001 fixes, at 5-8 m/s); receivers hold theirs only at low
    speed, so a repeat at or above HELD_COURSE_MAX_SPEED (3 m/s) is not held."""
    from strapnav.sensors import HELD_COURSE_MAX_SPEED

    c = np.radians([90.0, 90.0, 90.0, 90.0])
    speed = np.array([6.0, 6.0, 0.5, HELD_COURSE_MAX_SPEED])
    np.testing.assert_array_equal(held_course(c, speed=speed), [False, False, True, False])
    assert held_course(c[:1], previous=c[0], speed=np.array([np.nan]))[0]  # speed unknown: held


def test_gps_samples_default_to_no_held_course() -> None:
    g = GpsSamples(np.arange(3, dtype=np.int64), np.zeros(3), np.zeros(3), np.zeros(3), np.full(3, 3))
    assert g.course_held.dtype == np.bool_ and not g.course_held.any()
    assert g.select(np.array([True, False, True])).course_held.shape == (2,)


def test_dataflash_reader_flags_the_held_courses_of_a_real_log() -> None:
    """ERLE copter 218's receiver holds its course below about 1 m/s (MANIFEST: IMU
    50 Hz, GPS 5 Hz): 314.7 deg from the start through the takeoff at 80 s, then the
    24.2 deg it measured at 1.1 m/s. The reader flags exactly the repeats."""
    from strapnav.io import open_log

    g = open_log(shared_log(ERLE), quiet=True).gps
    rep = np.zeros(len(g), dtype=bool)
    rep[1:] = g.course[1:] == g.course[:-1]
    np.testing.assert_array_equal(g.course_held, rep)
    assert 0.5 < g.course_held.mean() < 0.7  # measured 59.6 %
    assert g.speed[g.course_held].max() < 1.0  # all at low speed (measured 0.91 m/s)
    t = g.t_us * 1e-6
    takeoff = (t > 80.0) & (t < 80.7)
    assert g.course_held[takeoff].all() and np.allclose(np.degrees(g.course[takeoff]), 314.7, atol=0.05)
    assert g.speed[takeoff].max() > 0.9


def test_a_ulog_gives_ned_velocity_so_no_course_is_held() -> None:
    """PX4 logs the receiver's NED velocity: its course (cog, held at rest) is not used."""
    from strapnav.io import open_log

    g = open_log(shared_log("PXUT_14_19_29.ulg"), quiet=True).gps
    assert not g.course_held.any()
    rep = g.course[1:] == g.course[:-1]
    assert rep.mean() > 0.5  # its cog is held most of the time (measured 88 %)


def test_tlog_rows_and_a_live_stream_flag_the_same_fixes() -> None:
    """The tlog reader sees all GPS_RAW_INT rows at once, live one at a time with the
    previous course: both flag the same fixes."""
    from strapnav.io.mavlink import gps_from_rows

    rng = np.random.default_rng(3)
    n = 40
    cog = np.radians(np.round(rng.uniform(0, 360, n), 2))
    cog[5:12] = cog[4]  # held
    cog[20] = np.nan  # unknown
    cog[21] = cog[19]  # not a repeat of the fix right before it
    v = np.zeros((n, 12))
    v[:, 3] = 3
    v[:, 4] = rng.uniform(0.0, 2.0, n)
    v[:, 5] = cog
    t = np.arange(n, dtype=np.int64) * 200_000
    whole = gps_from_rows(t, v, 0, "GPS_RAW_INT")
    prev, one = math.nan, []
    for i in range(n):
        g = gps_from_rows(t[i:i + 1], v[i:i + 1], 0, "GPS_RAW_INT", prev)
        prev = float(g.course[0])
        one.append(bool(g.course_held[0]))
    np.testing.assert_array_equal(whole.course_held, one)
    assert whole.course_held[5:12].all() and whole.course_held.sum() == 7


def test_a_held_course_widens_the_horizontal_velocity_noise_only() -> None:
    """Where the course is held, the north/east variance gains speed^2 per axis (the
    direction is unknown); the vertical and the unflagged fixes are untouched."""
    from strapnav.ekf.aiding import gps as gps_source
    from strapnav.ekf.events import Origin
    from strapnav.ekf.state import K_GPS_VEL
    from strapnav.params import FilterParams

    n = 4
    spd = np.array([0.5, 0.5, 0.8, 0.0])
    crs = np.radians([30.0, 30.0, 30.0, 30.0])
    vel = np.stack([spd * np.cos(crs), spd * np.sin(crs), np.full(n, 0.1)], axis=1)
    kw = dict(vel_ned=vel, speed=spd, course=crs, sacc=np.full(n, 0.4))
    args = (np.arange(n, dtype=np.int64) * 200_000, np.full(n, 0.8), np.full(n, 0.15), np.full(n, 100.0),
            np.full(n, 3))
    held = GpsSamples(*args, course_held=held_course(crs), **kw)
    plain = GpsSamples(*args, **kw)
    p = FilterParams()
    origin = Origin(np.array([0.8, 0.15, 100.0]))
    r_held = gps_source.events(held, origin, p)
    r_plain = gps_source.events(plain, origin, p)
    sel_h = r_held.kind == K_GPS_VEL
    sel_p = r_plain.kind == K_GPS_VEL
    rh, rp = r_held.r[sel_h], r_plain.r[sel_p]
    np.testing.assert_array_equal(r_held.z[sel_h], r_plain.z[sel_p])  # the measurement is kept
    np.testing.assert_allclose(rh[:, 2], rp[:, 2])  # vertical: as before
    np.testing.assert_allclose(rh[0, :2], rp[0, :2])  # the first fix measured its course
    np.testing.assert_allclose(rh[1:, :2], rp[1:, :2] + spd[1:, None] ** 2)


@pytest.mark.parametrize("name", [ERLE])
def test_without_compass_a_held_takeoff_course_no_longer_misaligns_the_yaw(name: str) -> None:
    """ERLE copter 218 without its compass: the EKF-GSF fitted its yaw hypotheses to the
    course held through the takeoff and was ready at 88 s 95 deg from ATT with sigma
    15 deg; the filter's yaw was then 17 deg RMS from ATT, and 39 % of its rows within
    3 sigma. With the held fixes' direction uncertain, the bank waits for real motion:
    measured 9.7 deg RMS and 78 % within 3 sigma."""
    import dataclasses

    from strapnav.api import comparison_frame
    from strapnav.io import open_log
    from strapnav.params import FilterParams
    from strapnav.pipeline import replay

    log = open_log(shared_log(name), quiet=True)
    p = FilterParams()
    p.mag.use = False
    sol = replay(dataclasses.replace(log, mag=None), p, rate_hz=10.0)
    assert sol.init.yaw_source == "gsf"
    cmp = comparison_frame(sol, log)
    w = cmp.index.to_numpy() >= cmp.attrs["window"][0]
    dyaw = cmp["yaw_deg"].to_numpy()[w]
    idx = np.searchsorted(sol.t_us * 1e-6, cmp.index.to_numpy()[w]).clip(0, len(sol) - 1)
    sd = np.degrees(sol.sd_euler[idx, 2])
    rms = float(np.sqrt(np.mean(dyaw**2)))
    assert rms < 12.0, f"yaw {rms:.2f} deg RMS from ATT"
    assert np.mean(np.abs(dyaw) <= 3.0 * sd) > 0.7
    # at the alignment the heading is no longer 95 deg off
    att = log.reference["ATT"]
    t0 = sol.t_us[0]
    ref0 = np.interp(t0, att.t_us, np.unwrap(att.euler[:, 2]))
    assert abs(math.remainder(sol.euler[0, 2] - ref0, 2 * math.pi)) < math.radians(30.0)


def test_info_says_how_many_fixes_hold_their_course() -> None:
    """The count, share and top speed info prints are those of the usable fixes whose
    course repeats the previous record's (counted here from the log's courses)."""
    from conftest import run_cli_in_process
    from strapnav.io import open_log

    g = open_log(shared_log(ERLE), quiet=True).gps
    rep = np.zeros(len(g), dtype=bool)
    rep[1:] = g.course[1:] == g.course[:-1]
    good = g.good()
    n_rep, n_good = int((rep & good).sum()), int(good.sum())
    top = float(g.speed[rep & good].max())
    assert 0 < n_rep < n_good
    erle = run_cli_in_process("info", str(shared_log(ERLE)))
    assert erle.returncode == 0, erle.stderr
    line = next(ln for ln in erle.stdout.splitlines() if "GPS course held" in ln)
    assert (f"on {n_rep} of {n_good} usable fixes ({100 * n_rep / n_good:.0f} %), at up to {top:.2f} m/s"
            in line)
    ulog = run_cli_in_process("info", str(shared_log("PXUT_14_19_29.ulg")))
    assert ulog.returncode == 0 and "GPS course held" not in ulog.stdout
