"""Every shared real/SITL log: `strapnav info` against MANIFEST.md, replay, and the
accuracy gates of the "real flight logs" issue against the autopilot's own estimate.

The expected figures in :data:`MANIFEST` were copied by hand from
``../shared/data/logs/MANIFEST.md`` (which was produced with pymavlink/pyulog, not with
strapnav). Rates there are given to a stated precision ("5 Hz", "49 Hz", "8.6 Hz"), so
a rate matches when it is within 2 % or half a unit of the last stated digit,
whichever is looser (ERLE's GPS: 1,816 samples over 335 s is 5.42 Hz, stated "5 Hz").
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass, field

import numpy as np
import pytest

from conftest import shared_log

# -- MANIFEST.md, by hand ----------------------------------------------------------------


@dataclass(frozen=True)
class Expected:
    fmt: str  # first line of `info`: DataFlash / tlog / ULog
    firmware: str  # substring of the firmware line
    duration_s: float  # IMU span on the boot clock (see notes where it differs from "Duration")
    imu_rate: str
    imu_count: int | None
    n_imus: int
    gps_rate: str
    gps_count: int | None
    fixes: dict[str, int | None]  # info's fix names -> count (None: all samples)
    start: tuple[float, float]  # MANIFEST "Start position" (4 decimals)
    mag_rate: str | None = None  # None: not checked; "absent": the log has none
    baro_rate: str | None = None
    onboard: dict[str, str] = field(default_factory=dict)  # reference name -> rate
    hardware: str | None = None


MANIFEST: dict[str, Expected] = {
    "DKLA_log171.bin": Expected(
        "DataFlash", "APM:Copter V3.3-dev (ae3192b8)", 242.6, "49", 11916, 3, "5", 1199,
        {"3D": 1038, "no fix": 161}, (-35.3624, 149.1659), "9.8", "9.8",
        {"EKF1": "9.8", "AHR2": "9.8", "ATT": "9.8"}),
    "ERLE_pxf_copter_5-12-2014_218.BIN": Expected(
        "DataFlash", "ArduCopter V3.3-dev (834f90e8)", 335.0, "50", 16750, 1, "5", 1816,
        {"3D": 1816}, (42.8538, -2.6450), "10", "10", {"EKF1": "10", "AHR2": "10", "ATT": "10"}),
    "ERLE_pxf_plane_5-12-2014_05_12_2014_E.BIN": Expected(
        "DataFlash", "ArduPlane V3.1.2beta1 (834f90e8)", 767.4, "10", 7675, 1, "5", 4122,
        {"3D": 4121, "no fix": 1}, (42.8539, -2.6450), "absent", "absent",
        {"EKF1": "10", "AHR2": "10", "ATT": "10"}),
    "ALD_log_0036_mechanical_failure.bin": Expected(
        "DataFlash", "APM:Copter V3.4.4-rc1 (65ffe9d7)", 150.7, "25", None, 2, "5", 753,
        {"DGPS": 753}, (38.8312, -6.9463), "10", "10",
        {"NKF1": "10", "AHR2": "10", "ATT": "10", "POS": "10"}),
    "PFC_test_log_centre_position.BIN": Expected(
        "DataFlash", "ArduPlane V4.0.8 (ac9a4b9a)", 85.1, "50", None, 2, "5", 426,
        {"3D": 317, "DGPS": 109}, (51.6418, -2.5260), "9.7", "10",
        {"XKF1": "25", "NKF1": "25", "AHR2": "25", "ATT": "25", "POS": "25"}),
    # streams "~3.8-4.3 Hz"; Duration 207.6 s
    "UAVLV_vtol.tlog": Expected(
        "tlog", "ArduPlane V3.10.0-dev (f2b4e06a)", 207.6, "3.8", None, 2, "3.8", None,
        {"RTK fixed": None}, (-35.3630, 149.1649), None, "3.8",
        {"ATTITUDE+GLOBAL_POSITION_INT": "4.0", "LOCAL_POSITION_NED": "4.0"}),
    # MANIFEST Duration 867.4 s is the tlog's wall-clock span; the autopilot rebooted
    # ("Compass calibrated requires reboot") and strapnav keeps the second boot segment:
    # see test_phx_reboot_segments. duration_s here is that segment's IMU span.
    "PHX_2018-09-17_16-44-06.tlog": Expected(
        "tlog", "APM:Copter V3.5.7 (b11c6af3)", float("nan"), "0.9", None, 3, "0.9", None,
        {}, (49.2574, -123.2432), None, None, {}),
    # MANIFEST Duration 44.0 s is the ULog's span; sensor_combined: 341 samples at 8.6 Hz
    # spans 340 / 8.6 = 39.5 s (see test_pxrs_log_span)
    "PXRS_esc_status_log.ulg": Expected(
        "ULog", "PX4 v1.9.0", 340 / 8.6, "8.6", 341, 1, "4.5", None, {"DGPS": None},
        (47.3566, 8.5189), "3.0", "2.8",
        {"vehicle_attitude": "27.7", "vehicle_local_position": "8.0", "vehicle_global_position": "2.4"},
        hardware="PX4_FMU_V3"),
    "PXUT_14_19_29.ulg": Expected(
        "ULog", "PX4 v1.7.3", 57.6, "217", None, 1, "10", 578,
        {"3D": 505, "no GPS": 66, "2D": 7}, (47.3977, 8.5456), None, "100",
        {"vehicle_attitude": "31.7", "vehicle_local_position": "9.8", "vehicle_global_position": "4.9"},
        hardware="SITL"),
    "PYULOG_sample_px4_events.ulg": Expected(
        "ULog", "PX4 v1.15.0", 31.1, "250", None, 1, "19.2", 583,
        {"3D": 423, "no GPS": 146, "2D": 14}, (47.3977, 8.5456), "14.7", "20",
        {"vehicle_attitude": "20", "vehicle_local_position": "10", "vehicle_global_position": "5"},
        hardware="PX4_SITL"),
    "ASCEND_test.ulg": Expected(
        "ULog", "PX4 v1.15.0", 33.3, "188", None, 1, "5", None, {"DGPS": None},
        (33.6417, -117.8255), "2", "5",
        {"vehicle_attitude": "20", "vehicle_local_position": "10", "vehicle_global_position": "5"},
        hardware="CUBEPILOT_CUBEORANGE"),
}

LOGS = sorted(MANIFEST)

#: (test, log) -> reason: failures seen on the filter as of this file's last change,
#: kept as non-strict xfails so the suite stays green while they are worked on. Remove an
#: entry when its test passes.
KNOWN_FAILURES: dict[tuple[str, str], str] = {}


def logs_for(test: str) -> list:
    return [pytest.param(n, marks=pytest.mark.xfail(strict=False, reason=KNOWN_FAILURES[(test, n)]))
            if (test, n) in KNOWN_FAILURES else n for n in LOGS]


def rate_ok(measured: float, stated: str) -> bool:
    """Within 2 % or half a unit of the stated value's last digit."""
    v = float(stated)
    decimals = len(stated.split(".")[1]) if "." in stated else 0
    return abs(measured - v) <= max(0.02 * v, 0.5 * 10.0**-decimals)


