"""MAVLink .tlog reader and MAVLink -> sensor mapping.

Synthetic tlogs are written here with pymavlink's own packers, so expected values are
known exactly; real tlogs are checked against the shared MANIFEST figures and against
independent physics (gravity, Earth field, barometric vs GPS altitude, onboard EKF).
"""

from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2

from conftest import shared_log
from strapnav.earth import geodetic_to_ned
from strapnav.errors import InputError
from strapnav.io.mavlink import GRAVITY_MSS, MavlinkSensorMapper
from strapnav.io.tlog import iter_tlog, read_tlog, sniff_tlog

UAVLV = "UAVLV_vtol.tlog"
PHX = "PHX_2018-09-17_16-44-06.tlog"

# ------------------------------------------------------------------------------------
# synthetic tlog writing


class TlogWriter:
    """Records of (UNIX us arrival, packed MAVLink packet), as a GCS writes them."""

    def __init__(self, sysid: int = 1, compid: int = 1) -> None:
        self.records: list[bytes] = []
        self.links: dict[tuple[int, int], mav2.MAVLink] = {}
        self.sysid, self.compid = sysid, compid

    def add(self, t_arr_us: int, msg: mav2.MAVLink_message, sysid: int | None = None,
            mavlink1: bool = False) -> None:
        key = (sysid or self.sysid, self.compid)
        link = self.links.get(key)
        if link is None:
            link = self.links[key] = mav2.MAVLink(None, srcSystem=key[0], srcComponent=key[1])
        pkt = msg.pack(link, force_mavlink1=mavlink1)
        link.seq = (link.seq + 1) % 256
        self.records.append(struct.pack(">Q", int(t_arr_us)) + pkt)

    def write(self, path: Path) -> Path:
        path.write_bytes(b"".join(self.records))
        return path


HB_QUAD = dict(type=2, autopilot=3, base_mode=81, custom_mode=0, system_status=3, mavlink_version=3)
UNIX0 = 1_700_000_000_000_000  # the autopilot's UNIX time at boot (from GPS)
GCS_SKEW = 16_000_000  # the GCS clock runs 16 s ahead of GPS UTC
LAT0, LON0, ALT0 = -35.3632621, 149.1652374, 584.09


def _latency(rng: np.random.Generator) -> int:
    return int(rng.uniform(20_000, 400_000))


