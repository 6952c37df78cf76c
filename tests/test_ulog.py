"""ULog reader: the shared PX4 logs against MANIFEST.md figures, units, clocks,
reference solutions and bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from conftest import shared_log
from strapnav.earth import geodetic_to_ned
from strapnav.errors import InputError
from strapnav.frames import C_nv_b, wrap_pi
from strapnav.io.ulog import quat_to_C_nv_b, read_ulog, sniff_ulog

# /work/shared/data/logs/MANIFEST.md
MANIFEST = {
    "PXRS_esc_status_log.ulg": dict(
        imu_rate=8.6, imu_n=341, dur=44.0, gps_rate=4.5, fix={4: 179}, start=(47.3566, 8.5189),
        att_rate=27.7, lpos_rate=8.0, gpos_rate=2.4, at_rest=False, mag_rate=3.0, baro_rate=2.8,
    ),
    "PXUT_14_19_29.ulg": dict(
        imu_rate=217, imu_n=None, dur=57.6, gps_rate=10, fix={3: 505, 0: 66, 2: 7},
        start=(47.3977, 8.5456), att_rate=31.7, lpos_rate=9.8, gpos_rate=4.9, at_rest=True,
        mag_rate=None, baro_rate=100,
    ),
    "PYULOG_sample_px4_events.ulg": dict(
        imu_rate=250, imu_n=None, dur=31.1, gps_rate=19.2, fix={3: 423, 0: 146, 2: 14},
        start=(47.3977, 8.5456), att_rate=20, lpos_rate=10, gpos_rate=5, at_rest=True,
        mag_rate=14.7, baro_rate=20,
    ),
    "ASCEND_test.ulg": dict(
        imu_rate=188, imu_n=None, dur=33.3, gps_rate=5, fix={4: 165}, start=(33.6417, -117.8255),
        att_rate=20, lpos_rate=10, gpos_rate=5, at_rest=True, mag_rate=2, baro_rate=5,
    ),
}

_cache: dict[str, object] = {}


def _read(name: str):  # noqa: ANN202
    if name not in _cache:
        _cache[name] = read_ulog(shared_log(name))
    return _cache[name]


@pytest.mark.parametrize("name", sorted(MANIFEST))
def test_counts_rates(name: str) -> None:
    m = MANIFEST[name]
    log = _read(name)
    imu = log.imu
    assert imu.rate_hz == pytest.approx(m["imu_rate"], rel=0.01)
    if m["imu_n"]:
        assert len(imu) == m["imu_n"]
    assert log.gps.rate_hz == pytest.approx(m["gps_rate"], rel=0.02)
    assert log.gps.source == "ULog vehicle_gps_position"
    v, c = np.unique(log.gps.fix_type, return_counts=True)
    assert dict(zip(v.tolist(), c.tolist(), strict=True)) == m["fix"]
    span = (log.meta["last_timestamp_us"] - log.meta["start_timestamp_us"]) * 1e-6
    assert span == pytest.approx(m["dur"], abs=0.06)
    assert imu.t_us[0] >= log.meta["start_timestamp_us"]
    assert imu.t_us[-1] <= log.meta["last_timestamp_us"]
    assert log.reference["vehicle_attitude"].rate_hz == pytest.approx(m["att_rate"], rel=0.03)
    assert log.reference["vehicle_local_position"].rate_hz == pytest.approx(m["lpos_rate"], rel=0.03)
    assert log.reference["vehicle_global_position"].rate_hz == pytest.approx(m["gpos_rate"], rel=0.03)
    if m["mag_rate"]:
        assert log.mag.rate_hz == pytest.approx(m["mag_rate"], rel=0.05)
    assert log.baro.rate_hz == pytest.approx(m["baro_rate"], rel=0.05)
    assert log.meta["imus"][0]["samples"] == len(imu)


@pytest.mark.parametrize("name", sorted(MANIFEST))
def test_units_and_clock(name: str) -> None:
    m = MANIFEST[name]
    log = _read(name)
    imu, g = log.imu, log.gps
    good = g.good()
    assert np.degrees(g.lat[good][0]) == pytest.approx(m["start"][0], abs=6e-5)
    assert np.degrees(g.lon[good][0]) == pytest.approx(m["start"][1], abs=6e-5)
    assert g.t_us[good][0] >= imu.t_us[0] - 2_000_000 and g.t_us[-1] <= imu.t_us[-1] + 2_000_000
    assert np.all((g.alt_m[good] > -100) & (g.alt_m[good] < 3000))  # metres AMSL, not mm
    if name == "PXUT_14_19_29.ulg":  # PX4 1.7 SITL: vel_ned_valid = 0 throughout
        assert np.all(np.isnan(g.vel_ned))
    else:
        assert np.all(np.isfinite(g.vel_ned[good]))
        assert np.allclose(np.hypot(g.vel_ned[good, 0], g.vel_ned[good, 1]), g.speed[good])
    assert 0 < np.median(g.hacc[good]) < 5 and 0 <= np.median(g.sacc[good]) < 1
    # integration interval: dt_s in seconds, about the sensor period (<= 1/imu rate)
    dt = np.nanmedian(imu.dt_s)
    assert 0.002 < dt < 0.006
    if m["imu_rate"] > 100:
        assert dt == pytest.approx(1.0 / m["imu_rate"], rel=0.15)
    if m["at_rest"]:
        w = imu.t_us < imu.t_us[0] + 2_000_000
        assert np.linalg.norm(imu.accel[w].mean(axis=0)) == pytest.approx(9.81, abs=0.2)
        assert np.linalg.norm(imu.gyro[w].mean(axis=0)) < 0.05
    else:
        assert 8 < np.linalg.norm(imu.accel.mean(axis=0)) < 12
    for b in log.baros:
        p = b.pressure_pa[np.isfinite(b.pressure_pa)]
        assert p.size == 0 or 80_000 < np.median(p) < 105_000  # Pa (old mbar converted)
    if name != "PXUT_14_19_29.ulg":  # SITL v1.7 simulates a 2 G field
        assert 0.2 < np.median(np.linalg.norm(log.mag.field_b, axis=1)) < 0.7


def test_absolute_clock_kept() -> None:
    log = _read("PYULOG_sample_px4_events.ulg")
    assert 1.70e15 < log.imu.t_us[0] < 1.72e15
    assert 1.70e15 < log.gps.t_us[0] < 1.72e15
    assert log.meta["start_timestamp_us"] > 1.7e15


def test_old_layout_extras() -> None:
    log = _read("PXUT_14_19_29.ulg")
    srcs = [b.source for b in log.baros]
    assert any("sensor_baro" in s and "mbar" in s for s in srcs)
    assert any("baro_alt_meter" in s for s in srcs)
    assert "sensor_combined magnetometer_ga" in log.mag.source
    assert log.mag.calibrated  # PX4's sensors module applied the calibration
    assert log.mag.rate_hz < log.imu.rate_hz  # de-duplicated, not one row per IMU sample
    sb = next(b for b in log.baros if "sensor_baro" in b.source)
    # logged altitude vs ISA altitude from the converted pressure: same within metres
    from strapnav.sensors import pressure_altitude

    assert np.median(np.abs(pressure_altitude(sb.pressure_pa) - sb.alt_m)) < 5


def test_quaternion_convention() -> None:
    euler = np.array([0.3, -0.2, 2.5])
    cr, sr = np.cos(euler[0] / 2), np.sin(euler[0] / 2)
    cp, sp = np.cos(euler[1] / 2), np.sin(euler[1] / 2)
    cy, sy = np.cos(euler[2] / 2), np.sin(euler[2] / 2)
    q = np.array([  # Z-Y-X Euler -> Hamilton quaternion (standard closed form)
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ])
    assert np.allclose(quat_to_C_nv_b(q), C_nv_b(euler), atol=1e-12)


@pytest.mark.parametrize("name", sorted(MANIFEST))
def test_reference(name: str) -> None:
    log = _read(name)
    att = log.reference["vehicle_attitude"]
    lpos = log.reference["vehicle_local_position"]
    px4 = log.reference["PX4"]
    # PX4's own heading in vehicle_local_position vs yaw from our quaternion conversion
    yi = np.searchsorted(att.t_us, lpos.t_us).clip(0, len(att) - 1)
    ok = np.isfinite(lpos.euler[:, 2])
    d = wrap_pi(lpos.euler[ok, 2] - att.euler[yi[ok], 2])
    assert np.median(np.abs(d)) < np.radians(3)
    assert np.all(np.abs(att.euler[:, :2]) < np.radians(45))
    # combined solution: positions near the GPS fixes, velocity equals local position's
    g = log.gps.select(log.gps.good())
    t = g.t_us[(g.t_us > px4.t_us[0]) & (g.t_us < px4.t_us[-1])]
    have = np.isfinite(px4.lat)
    llh = np.stack([np.interp(t, px4.t_us[have], c[have]) for c in (px4.lat, px4.lon, px4.alt_m)], -1)
    gi = np.searchsorted(g.t_us, t)
    e = geodetic_to_ned(llh, g.llh[0]) - geodetic_to_ned(g.llh[gi], g.llh[0])
    assert np.median(np.hypot(e[:, 0], e[:, 1])) < 3.0
    assert np.array_equal(px4.vel_ned, lpos.vel_ned, equal_nan=True)
    assert np.isfinite(px4.euler).all(axis=1).mean() > 0.95


def test_instance_selection() -> None:
    path = shared_log("ASCEND_test.ulg")
    log = read_ulog(path, gps=1)
    assert log.gps.source == "ULog sensor_gps" and log.gps.instance == 1
    assert log.mag.calibrated and "vehicle_magnetometer" in log.mag.source
    with pytest.raises(InputError, match="no IMU instance 3"):
        read_ulog(path, imu=3)


def test_bad_input(tmp_path: Path) -> None:
    data = shared_log("PXRS_esc_status_log.ulg").read_bytes()
    cases = {
        "text.ulg": b"not a ulog\n" * 50,
        "header_only.ulg": data[:16],
        "dataflash.ulg": b"\xa3\x95\x80" + bytes(200),
    }
    for name, content in cases.items():
        p = tmp_path / name
        p.write_bytes(content)
        with pytest.raises(InputError) as exc:
            read_ulog(p)
        assert str(exc.value).startswith(f"{p}: ") and "\n" not in str(exc.value)
    with pytest.raises(InputError, match="cannot read"):
        read_ulog(tmp_path / "missing.ulg")


def test_truncated_ulog_reads_what_is_there(tmp_path: Path) -> None:
    data = shared_log("PXUT_14_19_29.ulg").read_bytes()
    p = tmp_path / "cut.ulg"
    p.write_bytes(data[: len(data) // 2 + 7])
    log = read_ulog(p)
    full = _read("PXUT_14_19_29.ulg")
    assert 0.3 * len(full.imu) < len(log.imu) < 0.7 * len(full.imu)
    assert np.array_equal(log.imu.gyro, full.imu.gyro[: len(log.imu)])


def test_sniff() -> None:
    assert sniff_ulog(shared_log("ASCEND_test.ulg").read_bytes()[:16])
    assert not sniff_ulog(b"ULog")
    assert not sniff_ulog(b"\xa3\x95\x80")