# -- `strapnav info`, in process, parsed ---------------------------------------------------

_SENSOR = re.compile(r"^\s+([* ])(IMU|GPS|MAG|BARO) (\d+)\s+(\d+)\s+([\d.]+) Hz")
_ONBOARD = re.compile(r"^\s{3}(\S+)\s+(\d+) samples\s+([\d.]+) Hz")


@dataclass
class Info:
    text: str
    duration_s: float | None = None
    sensors: dict[tuple[str, int], tuple[bool, int, float]] = field(default_factory=dict)
    fixes: dict[str, int] = field(default_factory=dict)
    first_fix: tuple[float, float] | None = None
    onboard: dict[str, tuple[int, float]] = field(default_factory=dict)


_INFO: dict[str, Info] = {}


def run_info(name: str, capsys: pytest.CaptureFixture) -> Info:
    if name in _INFO:
        return _INFO[name]
    from strapnav.cli import main

    path = shared_log(name)
    capsys.readouterr()
    code = main(["info", str(path)])
    out = capsys.readouterr()
    assert code == 0, out.err
    assert out.err.strip() == "", out.err
    info = Info(out.out)
    in_onboard = False
    for line in out.out.splitlines():
        if m := re.search(r"duration \(IMU\): ([\d.]+) s", line):
            info.duration_s = float(m.group(1))
        if m := _SENSOR.match(line):
            info.sensors[(m.group(2), int(m.group(3)))] = (m.group(1) == "*", int(m.group(4)), float(m.group(5)))
        if m := re.search(r"GPS fixes: (.*); usable", line):
            for part in m.group(1).split(", "):
                k, v = part.rsplit(": ", 1)
                info.fixes[k] = int(v)
        if m := re.search(r"first usable fix: (-?[\d.]+), (-?[\d.]+)", line):
            info.first_fix = (float(m.group(1)), float(m.group(2)))
        if line.startswith("  onboard estimates"):
            in_onboard = True
            continue
        if in_onboard:
            if m := _ONBOARD.match(line):
                info.onboard[m.group(1)] = (int(m.group(2)), float(m.group(3)))
            else:
                in_onboard = False
    _INFO[name] = info
    return info


def primary(info: Info, kind: str) -> tuple[int, float] | None:
    for (k, _), (star, n, rate) in info.sensors.items():
        if k == kind and star:
            return n, rate
    return None


def test_table_covers_every_shared_log(shared_logs_dir) -> None:  # noqa: ANN001
    files = sorted(p.name for p in shared_logs_dir.iterdir()
                   if p.suffix.lower() in (".bin", ".tlog", ".ulg"))
    assert files == LOGS


@pytest.mark.parametrize("name", LOGS)
def test_info_matches_manifest(name: str, capsys: pytest.CaptureFixture) -> None:
    exp = MANIFEST[name]
    info = run_info(name, capsys)
    first_line = info.text.splitlines()[0]
    assert first_line.startswith(f"{name}:") and exp.fmt in first_line
    assert exp.firmware in info.text
    if exp.hardware:
        assert exp.hardware in info.text
    if np.isfinite(exp.duration_s):
        assert info.duration_s == pytest.approx(exp.duration_s, rel=0.02)
    imu = primary(info, "IMU")
    assert imu is not None
    assert rate_ok(imu[1], exp.imu_rate), f"IMU rate {imu[1]} vs MANIFEST {exp.imu_rate}"
    if exp.imu_count is not None:
        assert imu[0] == exp.imu_count
    assert sum(1 for k, _ in info.sensors if k == "IMU") == exp.n_imus
    gps = primary(info, "GPS")
    assert gps is not None
    assert rate_ok(gps[1], exp.gps_rate), f"GPS rate {gps[1]} vs MANIFEST {exp.gps_rate}"
    if exp.gps_count is not None:
        assert gps[0] == exp.gps_count
    if exp.fixes:
        want = {k: (gps[0] if v is None else v) for k, v in exp.fixes.items()}
        assert info.fixes == want
    for kind, stated in (("MAG", exp.mag_rate), ("BARO", exp.baro_rate)):
        got = primary(info, kind)
        if stated == "absent":
            assert got is None, f"{kind} listed but the log has none"
        elif stated is not None:
            assert got is not None and rate_ok(got[1], stated), f"{kind} {got} vs MANIFEST {stated}"
    assert info.first_fix is not None
    assert info.first_fix[0] == pytest.approx(exp.start[0], abs=6e-4)
    assert info.first_fix[1] == pytest.approx(exp.start[1], abs=6e-4)
    for ref, stated in exp.onboard.items():
        assert ref in info.onboard, f"onboard estimate {ref} missing from info"
        rate = info.onboard[ref][1]
        if exp.fmt == "tlog":  # MANIFEST: streams at ~3.8-4.3 Hz
            assert 3.7 <= rate <= 4.4
        else:
            assert rate_ok(rate, stated), f"{ref} at {rate} Hz vs MANIFEST {stated}"
    if imu[1] < 40:
        assert "limits strapdown accuracy" in info.text