def synthetic_flight(w: TlogWriter, boot0_us: int = 100_000_000, seconds: float = 20.0,
                     gps_time: str = "unix", system_time: bool = True, seed: int = 1,
                     gcs_noise: bool = True) -> dict[str, list]:
    """HIGHRES_IMU 50 Hz, GPS_RAW_INT 5 Hz, SYSTEM_TIME 1 Hz, ATTITUDE 10 Hz on boot
    times boot0_us + k*dt, arriving at UNIX0 + GCS_SKEW + boot + random latency."""
    rng = np.random.default_rng(seed)
    truth: dict[str, list] = {"imu_t": [], "gps_t": [], "gps_lat": [], "att_t": []}
    arr0 = UNIX0 + GCS_SKEW
    w.add(arr0 + boot0_us - 500_000, mav2.MAVLink_heartbeat_message(**HB_QUAD))
    if gcs_noise:
        w.add(arr0 + boot0_us - 400_000, mav2.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3), sysid=255)
    n = int(seconds * 50)
    events = []
    for k in range(n):
        tb = boot0_us + k * 20_000
        events.append((tb, "imu", k))
        if k % 10 == 0:
            events.append((tb + 1, "gps", k // 10))
        if k % 5 == 0:
            events.append((tb + 2, "att", k // 5))
        if k % 50 == 0 and system_time:
            events.append((tb + 3, "sys", k // 50))
    for tb, kind, k in events:
        ta = arr0 + tb + _latency(rng)
        if kind == "imu":
            tt = k * 0.02
            acc = (0.1 * math.sin(tt), 0.2, -GRAVITY_MSS)
            gyr = (0.01, 0.02 * math.cos(tt), -0.03)
            w.add(ta, mav2.MAVLink_highres_imu_message(
                tb, *acc, *gyr, 0.2, 0.05, -0.45, 1013.25, 0.0, 0.0, 25.0, 0x1FFF, 0))
            truth["imu_t"].append(tb)
        elif kind == "gps":
            lat = LAT0 + 1e-5 * k
            t_fix = tb - 80_000  # the fix is a little older than the message
            stamp = {"unix": UNIX0 + t_fix, "boot": t_fix, "zero": 0,
                     "gpsepoch": UNIX0 + t_fix - 315_964_800_000_000 + 18_000_000}[gps_time]
            w.add(ta, mav2.MAVLink_gps_raw_int_message(
                stamp, 3, round(lat * 1e7), round(LON0 * 1e7), round(ALT0 * 1000), 121, 200,
                550, 9000, 12, alt_ellipsoid=round((ALT0 + 20.0) * 1000), h_acc=1500,
                v_acc=0, vel_acc=300))
            truth["gps_t"].append(t_fix)
            truth["gps_lat"].append(round(lat * 1e7) * 1e-7)
        elif kind == "att":
            w.add(ta, mav2.MAVLink_attitude_message(tb // 1000, 0.01, -0.02, 1.0, 0, 0, 0))
            truth["att_t"].append((tb // 1000) * 1000)
        else:
            w.add(ta, mav2.MAVLink_system_time_message(UNIX0 + (tb // 1000) * 1000, tb // 1000))
    return truth


# ------------------------------------------------------------------------------------
# synthetic: clock mapping


def test_unix_epoch_gps_mapped_with_system_time(tmp_path: Path) -> None:
    w = TlogWriter()
    truth = synthetic_flight(w, gps_time="unix")
    log = read_tlog(w.write(tmp_path / "f.tlog"))
    # IMU boot stamps are kept exactly; GPS UNIX stamps land exactly on the boot clock
    np.testing.assert_array_equal(log.imu.t_us, truth["imu_t"])
    np.testing.assert_array_equal(log.gps.t_us, truth["gps_t"])
    np.testing.assert_allclose(np.degrees(log.gps.lat), truth["gps_lat"], rtol=0, atol=1e-12)
    assert log.meta["gps_time"] == "unix (mapped with SYSTEM_TIME)"
    assert log.meta["unix_minus_boot_us"] == UNIX0
    assert log.meta["sysid"] == 1 and log.meta["other_sysids"] == {255: 1}
    assert log.imu.source == "HIGHRES_IMU" and log.gps.source == "GPS_RAW_INT"
    assert not log.warnings


def test_unix_epoch_gps_without_system_time_uses_arrival(tmp_path: Path) -> None:
    w = TlogWriter()
    truth = synthetic_flight(w, gps_time="unix", system_time=False)
    log = read_tlog(w.write(tmp_path / "f.tlog"))
    err = log.gps.t_us - np.asarray(truth["gps_t"])
    # without SYSTEM_TIME only arrival can be used: off by link latency (0.02-0.4 s,
    # plus the 80 ms fix age), never by the 16 s GCS clock skew
    assert len(log.gps) == len(truth["gps_t"])
    assert np.all(np.abs(err) < 500_000), err
    assert log.meta["gps_time"] == "unix (mapped by arrival)"


@pytest.mark.parametrize("kind", ["zero", "gpsepoch"])
def test_junk_gps_stamps_fall_back_to_arrival(tmp_path: Path, kind: str) -> None:
    w = TlogWriter()
    truth = synthetic_flight(w, gps_time=kind)
    log = read_tlog(w.write(tmp_path / "f.tlog"))
    err = log.gps.t_us - np.asarray(truth["gps_t"])
    assert len(log.gps) == len(truth["gps_t"])
    assert np.all(np.abs(err) < 500_000)
    assert any("timed by arrival" in x for x in log.warnings)


def test_boot_time_gps_kept(tmp_path: Path) -> None:
    w = TlogWriter()
    truth = synthetic_flight(w, gps_time="boot")
    log = read_tlog(w.write(tmp_path / "f.tlog"))
    np.testing.assert_array_equal(log.gps.t_us, truth["gps_t"])
    assert log.meta["gps_time"] == "boot"


def test_reboot_gives_every_boot_segment(tmp_path: Path) -> None:
    w = TlogWriter()
    first_truth = synthetic_flight(w, boot0_us=300_000_000, seconds=5.0, seed=1)
    # the autopilot reboots; its boot clock restarts at 20 s while the GCS clock goes on
    w2 = TlogWriter()
    second = synthetic_flight(w2, boot0_us=20_000_000, seconds=12.0, seed=2, gcs_noise=False)
    shift = (UNIX0 + GCS_SKEW + 306_000_000) - (UNIX0 + GCS_SKEW + 20_000_000 - 600_000)
    recs = []
    for r in w2.records:
        ta = struct.unpack(">Q", r[:8])[0] + shift
        recs.append(struct.pack(">Q", ta) + r[8:])
    path = tmp_path / "reboot.tlog"
    path.write_bytes(b"".join(w.records + recs))
    log = read_tlog(path)
    # the main segment is the longest; each segment keeps its own boot clock
    np.testing.assert_array_equal(log.imu.t_us, second["imu_t"])
    assert any("boot clock reset 1 time" in x and "2 boot segments" in x and "use segment 2" in x
               for x in log.warnings)
    assert len(log.boot_segments) == 2 and log.boot_segments[1] is log
    first = log.boot_segments[0]
    np.testing.assert_array_equal(first.imu.t_us, first_truth["imu_t"])
    np.testing.assert_array_equal(first.gps.t_us, first_truth["gps_t"])
    # the GPS of each segment is UNIX-stamped and maps with that segment's SYSTEM_TIME
    np.testing.assert_array_equal(log.gps.t_us, second["gps_t"])


def test_gcs_clock_step_is_not_a_reboot(tmp_path: Path) -> None:
    w = TlogWriter()
    truth = synthetic_flight(w, gps_time="zero", seconds=10.0)
    # the ground station's clock is stepped back 60 s (NTP) half-way through
    half = len(w.records) // 2
    for i in range(half, len(w.records)):
        r = w.records[i]
        ta = struct.unpack(">Q", r[:8])[0] - 60_000_000
        w.records[i] = struct.pack(">Q", ta) + r[8:]
    log = read_tlog(w.write(tmp_path / "step.tlog"))
    np.testing.assert_array_equal(log.imu.t_us, truth["imu_t"])
    assert not any("reset" in x for x in log.warnings)
    assert log.meta["gcs_clock_steps"] == 1
    # GPS timed by arrival stays right on both sides of the step
    assert np.all(np.abs(log.gps.t_us - np.asarray(truth["gps_t"])) < 500_000)


def test_junk_imu_stamp_dropped(tmp_path: Path) -> None:
    w = TlogWriter()
    truth = synthetic_flight(w, seconds=4.0)
    # replace one HIGHRES_IMU with a copy whose stamp is 500 s off
    idx = [i for i, r in enumerate(w.records) if r[8] == 0xFD and r[8 + 7] == 105][20]
    ta = struct.unpack(">Q", w.records[idx][:8])[0]
    w.records[idx] = b""
    w.add(ta, mav2.MAVLink_highres_imu_message(
        truth["imu_t"][20] + 500_000_000, 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0x3F, 0))
    w.records.insert(idx, w.records.pop())
    log = read_tlog(w.write(tmp_path / "f.tlog"))
    expect = np.delete(np.asarray(truth["imu_t"]), 20)
    np.testing.assert_array_equal(log.imu.t_us, expect)
    assert any("HIGHRES_IMU 1" in x for x in log.warnings)


def test_raw_imu_32bit_micros_wrap_unwrapped() -> None:
    m = MavlinkSensorMapper()
    link = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    hb = mav2.MAVLink_heartbeat_message(**HB_QUAD)
    hb.pack(link)
    t_arr0 = UNIX0
    m.add(_decoded(hb, link), t_arr0)
    boot0 = (1 << 32) - 2_000_000  # 2 s before the 32-bit microsecond counter wraps
    expect = []
    for k in range(40):
        tb = boot0 + k * 100_000
        expect.append(tb)
        raw = tb % (1 << 32)
        msg = mav2.MAVLink_raw_imu_message(raw, 0, 0, -1000, 0, 0, 0, 0, 0, 0)
        m.add(_decoded(msg, link), t_arr0 + tb + 50_000)
        att = mav2.MAVLink_attitude_message(tb // 1000, 0, 0, 0, 0, 0, 0)
        m.add(_decoded(att, link), t_arr0 + tb + 60_000)
        m.add(_decoded(mav2.MAVLink_gps_raw_int_message(tb, 3, 1, 1, 0, 0, 0, 0, 0, 0), link),
              t_arr0 + tb + 70_000)
    log = m.build()
    np.testing.assert_array_equal(log.imu.t_us, expect)
    assert not any("reset" in x for x in log.warnings)


def _decoded(msg: mav2.MAVLink_message, link: mav2.MAVLink) -> mav2.MAVLink_message:
    """Round-trip through bytes, as a live link would deliver it."""
    buf = msg.pack(link)
    return mav2.MAVLink(None).decode(bytearray(buf))


# ------------------------------------------------------------------------------------
# synthetic: units and instance selection


def test_units_and_instances(tmp_path: Path) -> None:
    w = TlogWriter()
    w.add(UNIX0, mav2.MAVLink_heartbeat_message(**HB_QUAD))
    for k in range(5):
        tb_ms = 10_000 + 100 * k
        ta = UNIX0 + tb_ms * 1000 + 30_000
        # ArduPilot RAW_IMU: accel * 1000 / GRAVITY_MSS, gyro * 1000 (mrad/s), mgauss
        w.add(ta, mav2.MAVLink_raw_imu_message(tb_ms * 1000, 1000, -500, -1000, 1000, -250, 0,
                                               200, -100, 450, 0, 3000), mavlink1=(k % 2 == 1))
        w.add(ta, mav2.MAVLink_scaled_imu2_message(tb_ms, 0, 0, -1000, 0, 0, 100, 210, 0, 0, 0))
        w.add(ta, mav2.MAVLink_scaled_imu3_message(tb_ms, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0))  # absent
        w.add(ta, mav2.MAVLink_scaled_pressure_message(tb_ms, 1013.25, 0.0, 2500))
        w.add(ta, mav2.MAVLink_scaled_pressure2_message(tb_ms, 1000.0, 0.0, 0))
        w.add(ta, mav2.MAVLink_gps_raw_int_message(
            tb_ms * 1000, 3 + (k == 4), 473977418, 85455939, 488_000, 95, 65535,
            65535 if k == 0 else 1234, 65535 if k == 0 else 18000, 255 if k == 1 else 14,
            alt_ellipsoid=0, h_acc=0 if k == 2 else 2500, v_acc=4000, vel_acc=0))
        w.add(ta, mav2.MAVLink_gps2_raw_message(
            tb_ms * 1000, 2, 473977000, 85455000, 490_000, 100, 100, 0, 0, 9, 0, 0))
    log = read_tlog(w.write(tmp_path / "u.tlog"))
    imu = log.imu
    assert imu.source == "RAW_IMU" and imu.instance == 0
    np.testing.assert_allclose(imu.accel[0], [GRAVITY_MSS, -GRAVITY_MSS / 2, -GRAVITY_MSS])
    np.testing.assert_allclose(imu.gyro[0], [1.0, -0.25, 0.0])
    assert [(c.source, c.instance) for c in log.imus] == [("RAW_IMU", 0), ("SCALED_IMU2", 1)]
    np.testing.assert_allclose(log.imus[1].gyro[0], [0, 0, 0.1])
    assert log.mag is not None and log.mag.source == "RAW_IMU"
    np.testing.assert_allclose(log.mag.field_b[0], [0.2, -0.1, 0.45])
    assert log.baro is not None
    np.testing.assert_allclose(log.baro.pressure_pa, 101325.0)
    np.testing.assert_allclose(log.baro.temperature_c, 25.0)
    np.testing.assert_allclose(log.baro.alt_m, 0.0, atol=0.01)  # ISA sea level
    assert np.all(np.isnan(log.baros[1].temperature_c))  # 0 cdegC = not sent
    g = log.gps
    np.testing.assert_allclose(np.degrees(g.lat), 47.3977418, atol=1e-12)
    np.testing.assert_allclose(g.alt_m, 488.0)
    assert g.alt_ref == "AMSL"
    np.testing.assert_array_equal(g.fix_type, [3, 3, 3, 3, 4])
    assert np.isnan(g.speed[0]) and np.isnan(g.course[0]) and np.isnan(g.vel_ned[0]).all()
    np.testing.assert_allclose(g.speed[1:], 12.34)
    np.testing.assert_allclose(g.course[1:], math.pi)
    np.testing.assert_allclose(g.vel_ned[1, :2], [-12.34, 0.0], atol=1e-9)
    assert np.isnan(g.vel_ned[:, 2]).all()
    np.testing.assert_allclose(g.hacc, [2.5, 2.5, np.nan, 2.5, 2.5])  # eph (HDOP) unused
    np.testing.assert_allclose(g.vacc, 4.0)
    assert np.isnan(g.sacc).all()
    np.testing.assert_array_equal(g.nsats, [14, -1, 14, 14, 14])
    assert [x.instance for x in log.gpss] == [0, 1] and log.gpss[1].source == "GPS2_RAW"
    assert log.meta["gps_hdop_median"][0] == 0.95
    log1 = read_tlog(tmp_path / "u.tlog", imu=1, gps=1)
    assert log1.imu.source == "SCALED_IMU2" and log1.gps.source == "GPS2_RAW"
    assert log1.mag is not None and log1.mag.source == "SCALED_IMU2"
    with pytest.raises(InputError, match=r"u\.tlog: no IMU instance 2 \(have 0, 1\)"):
        read_tlog(tmp_path / "u.tlog", imu=2)
    with pytest.raises(InputError, match="no GPS instance 3"):
        read_tlog(tmp_path / "u.tlog", gps=3)


def test_mapper_ignores_other_systems_and_uses_msg_timestamp() -> None:
    m = MavlinkSensorMapper()
    gcs = mav2.MAVLink(None, srcSystem=255, srcComponent=190)
    ap = mav2.MAVLink(None, srcSystem=7, srcComponent=1)
    m.add(_decoded(mav2.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3), gcs), UNIX0)
    for k in range(3):
        for link, val in ((gcs, 5000), (ap, 1000)):
            msg = _decoded(mav2.MAVLink_scaled_imu_message(1000 + k, 0, 0, val, 0, 0, 0, 0, 0, 0), link)
            msg._timestamp = (UNIX0 + 1_000_000 + k * 1000) * 1e-6  # as mavutil sets it
            m.add(msg)
            m.add(_decoded(mav2.MAVLink_gps_raw_int_message(0, 3, 1, 1, 0, 0, 0, 0, 0, 0), link))
        if k == 0:
            m.add(_decoded(mav2.MAVLink_heartbeat_message(**HB_QUAD), ap), UNIX0)
    log = m.build()
    assert m.vehicle_sysid == 7 and log.meta["sysid"] == 7
    np.testing.assert_allclose(log.imu.accel[:, 2], GRAVITY_MSS)
    np.testing.assert_array_equal(log.imu.t_us, [1_000_000, 1_001_000, 1_002_000])


# ------------------------------------------------------------------------------------
# synthetic: damaged and unusable files


def test_garbage_bad_crc_and_truncation_survive(tmp_path: Path) -> None:
    w = TlogWriter()
    truth = synthetic_flight(w, seconds=6.0)
    rng = np.random.default_rng(7)
    recs = list(w.records)
    imu_idx = [i for i, r in enumerate(recs) if r[8] == 0xFD and r[8 + 7] == 105]
    # 1) a corrupted payload byte in one IMU packet -> bad CRC, that sample is lost
    bad = imu_idx[30]
    r = bytearray(recs[bad])
    r[8 + 12] ^= 0x5A
    recs[bad] = bytes(r)
    # 2) random garbage (with fake start bytes) between two records
    junk = bytes(rng.integers(0, 256, 300, dtype=np.uint8)) + b"\xfd\xfe\xfd"
    recs.insert(imu_idx[60], junk)
    data = b"".join(recs)
    # 3) the recording stops in the middle of the last record
    data = data[: len(data) - 7]
    path = tmp_path / "damaged.tlog"
    path.write_bytes(data)
    log = read_tlog(path)
    expect = [t for i, t in enumerate(truth["imu_t"]) if i != 30]
    last_is_imu = recs[-1][8 + 7] == 105
    if last_is_imu:
        expect = expect[:-1]
    np.testing.assert_array_equal(log.imu.t_us, expect)
    tl = log.meta["tlog"]
    assert tl["bad_crc"] >= 1 and tl["garbage_bytes"] >= 300 and tl["truncated_bytes"] > 0
    assert any("unreadable" in x and "bad CRC" in x for x in log.warnings)
    assert any("truncated" in x for x in log.warnings)


def test_mavlink1_and_signed_v2_frames(tmp_path: Path) -> None:
    w = TlogWriter()
    synthetic_flight(w, seconds=1.0)
    link = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    link.signing.secret_key = bytes(range(32))
    link.signing.sign_outgoing = True
    link.signing.link_id = 1
    link.signing.timestamp = 1
    pkt = mav2.MAVLink_scaled_imu2_message(100_500, 0, 0, -1000, 0, 0, 0, 0, 0, 0, 0).pack(link)
    assert pkt[2] & 1  # signed
    w.records.append(struct.pack(">Q", UNIX0 + GCS_SKEW + 100_600_000) + pkt)
    w.add(UNIX0 + GCS_SKEW + 100_700_000,
          mav2.MAVLink_scaled_imu2_message(100_600, 0, 0, -1000, 0, 0, 0, 0, 0, 0, 0), mavlink1=True)
    log = read_tlog(w.write(tmp_path / "s.tlog"))
    imu2 = [c for c in log.imus if c.source == "SCALED_IMU2"][0]
    np.testing.assert_array_equal(imu2.t_us, [100_500_000, 100_600_000])
    assert log.meta["tlog"]["garbage_bytes"] == 0


def test_not_a_tlog(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    p = tmp_path / "random.tlog"
    p.write_bytes(bytes(rng.integers(0, 256, 5000, dtype=np.uint8)))
    with pytest.raises(InputError, match=r"random\.tlog: not a MAVLink telemetry log"):
        read_tlog(p)
    e = tmp_path / "empty.tlog"
    e.write_bytes(b"")
    with pytest.raises(InputError, match=r"empty\.tlog: empty file"):
        read_tlog(e)
    with pytest.raises(InputError, match="cannot read"):
        read_tlog(tmp_path / "missing.tlog")
    dfl = tmp_path / "x.bin"
    dfl.write_bytes(b"\xa3\x95\x80" + bytes(86) * 3)
    assert not sniff_tlog(dfl.read_bytes())
    with pytest.raises(InputError):
        read_tlog(dfl)


def test_tlog_without_gps_or_imu(tmp_path: Path) -> None:
    w = TlogWriter()
    w.add(UNIX0, mav2.MAVLink_heartbeat_message(**HB_QUAD))
    for k in range(10):
        w.add(UNIX0 + k * 100_000, mav2.MAVLink_raw_imu_message(k * 100_000, 0, 0, -1000, 0, 0, 0, 0, 0, 0))
    p = w.write(tmp_path / "nogps.tlog")
    with pytest.raises(InputError, match=r"nogps\.tlog: no GPS messages"):
        read_tlog(p)
    w2 = TlogWriter()
    w2.add(UNIX0, mav2.MAVLink_heartbeat_message(**HB_QUAD))
    w2.add(UNIX0 + 1, mav2.MAVLink_gps_raw_int_message(0, 3, 1, 1, 0, 0, 0, 0, 0, 0))
    with pytest.raises(InputError, match=r"noimu\.tlog: no IMU messages"):
        read_tlog(w2.write(tmp_path / "noimu.tlog"))


def test_sniff_tlog() -> None:
    w = TlogWriter()
    synthetic_flight(w, seconds=0.2)
    head = b"".join(w.records)[:4096]
    assert sniff_tlog(head)
    assert not sniff_tlog(b"ULog\x01\x12\x35" + bytes(100))
    assert not sniff_tlog(struct.pack(">Q", 12345) + b"\xfe" + bytes(20))  # time not UNIX us
    # a broken first record no longer hides the tlog (issue 10, case 11): the next
    # timestamped frames are found and the reader skips the junk before them
    assert sniff_tlog(head[:8] + b"\x00" + head[9:])
    rng = np.random.default_rng(0)
    assert not any(sniff_tlog(rng.integers(0, 256, 4096, dtype=np.uint8).tobytes()) for _ in range(50))


# ------------------------------------------------------------------------------------
# real logs


@pytest.fixture(scope="module")
def uavlv():
    return read_tlog(shared_log(UAVLV))


@pytest.fixture(scope="module")
def phx():
    return read_tlog(shared_log(PHX))


def _horiz_dist(lat1, lon1, lat2, lon2) -> np.ndarray:
    ned = geodetic_to_ned(np.stack([lat1, lon1, np.zeros_like(lat1)], -1),
                          np.stack([lat2, lon2, np.zeros_like(lat2)], -1))
    return np.hypot(ned[..., 0], ned[..., 1])


def _interp(t, ts, v):
    return np.interp(t.astype(float), ts.astype(float), v)


def test_uavlv_streams_match_manifest(uavlv) -> None:
    log = uavlv
    meta = log.meta
    assert meta["format"] == "tlog" and meta["sysid"] == 1
    assert meta["autopilot"] == "ARDUPILOTMEGA" and meta["vehicle_type"] == "FIXED_WING"
    assert "V3.10.0-dev" in meta["firmware"] and "f2b4e06a" in meta["firmware"]
    assert meta["message_counts"]["PARAM_VALUE"] >= 1053
    assert {c.source for c in log.imus} == {"RAW_IMU", "SCALED_IMU2"}
    for c in log.imus:  # MANIFEST: ~3.8 Hz over 207.6 s
        assert 3.6 < c.rate_hz < 4.0 and 205 < c.duration_s < 209
    g = log.gps
    assert 3.6 < g.rate_hz < 4.0 and np.all(g.fix_type == 6)
    first = np.nonzero(g.good())[0][0]
    assert round(math.degrees(g.lat[first]), 4) == -35.3630
    assert round(math.degrees(g.lon[first]), 4) == 149.1649
    assert 27.0 < np.nanmax(g.speed) < 28.5  # MANIFEST max speed 27.8 m/s
    alt = g.alt_m[g.good()]
    assert 585 < alt.min() < 589 and 643 < alt.max() < 647  # MANIFEST 587-645 m
    assert not log.warnings


def test_uavlv_units_physics(uavlv) -> None:
    log = uavlv
    for c in log.imus:
        quiet = np.linalg.norm(c.gyro, axis=1) < 0.05
        assert quiet.sum() > 50
        fnorm = np.median(np.linalg.norm(c.accel[quiet], axis=1))
        assert abs(fnorm - 9.80) < 0.15, fnorm  # specific force ~ g when not turning
        gmax = np.abs(c.gyro).max()
        assert 0.3 < gmax < 10.0  # rad/s (deg/s or mrad/s would be far off)
    assert log.mag is not None
    b = np.median(np.linalg.norm(log.mag.field_b, axis=1))
    assert 0.4 < b < 0.7  # gauss; Earth's field near Canberra is ~0.58 G
    # barometric altitude follows GPS altitude (units and clock): same changes
    baro = log.baro
    assert baro is not None and baro.source == "SCALED_PRESSURE"
    g = log.gps
    diff = _interp(g.t_us, baro.t_us, baro.alt_m) - g.alt_m
    assert np.ptp(g.alt_m) > 50
    assert np.std(diff) < 3.0, np.std(diff)


def test_uavlv_one_clock_and_references(uavlv) -> None:
    log = uavlv
    g, imu = log.gps, log.imu
    assert imu.t_us[0] - 2e6 < g.t_us[0] < imu.t_us[-1] and g.t_us[-1] > imu.t_us[-1] - 2e6
    ref = log.reference["ATTITUDE+GLOBAL_POSITION_INT"]
    assert abs(ref.t_us[0] - imu.t_us[0]) < 2e6
    # onboard position near GPS at the same times (clock error would show as metres)
    lat = _interp(g.t_us, ref.t_us, ref.lat)
    lon = _interp(g.t_us, ref.t_us, ref.lon)
    d = _horiz_dist(lat, lon, g.lat, g.lon)
    assert np.median(d) < 3.0 and np.percentile(d, 95) < 10.0
    # GPS ground velocity agrees with the onboard NED velocity at the same times
    ok = g.speed > 3
    vn = _interp(g.t_us, ref.t_us, ref.vel_ned[:, 0])
    ve = _interp(g.t_us, ref.t_us, ref.vel_ned[:, 1])
    dv = np.hypot(vn - g.vel_ned[:, 0], ve - g.vel_ned[:, 1])[ok]
    assert ok.sum() > 200 and np.median(dv) < 1.0
    assert np.isfinite(ref.euler).all()
    # LOCAL_POSITION_NED (origin reconstructed: no GPS_GLOBAL_ORIGIN) agrees with GPI
    lpn = log.reference["LOCAL_POSITION_NED"]
    assert log.meta["ekf_origin"]["source"].startswith("GLOBAL_POSITION_INT")
    d2 = _horiz_dist(_interp(lpn.t_us, ref.t_us, ref.lat), _interp(lpn.t_us, ref.t_us, ref.lon),
                     lpn.lat, lpn.lon)
    assert np.median(d2) < 2.0
    # SIMSTATE (no time field, timed by arrival) matches ATTITUDE, which is simulator
    # truth in this log (AHRS_EKF_TYPE = 10)
    sim = log.reference["SIMSTATE"]
    roll = _interp(sim.t_us, ref.t_us, ref.euler[:, 0])
    assert np.median(np.abs(roll - sim.euler[:, 0])) < 0.03


def test_phx_reboot_and_counts(phx) -> None:
    log = phx
    meta = log.meta
    mc = meta["message_counts"]
    assert mc["GPS_RAW_INT"] == 786  # MANIFEST: 781 fix 3 + 5 fix 0
    assert meta["other_sysids"].keys() == {51, 255}  # SiK radio, Mission Planner
    assert meta["vehicle_type"] == "QUADROTOR" and "V3.5.7" in meta["firmware"]
    assert any("boot clock reset" in w for w in log.warnings)
    # the kept (longer) boot segment is the mission; ~0.9 Hz streams
    g = log.gps
    assert np.all(g.fix_type == 3) and 0.8 < g.rate_hz < 1.0 and g.duration_s > 600
    first = np.nonzero(g.good())[0][0]
    d0 = _horiz_dist(g.lat[first], g.lon[first], math.radians(49.2574), math.radians(-123.2432))
    assert d0 < 15.0  # MANIFEST start position (4 decimals)
    disp = _horiz_dist(g.lat, g.lon, g.lat[first], g.lon[first])
    assert 95 < disp.max() < 115  # MANIFEST: displacement up to 105 m
    assert [c.source for c in log.imus] == ["RAW_IMU", "SCALED_IMU2", "SCALED_IMU3"]
    for c in log.imus:
        assert 0.8 < c.rate_hz < 1.0
        quiet = np.linalg.norm(c.gyro, axis=1) < 0.05
        assert abs(np.median(np.linalg.norm(c.accel[quiet], axis=1)) - 9.81) < 0.5
    assert len(log.baros) == 2 and 100000 < np.median(log.baro.pressure_pa) < 102500


def test_phx_references_near_gps(phx) -> None:
    log = phx
    g = log.gps
    ref = log.reference["ATTITUDE+GLOBAL_POSITION_INT"]
    ok = np.isfinite(ref.lat)
    lat = _interp(g.t_us, ref.t_us[ok], ref.lat[ok])
    lon = _interp(g.t_us, ref.t_us[ok], ref.lon[ok])
    d = _horiz_dist(lat, lon, g.lat, g.lon)
    assert np.median(d) < 3.0
    lpn = log.reference["LOCAL_POSITION_NED"]
    assert log.meta["ekf_origin"]["source"] == "GPS_GLOBAL_ORIGIN"
    d2 = _horiz_dist(_interp(lpn.t_us, ref.t_us[ok], ref.lat[ok]),
                     _interp(lpn.t_us, ref.t_us[ok], ref.lon[ok]), lpn.lat, lpn.lon)
    assert np.median(d2) < 5.0


def test_iter_tlog_agrees_with_pymavlink_counts() -> None:
    """Our framing finds every record pymavlink's own tlog reader finds."""
    import os

    env = dict(os.environ)
    from pymavlink import mavutil  # sets MAVLINK_DIALECT on import: restored below

    os.environ.clear()
    os.environ.update(env)
    path = shared_log(UAVLV)
    data = path.read_bytes()
    ours = sum(1 for _ in iter_tlog(data))
    # mavmmaplog indexes tlog records itself (it is the reader SPEC §4 allows)
    mlog = mavutil.mavmmaplog(str(path))
    theirs = sum(mlog.counts.values()) if hasattr(mlog, "counts") else None
    if theirs is None:
        pytest.skip("this pymavlink has no mavmmaplog.counts")
    assert ours == theirs


def test_selective_decoding_counts_everything(tmp_path: Path) -> None:
    """Skipping the decode of unused messages must not change what is counted or read."""
    w = TlogWriter()
    synthetic_flight(w, seconds=2.0)
    for k in range(7):
        w.add(UNIX0 + GCS_SKEW + 101_000_000 + k, mav2.MAVLink_vfr_hud_message(1, 2, 3, 4, 5, 6))
    p = w.write(tmp_path / "c.tlog")
    calls: list[float] = []
    log = read_tlog(p, progress=calls.append)
    assert log.meta["message_counts"]["VFR_HUD"] == 7
    assert log.meta["message_counts"]["HIGHRES_IMU"] == 100
    full = sum(1 for _ in iter_tlog(p.read_bytes()))
    assert log.meta["tlog"]["records"] == full == len(w.records)
    assert calls and calls[-1] == p.stat().st_size


def test_round_trip_with_project_tlog_writer(tmp_path: Path) -> None:
    """strapnav's own tlog writer (simulator output) reads back sample for sample."""
    from strapnav.io.tlog_writer import write_tlog
    from strapnav.sensors import BaroSamples, GpsSamples, ImuSamples, MagSamples, SensorLog

    rng = np.random.default_rng(5)
    t_imu = 5_000_000 + np.arange(500, dtype=np.int64) * 10_000
    imu = ImuSamples(t_imu, rng.normal(0, 0.1, (500, 3)),
                     rng.normal(0, 0.2, (500, 3)) + [0, 0, -GRAVITY_MSS])
    t_gps = t_imu[::20]
    n = t_gps.size
    lat = np.radians(47.397742) + np.arange(n) * 1e-7
    gps = GpsSamples(t_gps, lat, np.full(n, np.radians(8.545594)), np.full(n, 488.5),
                     np.full(n, 3), vel_ned=np.tile([3.0, 4.0, -0.5], (n, 1)), speed=np.full(n, 5.0),
                     course=np.full(n, math.atan2(4.0, 3.0)), hacc=np.full(n, 1.2),
                     vacc=np.full(n, 2.1), sacc=np.full(n, 0.3), nsats=np.full(n, 11))
    mag = MagSamples(t_imu[::10], np.tile([0.21, 0.01, 0.43], (50, 1)))
    baro = BaroSamples(t_imu[::10], np.full(50, 95_500.0), temperature_c=np.full(50, 21.0))
    p = tmp_path / "sim.tlog"
    write_tlog(p, SensorLog(imu=imu, gps=gps, mag=mag, baro=baro))
    back = read_tlog(p)
    np.testing.assert_array_equal(back.imu.t_us, t_imu)
    np.testing.assert_allclose(back.imu.accel, imu.accel, atol=1e-5)  # float32 on the wire
    np.testing.assert_allclose(back.imu.gyro, imu.gyro, atol=1e-6)
    np.testing.assert_array_equal(back.gps.t_us, t_gps)
    np.testing.assert_allclose(back.gps.lat, lat, atol=math.radians(1e-7))
    np.testing.assert_allclose(back.gps.alt_m, 488.5, atol=1e-3)
    np.testing.assert_allclose(back.gps.speed, 5.0, atol=0.01)
    np.testing.assert_allclose(back.gps.vel_ned[:, :2], gps.vel_ned[:, :2], atol=0.01)
    np.testing.assert_allclose(back.gps.hacc, 1.2, atol=1e-3)
    np.testing.assert_allclose(back.gps.vacc, 2.1, atol=1e-3)
    np.testing.assert_allclose(back.gps.sacc, 0.3, atol=1e-3)
    assert back.mag is not None and back.baro is not None
    np.testing.assert_array_equal(back.mag.t_us, mag.t_us)
    np.testing.assert_allclose(back.mag.field_b, mag.field_b, atol=1e-6)
    np.testing.assert_array_equal(back.baro.t_us, baro.t_us)
    np.testing.assert_allclose(back.baro.pressure_pa, 95_500.0, rtol=1e-6)
    assert not back.warnings


@pytest.mark.parametrize(("autopilot", "params", "text", "expected"), [
    # ArduPilot with GPS_DELAY_MS 0: its u-blox driver's lag, by the hardware it reports
    (3, {"GPS_DELAY_MS": 0.0, "GPS_TYPE": 1.0}, "u-blox 1 HW: 00080000 SW: EXT CORE 3.01 (107900)", 0.12),
    (3, {"GPS_DELAY_MS": 180.0, "GPS_TYPE": 1.0}, "", 0.18),
    (12, {"EKF2_GPS_DELAY": 110.0}, "", 0.11),  # PX4
    (3, {"SERIAL1_BAUD": 57.0}, "", None),  # parameters, but nothing about the delay
])
def test_parameters_and_the_autopilot_gps_delay_from_a_tlog(tmp_path: Path, autopilot: int, params: dict,
                                                              text: str, expected: float | None) -> None:
    """A GCS fetches the parameters at connect (PARAM_VALUE) and the autopilot says what
    it found (STATUSTEXT): the tlog reader keeps both and works out the GPS delay the
    autopilot applied (``info`` says it). Replay does not apply it to a tlog, so that a
    tlog replays as the same stream does live (which sees no parameters)."""
    w = TlogWriter()
    t0 = UNIX0 + GCS_SKEW + 100_000_000 - 450_000
    w.add(t0, mav2.MAVLink_heartbeat_message(**{**HB_QUAD, "autopilot": autopilot}))
    for i, (k, v) in enumerate(params.items()):
        w.add(t0 + 1000 * (i + 1), mav2.MAVLink_param_value_message(k.encode(), v, 9, len(params), i))
    if text:
        w.add(t0 + 50_000, mav2.MAVLink_statustext_message(6, text.encode()))
    synthetic_flight(w, gcs_noise=False)
    log = read_tlog(w.write(tmp_path / "p.tlog"))
    assert ("PX4" in log.meta["autopilot"]) == (autopilot == 12)
    assert log.meta["params"] == pytest.approx(params)
    got = log.meta.get("autopilot_gps_delay_link_s")
    assert got == pytest.approx(expected) if expected is not None else got is None
    assert "autopilot_gps_delay_s" not in log.meta  # not applied