def test_phx_reboot_segments(capsys: pytest.CaptureFixture) -> None:
    """PHX: MANIFEST's 867.4 s is the tlog's wall-clock span. The autopilot rebooted
    once (boot clock 225.0 s -> 26.2 s about 28 s of wall time later); info must say so
    and the two boot segments together must account for the MANIFEST duration."""
    info = run_info("PHX_2018-09-17_16-44-06.tlog", capsys)
    m = re.search(r"boot clock reset (\d+) time.*?1: boot ([\d.]+)-([\d.]+) s; 2: boot ([\d.]+)-([\d.]+) s",
                  info.text)
    assert m, info.text
    assert int(m.group(1)) == 1
    spans = [float(m.group(3)) - float(m.group(2)), float(m.group(5)) - float(m.group(4))]
    assert 0.9 * 867.4 <= sum(spans) <= 867.4
    # the kept segment is the longer one (the mission), and info's duration is its span
    assert info.duration_s == pytest.approx(max(spans), abs=1.0)


def test_pxrs_log_span() -> None:
    """PXRS: MANIFEST's Duration (44.0 s) is the ULog's own span; timestamps start
    5,076 s after boot."""
    from strapnav.io import open_log

    log = open_log(shared_log("PXRS_esc_status_log.ulg"), quiet=True)
    span = (log.meta["last_timestamp_us"] - log.meta["start_timestamp_us"]) * 1e-6
    assert span == pytest.approx(44.0, abs=0.1)
    assert log.meta["start_timestamp_us"] * 1e-6 == pytest.approx(5076, abs=1.0)
    assert 5076 <= log.imu.t_us[0] * 1e-6 <= 5076 + 44.0 - 39.5 + 0.5


def test_pyulog_absolute_timestamps() -> None:
    """MANIFEST: PYULOG's timestamps are absolute (~1.71e15 us), not since boot."""
    from strapnav.io import open_log

    log = open_log(shared_log("PYULOG_sample_px4_events.ulg"), quiet=True)
    assert 1.70e15 < log.imu.t_us[0] < 1.72e15


# -- replay, in process --------------------------------------------------------------------

_SOL: dict[str, tuple] = {}


def replayed(name: str, whole: bool = False) -> tuple:  # (log, Solution)
    """The log and its solution; the rows of the log's main boot segment unless ``whole``
    (a log with an autopilot reboot has one aligned run per boot segment)."""
    if name not in _SOL:
        from strapnav.io import open_log
        from strapnav.pipeline import replay

        log = open_log(shared_log(name), quiet=True)
        _SOL[name] = (log, replay(log))
    log, sol = _SOL[name]
    return (log, sol) if whole else (log, sol.main_segment())


def test_reboot_segments_each_aligned_on_their_own_clock() -> None:
    """PHX reboots mid-log: both boot segments are filtered (none dropped), each on its
    own boot clock from its own alignment, in one NED frame."""
    log, sol = replayed("PHX_2018-09-17_16-44-06.tlog", whole=True)
    segs = sol.meta["segments"]
    assert len(log.boot_segments) == 2 and [s["segment"] for s in segs] == [1, 2]
    for sg, seg_log in zip(segs, log.boot_segments, strict=True):
        a, b = sg["rows"]
        t = sol.t_us[a:b]
        assert b - a > 100 and np.all(np.diff(t) > 0) and np.isin(t, seg_log.imu.t_us).all()
        assert sg["main"] == (seg_log is log)
    # each later segment starts with a reset row; one origin for all rows
    assert sol.flags[segs[1]["rows"][0]] & 4
    assert np.abs(sol.ned[:, :2]).max() < 200.0


@pytest.mark.parametrize("name", LOGS)
def test_replay_rows(name: str) -> None:
    log, sol = replayed(name)
    imu_s = log.imu.t_us * 1e-6
    good = log.gps.good()
    assert good.any()
    t_fix = log.gps.t_us[good][0] * 1e-6
    t = sol.t_us * 1e-6
    assert len(sol) > 10
    assert np.all(np.diff(sol.t_us) > 0)
    # rows are IMU epochs on the boot clock
    assert np.isin(sol.t_us, log.imu.t_us).all()
    # cover the log from the first usable fix to its end. Without a magnetometer the
    # heading needs motion, so the start may wait until the vehicle first moves (GPS
    # ground speed > 3 m/s; ERLE plane: on the ground until t = 198 s, no MAG in the log)
    assert t[0] >= t_fix - 2.0
    latest = t_fix + 5.0
    if log.mag is None or len(log.mag) == 0:
        g = log.gps.select(good)
        moving = np.hypot(g.vel_ned[:, 0], g.vel_ned[:, 1]) > 3.0
        if moving.any():
            latest = max(latest, g.t_us[np.argmax(moving)] * 1e-6)
    assert t[0] <= latest, f"solution starts at {t[0]:.1f} s, first fix at {t_fix:.1f} s"
    assert t[-1] >= imu_s[-1] - 1.0
    # output at 50 Hz or every IMU sample when slower
    span = t[-1] - t[0]
    assert (len(sol) - 1) / span == pytest.approx(min(50.0, log.imu.rate_hz), rel=0.15)


@pytest.mark.parametrize("name", logs_for("values"))
def test_replay_values_finite(name: str) -> None:
    _, sol = replayed(name)
    assert np.isfinite(sol.x).all()
    assert np.isfinite(sol.sd).all()
    assert (sol.sd_pos_ned > 0).all() and (sol.sd_vel > 0).all() and (sol.sd_euler > 0).all()
    roll, pitch, yaw = sol.roll, sol.pitch, sol.yaw
    assert (np.abs(roll) <= np.pi).all() and (np.abs(yaw) <= np.pi).all()
    assert (np.abs(pitch) < np.pi / 2).all()
    assert np.isfinite(sol.origin_llh).all()


# the solution must stay with the GPS it fuses: RMS over the run after 10 s
TRACK_H_M = 10.0
TRACK_V_M = 10.0


@pytest.mark.parametrize("name", logs_for("tracks"))
def test_replay_tracks_gps(name: str) -> None:
    from strapnav.earth import geodetic_to_ned

    log, sol = replayed(name)
    g = log.gps.select(log.gps.good())
    t = sol.t_us * 1e-6
    tg = g.t_us * 1e-6
    sel = (tg >= t[0] + 10.0) & (tg <= t[-1])
    assert sel.sum() >= 5
    ned_g = geodetic_to_ned(g.llh[sel], sol.origin_llh)
    ned_s = np.column_stack([np.interp(tg[sel], t, sol.ned[:, i]) for i in range(3)])
    d = ned_s - ned_g
    h = float(np.sqrt(np.mean(d[:, 0] ** 2 + d[:, 1] ** 2)))
    v = float(np.sqrt(np.mean(d[:, 2] ** 2)))
    assert h <= TRACK_H_M and v <= TRACK_V_M, f"strapnav - GPS RMS horizontal {h:.1f} m, vertical {v:.1f} m"


def test_no_usable_fix_raises() -> None:
    """A log whose GPS has no 3D fix: NoUsableData (exit 2 at the CLI), naming the cause."""
    from strapnav.errors import InputError, NoUsableData
    from strapnav.io import open_log
    from strapnav.pipeline import replay

    log = open_log(shared_log("PXUT_14_19_29.ulg"), quiet=True)
    bad = dataclasses.replace(log, gps=log.gps.select(~log.gps.good()))  # fix 0 and 2D only
    assert len(bad.gps) == 66 + 7  # MANIFEST
    with pytest.raises(NoUsableData, match="fix") as exc:
        replay(bad)
    assert isinstance(exc.value, InputError) and exc.value.exit_code == 2


# -- accuracy against the onboard estimate (the gates) --------------------------

#: log -> (until_s, reason). DKLA: violent event at t = 239.1-239.9 s (MANIFEST).
COPTER_GATES = {
    "DKLA_log171.bin": 238.0,
    "ERLE_pxf_copter_5-12-2014_218.BIN": None,
}
#: channel -> threshold (RMS of strapnav - onboard) from the issue
THRESHOLDS = {"roll_deg": 2.0, "pitch_deg": 2.0, "yaw_deg": 5.0, "horiz_m": 3.0, "vel_3d_mps": 0.5}

_CMP: dict[str, object] = {}


def comparison(name: str):  # noqa: ANN201 - Comparison
    if name not in _CMP:
        from strapnav.compare import compare

        log, sol = replayed(name)
        _CMP[name] = compare(sol, log, skip_s=30.0, until_s=COPTER_GATES[name])
    return _CMP[name]


def gate_value(name: str, channel: str) -> tuple[float, int]:
    st = comparison(name).stats()
    if channel == "vel_3d_mps":  # RMS of the norm of the 3-D velocity difference
        ms = sum(st[c][0] ** 2 for c in ("vn_mps", "ve_mps", "vd_mps"))
        return float(np.sqrt(ms)), min(st[c][3] for c in ("vn_mps", "ve_mps", "vd_mps"))
    return st[channel][0], st[channel][3]


@pytest.mark.parametrize("name", sorted(COPTER_GATES))
def test_copter_comparison_window(name: str) -> None:
    """The gates use the onboard estimate over the flight minus 30 s (and DKLA's end)."""
    log, sol = replayed(name)
    cmp = comparison(name)
    assert cmp is not None
    assert cmp.sources["position"] == cmp.sources["velocity"] == "EKF1"
    # attitude: the one the autopilot flew on (ERLE: AHRS_EKF_USE = 0, so the DCM's ATT)
    flew_on = "ATT" if (log.meta.get("params") or {}).get("AHRS_EKF_USE", 1.0) == 0.0 else "EKF1"
    assert cmp.sources["attitude"] == flew_on
    t0, t1 = cmp.window
    assert t0 == pytest.approx(sol.t_us[0] * 1e-6 + 30.0)
    until = COPTER_GATES[name]
    assert t1 == pytest.approx(until if until else sol.t_us[-1] * 1e-6)
    # EKF1 at ~10 Hz: the window holds nearly every onboard sample in it
    n = comparison(name).stats()["roll_deg"][3]
    assert n >= 0.95 * 9.8 * (t1 - t0)


@pytest.mark.parametrize("channel", sorted(THRESHOLDS))
@pytest.mark.parametrize("name", sorted(COPTER_GATES))
def test_copter_gate(name: str, channel: str) -> None:
    value, n = gate_value(name, channel)
    assert n > 100
    assert value <= THRESHOLDS[channel], f"{name} {channel}: RMS {value:.3f} > {THRESHOLDS[channel]}"


@pytest.mark.parametrize(("name", "states"), [("DKLA_log171.bin", "EKF1 (ArduPilot's first EKF) has a z accelerometer"),
                                             ("ERLE_pxf_copter_5-12-2014_218.BIN", "ATT (ArduPilot DCM) has no")])
def test_copter_roll_difference_is_the_tilt_of_the_accelerometer_bias(name: str, states: str) -> None:
    """Neither onboard attitude (EKF1: a z accelerometer bias only; ATT with
    AHRS_EKF_USE = 0: the DCM, none) estimates a horizontal accelerometer bias, so it
    takes strapnav's, 0.18-0.25 m/s^2 on the y axis, for roll: the tilt of that bias
    explains most of the mean roll difference (measured: DKLA -1.07 vs -1.47 deg,
    ERLE copter +1.50 vs +1.43 deg), and the comparison says so."""
    from strapnav.compare import format_stats

    cmp = comparison(name)
    sel = (cmp.t_s >= cmp.window[0]) & (cmp.t_s <= cmp.window[1])
    diff = float(np.nanmean(cmp.diffs["roll_deg"][sel]))
    said = float(np.nanmean(cmp.bias_tilt[sel, 0]))
    assert abs(diff) > 1.0
    assert abs(diff - said) < 0.5 * abs(diff), f"{name}: roll difference {diff:.2f}, bias tilt {said:.2f} deg"
    assert states in format_stats(cmp)[-1]


@pytest.mark.parametrize(("name", "max_yaw"), [("PHX_2018-09-17_16-44-06.tlog", 60.0),
                                              ("PXRS_esc_status_log.ulg", 30.0)])
def test_no_gsf_yaw_reset_on_sparse_imu(name: str, max_yaw: float) -> None:
    """Below 20 Hz (PHX 0.9 Hz, PXRS 8.6 Hz) the GSF's resets are off: with them the
    yaw ended 110 and 150 deg from the autopilot's (RMS), without them 48 and 18 deg
    (loosely bounded, as all attitude on these logs; the limits keep them from flipping)."""
    from strapnav.compare import compare_over_window

    log, sol = replayed(name, whole=True)
    assert sol.yaw_resets == 0
    yaw = compare_over_window(sol, log)[0].stats()["yaw_deg"][0]
    assert yaw <= max_yaw, f"{name}: yaw RMS {yaw:.1f} deg"


def test_erle_copter_yaw_within_3_deg_of_the_dcm() -> None:
    """Issue 9's gate for ERLE (yaw vs ATT <= 3 deg RMS). Its magnetometer sees 0.31
    gauss where the WMM has 0.46, so the earth field starts from the sample's strength
    and inclination (mag.earth_from_measurement); from the WMM's the RMS was 3.85 deg."""
    value, n = gate_value("ERLE_pxf_copter_5-12-2014_218.BIN", "yaw_deg")
    assert n > 100
    assert value <= 3.0, f"ERLE yaw RMS {value:.2f} deg"


#: ``strapnav tune ALD_log_0036_mechanical_failure.bin -j 2`` (the fit of 2026-12-18:
#: 783 evaluations, NLL -1077.5 -> -8664.4, no value on a bound; the motion terms set to
#: 0 as tune does; ``gps.bias_sigma_v`` not determined, kept at its default)
ALD_TUNED = {"imu.accel_noise": 0.08506, "imu.gyro_noise": 0.002509, "imu.accel_bias_walk": 0.007811,
             "imu.gyro_bias_walk": 0.000209, "imu.accel_motion": 0.0, "imu.gyro_motion": 0.0,
             "gps.pos_scale": 0.00291, "gps.vel_scale": 0.3027, "gps.bias_sigma_h": 0.4799,
             "gps.bias_sigma_v": 1.122, "gps.bias_tau_s": 1484.0, "mag.heading_sigma": 0.02435,
             "baro.sigma": 0.2365, "gps.delay_s": 0.0334, "mag.delay_s": 0.0676,
             "mag.soft_iron_half_diff": -0.06529, "mag.soft_iron_xy": -0.03762}


def _tuned(values: dict) -> object:
    """FilterParams with ``values`` set as a ``tune`` params file has them: the fitted
    GPS delay and the measured compass lag, not the log's (``delay_auto`` off)."""
    from strapnav.params import FilterParams
    from strapnav.tuning.fit import set_param

    p = FilterParams()
    for k, v in values.items():
        p = set_param(p, k, v)
    p.gps.delay_auto = p.mag.delay_auto = False
    return p


def test_ald_yaw_within_2_deg_of_ekf2_after_tune() -> None:
    """Issue 9's gate for ALD_0036 (yaw vs NKF1 <= 2 deg RMS over docs/compare.md's
    window) holds with the parameters ``strapnav tune`` fits on the log: 1.32 deg (1.49
    without the soft iron it fits, -6.5 % / -3.8 %), 2.78 with the defaults. Most of it
    is the GPS delay: the fit puts it at 33 ms (1-sigma
    2 ms; 220 ms, the autopilot's u-blox lag that replay takes by default, is worse by
    delta NLL 2040), and in a turn a delay error turns the velocity like a heading
    error. Measured one at a time (before the compass lag was compensated): the delay
    alone 2.03 deg, the motion terms at 0 alone 2.26. Horizontal position stays within
    0.5 m of the autopilot's. The fit measures the compass lag at 67.6 ms."""
    from strapnav.compare import compare_over_window
    from strapnav.io import open_log
    from strapnav.pipeline import replay

    log = open_log(shared_log("ALD_log_0036_mechanical_failure.bin"), quiet=True)
    sol = replay(log, _tuned(ALD_TUNED))
    st = compare_over_window(sol, log)[0].stats()
    assert st["yaw_deg"][3] > 1000
    assert st["yaw_deg"][0] <= 2.0, f"ALD yaw vs NKF1 {st['yaw_deg'][0]:.2f} deg RMS after tune"
    assert st["horiz_m"][0] <= 0.5


def test_a_burst_of_rejected_velocity_fixes_is_not_a_wrong_heading() -> None:
    """With the velocity sigma ``tune`` fits on ERLE copter (``gps.vel_scale`` 0.19), its
    GPS velocity disagrees with the filter for about 3 s at 360-364 s (NIS per dof 7-59,
    most fixes rejected) while the filter's yaw is within 2 deg of the autopilot's and
    the GSF's 11 deg away. The GPS-velocity detector used to take that for a wrong
    heading (3 emergency resets, the compass dropped after the first, yaw vs ATT 3.56 deg
    RMS); it now needs PX4 EKF2's 25 deg between the GSF and the filter."""
    from strapnav.compare import compare
    from strapnav.ekf.state import K_GPS_VEL
    from strapnav.io import open_log
    from strapnav.params import FilterParams
    from strapnav.pipeline import replay

    name = "ERLE_pxf_copter_5-12-2014_218.BIN"
    log = open_log(shared_log(name), quiet=True)
    p = FilterParams()
    p.gps.vel_scale = 0.1921
    sol = replay(log, p)
    inn = sol.innovations
    t = inn.t_us * 1e-6
    burst = (inn.kind == K_GPS_VEL) & (t > 360.5) & (t < 363.5)
    assert np.count_nonzero(~inn.accepted[burst]) >= 10  # the burst is there
    assert sol.yaw_resets == 0
    yaw = compare(sol, log, skip_s=30.0).stats()["yaw_deg"][0]
    assert yaw <= 3.3, f"yaw vs ATT {yaw:.2f} deg RMS"

#: ``strapnav tune ERLE_pxf_copter_5-12-2014_218.BIN`` (default tunables, session 26's fit:
#: 1306 evaluations, NLL 6952.8 -> -11807.5): a GPS white part of about 3 mm
#: (``gps.pos_scale`` at the edge of what the logs determine), the rest of the GPS error
#: in its Gauss-Markov state
ERLE_TUNED = {"imu.accel_noise": 0.1432, "imu.gyro_noise": 0.004917, "imu.accel_motion": 0.0,
              "imu.gyro_motion": 0.0, "gps.pos_scale": 0.002132, "gps.vel_scale": 0.2166,
              "gps.bias_sigma_h": 1.261, "gps.bias_sigma_v": 1.404, "gps.bias_tau_s": 449.4,
              "mag.heading_sigma": 0.07535, "baro.sigma": 0.2514, "gps.delay_s": 0.1081,
              "mag.delay_s": 0.0385, "mag.soft_iron_half_diff": -0.04224, "mag.soft_iron_xy": 0.04012}


def test_a_tuned_set_does_not_diverge_at_takeoff_on_a_height_disagreement() -> None:
    """ERLE copter with the set ``tune`` fits on it. At takeoff (95.1 s) its fixes climb
    away from the filter's barometer-held height (2.7 m against a sigma of 0.22 m) and
    go 1.4 m east. After 1 s of rejected fixes variance is added where the fix
    disagrees: here only vertically, to the GPS down error state, since the barometer
    still agrees with the filter. One widening is enough: the next fix is fused, the
    horizontal sigma is the same before and after (no false certainty), and the
    filter does not re-initialise. Widening all position and velocity rows by the
    3-dof NIS, as before, left the height rejected and compounded the horizontal sigma
    to 443 m by 97.3 s, where the divergence test re-initialised the filter; scaling
    rows per part took the horizontal sigma from 1.25 m to 0.15 m with one fix."""
    from strapnav.ekf.state import FLAG_GPS_INFLATED, K_GPS_POS
    from strapnav.io import open_log
    from strapnav.pipeline import replay

    log = open_log(shared_log("ERLE_pxf_copter_5-12-2014_218.BIN"), quiet=True)
    sol = replay(log, _tuned(ERLE_TUNED), smooth=False)
    assert sol.meta["reinit_s"] == []
    t = sol.time_s
    widened = t[(sol.flags & FLAG_GPS_INFLATED) != 0]
    assert 1 <= widened.size <= 6 and np.count_nonzero((widened > 95.0) & (widened < 100.0)) == 1
    w = widened[0]
    inn = sol.innovations
    ti = inn.t_us * 1e-6
    ok = ti[(inn.kind == K_GPS_POS) & inn.accepted]
    assert ok[ok > w - 0.3].min() < w + 0.5  # the next fix (the widening runs at a rejected fix)
    sd_h = np.hypot(sol.sd_pos_ned[:, 0], sol.sd_pos_ned[:, 1])
    before, after = sd_h[t < w][-1], sd_h[(t > w + 0.5) & (t < w + 1.0)]
    assert np.all(after > 0.9 * before) and sd_h[t > 90.0].max() < 5.0


#: ``strapnav tune DKLA_log171.bin`` (default tunables, session 26): a GPS velocity of
#: 1.6 mm/s (tune warns of it), the GPS error almost all in its Gauss-Markov state
DKLA_TUNED = {"imu.accel_noise": 0.1967, "imu.gyro_noise": 0.01307, "imu.accel_motion": 0.0,
              "imu.gyro_motion": 0.0, "gps.pos_scale": 0.001121, "gps.vel_scale": 0.005219,
              "gps.bias_sigma_h": 5.476, "gps.bias_sigma_v": 2.062, "gps.bias_tau_s": 2474.0,
              "mag.heading_sigma": 0.004538, "baro.sigma": 0.3673, "gps.delay_s": 0.2389,
              "mag.delay_s": 0.0353}


def test_a_widening_opens_the_height_when_the_barometer_disagrees_too() -> None:
    """DKLA with the set ``tune`` fits on it: at arming (73-75.6 s) the filter's own
    height runs 9 m below both GPS and the barometer, so both are rejected. The widening
    then adds the variance to the height (not to the GPS down error state, as when the
    barometer still agrees with the filter), and the next fix brings it back: the
    height is within 1 m of GPS's within 2 s and stays with EKF1's (1.5 m RMS over
    docs/compare.md's window). Put into the GPS error state, the 9 m stayed there for
    the whole flight, 9.4 m RMS from EKF1. (Scaling the rows by the 3-dof NIS, as
    before: 1.93 m down, 1.33 m horizontal RMS; now 0.90 and 0.61 m.)"""
    from strapnav.compare import compare_over_window
    from strapnav.io import open_log
    from strapnav.pipeline import replay

    log = open_log(shared_log("DKLA_log171.bin"), quiet=True)
    sol = replay(log, _tuned(DKLA_TUNED), smooth=False)
    t, g, b = sol.time_s, log.gps, log.baro
    gps_down = sol.origin_llh[2] - np.interp(t, g.t_us * 1e-6, g.alt_m)
    baro_down = -np.interp(t, b.t_us * 1e-6, b.alt_m)
    off = sol.ned[:, 2] - gps_down
    i = np.searchsorted(t, 75.4)
    assert off[i] > 5.0 and sol.ned[i, 2] - baro_down[i] > 5.0
    after = (t > 77.0) & (t < 90.0)
    assert np.abs(off[after]).max() < 1.0
    st = compare_over_window(sol, log)[0].stats()
    assert st["down_m"][0] < 1.5 and st["horiz_m"][0] < 1.0


def test_after_a_crash_sigma_and_flags_tell_the_truth() -> None:
    """DKLA tumbles at 239.1 s (|gyro| > 10 rad/s, |accel| ~108 m/s^2) and lies on the
    ground after it. The solution must not run away from GPS while claiming metres:
    every row after the crash is within 5 sigma (plus the fix's own accuracy) of GPS, or
    it says why (a reset, violent-motion, coasting or widened-sigma flag), and the summary
    names what happened."""
    from strapnav.earth import geodetic_to_ned
    from strapnav.ekf.state import FLAG_GPS_COAST, FLAG_GPS_INFLATED, FLAG_RESET, FLAG_VIOLENT
    from strapnav.output import summary_lines

    log, sol = replayed("DKLA_log171.bin")
    g = log.gps.select(log.gps.good())
    tg = g.t_us * 1e-6
    ned_g = geodetic_to_ned(g.llh, sol.origin_llh)
    t = sol.t_us * 1e-6
    after = t > 239.1
    assert after.sum() > 500
    gn = np.interp(t[after], tg, ned_g[:, 0])
    ge = np.interp(t[after], tg, ned_g[:, 1])
    dist = np.hypot(sol.ned[after, 0] - gn, sol.ned[after, 1] - ge)
    sd_h = np.hypot(sol.sd_pos_ned[after, 0], sol.sd_pos_ned[after, 1])
    hacc = np.interp(t[after], tg, np.where(np.isfinite(g.hacc), g.hacc, 2.0))
    told = (sol.flags[after] & (FLAG_RESET | FLAG_VIOLENT | FLAG_GPS_INFLATED | FLAG_GPS_COAST)) != 0
    ok = (dist <= 5.0 * sd_h + 3.0 * hacc) | told
    # the rest is the first second of each spell of rejections (gps.inflate_after_s),
    # before sigma is widened: 0.7 s in two spells, up to 33 m
    assert ok.mean() >= 0.93, f"{100 * (1 - ok.mean()):.1f} % of rows after the crash off GPS, unflagged"
    assert dist.max() < 60.0  # (it ran 300 m away before sigma followed the innovations)
    assert any("violent motion beyond the IMU model" in ln for ln in summary_lines(sol, log))


def test_after_a_crash_without_compass_the_yaw_is_unknown() -> None:
    """Without its compass, nothing tells DKLA's heading after the crash: it lies still
    on the ground. The yaw sigma must say so (>= 46 deg, the filter's "unknown" level,
    on every row from a second after the tumble), and the GSF must not claim a heading
    either. Before, the GSF bank went on through the tumble (or, in the re-initialised
    filter, aligned its tilt mid-roll), grew ready at rest and reset the yaw:
    80-160 deg from EKF1 with sigma 1.7-3.1 deg."""
    import dataclasses

    from strapnav.compare import compare
    from strapnav.ekf.aiding import YAW_UNKNOWN_SIGMA
    from strapnav.params import FilterParams
    from strapnav.pipeline import replay

    log, _ = replayed("DKLA_log171.bin")
    p = FilterParams()
    p.mag.use = False
    sol = replay(dataclasses.replace(log, mag=None), p, rate_hz=10.0)
    t = sol.t_us * 1e-6
    after = t > 241.0
    assert after.sum() > 100
    assert np.all(sol.sd_euler[after, 2] >= YAW_UNKNOWN_SIGMA)
    assert np.all(~(sol.gsf[after, 1] < np.radians(15.0)))  # not ready (NaN before it starts)
    # before the crash the run is the usual one: within 3 deg of EKF1 (measured 2.09)
    yaw = compare(sol, log, skip_s=30.0, until_s=238.0).stats()["yaw_deg"][0]
    assert yaw < 3.0


def test_through_the_crash_the_rows_do_not_depend_on_the_output_rate() -> None:
    """DKLA's crash makes the filter diverge and re-initialise (twice). The divergence
    test runs at the covariance epochs, so at 10 Hz the filter re-initialises at the
    same steps as at the default 50 Hz, and every 10-Hz row is the 50-Hz run's row at
    that step, bit for bit, before the crash and after it. (With the test at output
    rows only, the 10-Hz run re-initialised later and its roll after the crash was up
    to 50 deg from the 50-Hz run's.)"""
    from strapnav.pipeline import replay

    log, sol = replayed("DKLA_log171.bin", whole=True)
    s10 = replay(log, rate_hz=10.0)
    assert len(sol.meta["reinit_s"]) == 2
    assert s10.meta["reinit_s"] == sol.meta["reinit_s"]
    _, i, j = np.intersect1d(s10.t_us, sol.t_us, return_indices=True)
    assert i.size == len(s10) > 2000
    np.testing.assert_array_equal(s10.x[i], sol.x[j])
    np.testing.assert_array_equal(s10.sd[i], sol.sd[j])


def test_gps_vertical_velocity_bias_check(capsys: pytest.CaptureFixture) -> None:
    """strapnav.ekf.aiding.gps.vertical_velocity_bias: the receiver's vertical velocity
    against its own altitude. On a simulated flight (white velocity noise 0.1 m/s,
    Gauss-Markov altitude error) it finds nothing; with 0.08 m/s added to v_down it finds
    that, also with a 5-s gap in the fixes (two stretches). ERLE copter's receiver
    reads 7 cm/s: its v_down integrates to 26 m of descent while the GPS altitude and
    the barometer moved 2 m and 0.3 m (measured by hand from the log), and `info`
    says so."""
    from strapnav.ekf.aiding.gps import vertical_velocity_bias
    from strapnav.sim import simulate

    gps = simulate("multirotor", seed=2, duration_s=180.0, imu_rate_hz=50.0).log.gps
    bias0, used = vertical_velocity_bias(gps)
    assert abs(bias0) < 0.01 and used > 170
    vel = gps.vel_ned.copy()
    vel[:, 2] += 0.08
    biased = dataclasses.replace(gps, vel_ned=vel)
    assert vertical_velocity_bias(biased)[0] == pytest.approx(0.08 + bias0, abs=0.002)
    t = biased.t_us * 1e-6
    gapped = biased.select((t < 60) | (t > 65))
    b, used = vertical_velocity_bias(gapped)
    # shorter stretches see more of the altitude's 1.5-m, 30-s Gauss-Markov wander
    assert b == pytest.approx(0.08, abs=0.02) and used < 176
    assert vertical_velocity_bias(gps.select(t < 30)) is None  # too short to tell

    erle = run_info("ERLE_pxf_copter_5-12-2014_218.BIN", capsys).text
    m = re.search(r"GPS vertical velocity against the GPS altitude: \+([\d.]+) cm/s", erle)
    assert m and 6.0 < float(m.group(1)) < 8.5
    assert "vertical velocity and altitude disagree" in erle
    assert "the barometer agrees, so replay removes it" in erle  # tests/test_gps_down_bias.py
    plane = run_info("ERLE_pxf_plane_5-12-2014_05_12_2014_E.BIN", capsys).text  # no barometer
    assert "disagree" in plane and "not confirmed by a barometer" in plane
    dkla = run_info("DKLA_log171.bin", capsys).text
    assert "GPS vertical velocity against" in dkla and "disagree" not in dkla


@pytest.mark.parametrize(("name", "max_rms", "min_within"), [
    ("ERLE_pxf_copter_5-12-2014_218.BIN", 9.4, 0.95),
    ("ALD_log_0036_mechanical_failure.bin", 1.15, 0.99),
])
def test_without_compass_a_hover_does_not_make_the_yaw_surer_than_the_gsf(name: str, max_rms: float,
                                                                          min_within: float) -> None:
    """Without the compass the filter's heading in a hover comes only from the GSF bank,
    whose yaw drifts there with the same gyro. Fused every second, the bank used to pin
    the filter's yaw sigma at the 4-deg floor while ERLE copter's yaw drifted 8-17 deg
    off on a gyro-z bias it cannot see: 9.73 deg RMS from ATT with 77.7 % of rows
    within 3 sigma. In a hover the update now leaves the yaw variance at least
    min(before, (0.75 sigma_GSF)^2): measured 9.03 deg and 96.2 %; ALD_0036 1.32 ->
    0.97 deg (100 %), over docs/compare.md's windows."""
    from strapnav.compare import compare_over_window
    from strapnav.io import open_log
    from strapnav.params import FilterParams
    from strapnav.pipeline import replay

    log = open_log(shared_log(name), quiet=True)
    p = FilterParams()
    p.mag.use = False
    sol = replay(log, p, rate_hz=10.0)
    c, _ = compare_over_window(sol, log)
    rms = c.stats()["yaw_deg"][0]
    assert rms <= max_rms, f"{name}: yaw {rms:.2f} deg RMS from the onboard estimate"
    sel = (c.t_s >= c.window[0]) & (c.t_s <= c.window[1]) & np.isfinite(c.diffs["yaw_deg"])
    sd = np.degrees(np.interp(c.t_s[sel], sol.t_us * 1e-6, sol.sd_euler[:, 2]))
    within = np.mean(np.abs(c.diffs["yaw_deg"][sel]) <= 3.0 * sd)
    assert within >= min_within, f"{name}: {within:.1%} of rows within 3 sigma"
