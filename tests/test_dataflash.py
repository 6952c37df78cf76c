"""DataFlash reader and writer: real shared logs against MANIFEST.md figures and
pymavlink, synthetic round trips, and corrupted files."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from conftest import shared_log
from strapnav.earth import geodetic_to_ned
from strapnav.errors import InputError
from strapnav.io.dataflash import (
    FMT_LEN,
    dataflash_messages,
    read_dataflash,
    sniff_dataflash,
)
from strapnav.io.dataflash_writer import (
    GPS_TOW_AT_BOOT_MS,
    TYPE_IMU,
    TYPE_MAG,
    write_dataflash,
)
from strapnav.sensors import BaroSamples, GpsSamples, ImuSamples, MagSamples

# Figures from /work/shared/data/logs/MANIFEST.md (parsed there with pymavlink).
MANIFEST = {
    "DKLA_log171.bin": dict(
        imu_n=[11916, 11916, 11916], imu_rate=49.0, dur=242.6, gps_n=1199,
        fix={3: 1038, 1: 161}, start=(-35.3624, 149.1659), vmax=12.2, disp=83.0,
        mags=3, baros=2, refs={"EKF1", "AHR2", "ATT"}, time="TimeMS * 1000",
    ),
    "ERLE_pxf_copter_5-12-2014_218.BIN": dict(
        imu_n=[16750], imu_rate=50.0, dur=335.0, gps_n=1816, fix={3: 1816},
        start=(42.8538, -2.6450), vmax=6.6, disp=18.0, mags=1, baros=1,
        refs={"EKF1", "AHR2", "ATT"}, time="TimeMS * 1000",
    ),
    "ERLE_pxf_plane_5-12-2014_05_12_2014_E.BIN": dict(
        imu_n=[7675], imu_rate=10.0, dur=767.4, gps_n=4122, fix={3: 4121, 1: 1},
        start=(42.8539, -2.6450), vmax=17.8, disp=172.0, mags=0, baros=0,
        refs={"EKF1", "AHR2", "ATT"}, time="TimeMS * 1000",
    ),
    "ALD_log_0036_mechanical_failure.bin": dict(
        imu_n=[None, None], imu_rate=25.0, dur=150.7, gps_n=753, fix={4: 753},
        start=(38.8312, -6.9463), vmax=5.6, disp=20.0, mags=2, baros=1,
        refs={"NKF1", "AHR2", "ATT", "POS"}, time="TimeUS",
    ),
    "PFC_test_log_centre_position.BIN": dict(
        imu_n=[None, None], imu_rate=50.0, dur=85.1, gps_n=426, fix={3: 317, 4: 109},
        start=(51.6418, -2.5260), vmax=1.5, disp=15.0, mags=2, baros=1,
        refs={"NKF1", "XKF1", "AHR2", "ATT", "POS"}, time="TimeUS",
    ),
}
AT_REST_AT_START = {
    "DKLA_log171.bin",
    "ERLE_pxf_copter_5-12-2014_218.BIN",
    "ALD_log_0036_mechanical_failure.bin",
    "PFC_test_log_centre_position.BIN",
}

_cache: dict[str, object] = {}


def _read(name: str):  # noqa: ANN202
    if name not in _cache:
        _cache[name] = read_dataflash(shared_log(name))
    return _cache[name]


@pytest.mark.parametrize("name", sorted(MANIFEST))
def test_real_log_counts_rates_durations(name: str) -> None:
    m = MANIFEST[name]
    log = _read(name)
    assert len(log.imus) == len(m["imu_n"])
    assert [s.instance for s in log.imus] == list(range(len(m["imu_n"])))
    for s, n in zip(log.imus, m["imu_n"], strict=True):
        if n is not None:
            assert len(s) == n
        assert s.rate_hz == pytest.approx(m["imu_rate"], rel=0.02)
        assert s.duration_s == pytest.approx(m["dur"], abs=0.15)
        assert np.all(np.isnan(s.dt_s))  # decimated instantaneous samples
    g = log.gps
    assert len(g) == m["gps_n"]
    values, counts = np.unique(g.fix_type, return_counts=True)
    assert dict(zip(values.tolist(), counts.tolist(), strict=True)) == m["fix"]
    assert len(log.mags) == m["mags"]
    assert len(log.baros) == m["baros"]
    assert (log.mag is None) == (m["mags"] == 0)
    assert set(log.reference) == m["refs"]
    assert log.meta["time_base"] == m["time"]


@pytest.mark.parametrize("name", sorted(MANIFEST))
def test_real_log_units_and_clock(name: str) -> None:
    m = MANIFEST[name]
    log = _read(name)
    imu, g = log.imu, log.gps
    # GPS on the boot clock: inside the IMU time span (fails if GPS TimeMS, the GPS
    # time of week of old logs, were taken as boot time: it is ~1e8 ms).
    assert g.t_us[0] >= imu.t_us[0] - 1_000_000
    assert g.t_us[-1] <= imu.t_us[-1] + 1_000_000
    good = g.good()
    lat0, lon0 = np.degrees(g.lat[good][0]), np.degrees(g.lon[good][0])
    assert lat0 == pytest.approx(m["start"][0], abs=6e-5)
    assert lon0 == pytest.approx(m["start"][1], abs=6e-5)
    ned = geodetic_to_ned(g.llh[good], g.llh[good][0])
    disp = np.hypot(ned[:, 0], ned[:, 1]).max()
    assert disp == pytest.approx(m["disp"], abs=1.5)
    assert np.nanmax(g.speed) == pytest.approx(m["vmax"], abs=0.06)
    assert np.allclose(np.hypot(g.vel_ned[:, 0], g.vel_ned[:, 1]), g.speed)
    assert np.all((g.course >= 0) & (g.course <= 2 * np.pi))
    assert np.all(np.abs(g.vel_ned[good, 2]) < 10.0)
    # accelerometer m/s^2 (not mg, not g), gyro rad/s (not deg/s)
    if name in AT_REST_AT_START:
        w = imu.t_us < imu.t_us[0] + 3_000_000
        assert np.linalg.norm(imu.accel[w].mean(axis=0)) == pytest.approx(9.8, abs=0.35)
        assert np.linalg.norm(imu.gyro[w], axis=1).mean() < 0.05
    else:
        assert 8.0 < np.linalg.norm(imu.accel.mean(axis=0)) < 12.0
    for mag in log.mags:  # milligauss -> gauss: the Earth's field is 0.25-0.65 G
        assert 0.15 < np.median(np.linalg.norm(mag.field_b, axis=1)) < 1.0
        assert mag.rate_hz == pytest.approx(10.0, rel=0.05)
    for b in log.baros:
        assert 80_000 < np.median(b.pressure_pa) < 105_000
        assert -10 < np.median(b.temperature_c) < 70
        assert np.nanmax(np.abs(b.alt_m)) < 200  # relative to boot
    if "GPA" in log.meta["message_counts"]:
        assert np.all(np.isfinite(g.hacc)) and 0.1 < np.median(g.hacc) < 10
        assert np.all(np.isfinite(g.sacc)) and np.median(g.sacc) < 2
    else:
        assert np.all(np.isnan(g.hacc))


def test_dkla_gap_and_violent_event() -> None:
    log = _read("DKLA_log171.bin")
    for s in log.imus:
        gaps = np.diff(s.t_us) * 1e-6
        assert gaps.max() == pytest.approx(2.0, abs=0.05)
        assert np.sum(gaps > 0.5) == 1
    imu = log.imu  # MANIFEST: t ~ 239.1-239.9 s, |gyro| > 10 rad/s on 35 samples
    big = np.any(np.abs(imu.gyro) > 10, axis=1)  # (per axis, as MANIFEST counts them)
    assert np.sum(big) == 35
    tb = imu.t_us[big] * 1e-6
    assert tb.min() > 239.0 and tb.max() < 240.0
    assert np.linalg.norm(imu.accel, axis=1).max() == pytest.approx(108, abs=3)


def test_dkla_ekf1_raw_positions_match_manifest() -> None:
    ekf = dataflash_messages(shared_log("DKLA_log171.bin"), ["EKF1"])["EKF1"]
    # MANIFEST: EKF1 PN spans 0 to 79 m and PE spans -26 to 8 m
    assert ekf["PN"].min() == pytest.approx(0, abs=1.0)
    assert ekf["PN"].max() == pytest.approx(79, abs=1.0)
    assert ekf["PE"].min() == pytest.approx(-26, abs=1.0)
    assert ekf["PE"].max() == pytest.approx(8, abs=1.0)
    assert ekf["Roll"].dtype == np.float64  # 'c' centidegrees scaled to degrees


@pytest.mark.parametrize("name", sorted(MANIFEST))
def test_reference_solutions_track_gps(name: str) -> None:
    log = _read(name)
    g = log.gps.select(log.gps.good())
    ref0 = g.llh[0]
    for key, r in log.reference.items():
        assert np.all(np.diff(r.t_us) > 0)
        e = r.euler[np.isfinite(r.euler).all(axis=1)]
        assert np.all(np.abs(e[:, 0]) <= np.pi) and np.all(np.abs(e[:, 2]) <= np.pi)
        assert np.all(np.abs(e[:, 1]) <= np.pi / 2)
        if not np.isfinite(r.lat).any():
            continue
        t = g.t_us[(g.t_us > r.t_us[0] + 20e6) & (g.t_us < r.t_us[-1])]
        lat = np.interp(t, r.t_us, r.lat)
        lon = np.interp(t, r.t_us, r.lon)
        alt = np.interp(t, r.t_us, r.alt_m)
        gi = np.searchsorted(g.t_us, t)
        e = geodetic_to_ned(np.stack([lat, lon, alt], -1), ref0)
        gn = geodetic_to_ned(g.llh[gi], ref0)
        horiz = np.hypot(*(e - gn)[:, :2].T)
        assert np.median(horiz) < 6.0, key
    for key in ("EKF1", "NKF1", "XKF1"):
        if key in log.reference:
            r = log.reference[key]
            vi = np.searchsorted(r.t_us, g.t_us[g.t_us < r.t_us[-1]])
            dv = r.vel_ned[vi] - g.vel_ned[: vi.shape[0]]
            assert np.median(np.abs(dv[:, :2])) < 0.5, key


def _pymavlink_columns(path: Path, mtype: str, cols: list[str]) -> np.ndarray:
    """Independent reference: pymavlink's per-message DFReader parse of the same file."""
    from pymavlink import DFReader

    r = DFReader.DFReader_binary(str(path))
    rows = []
    while True:
        msg = r.recv_match(type=mtype)
        if msg is None:
            break
        rows.append([getattr(msg, c) for c in cols])
    return np.asarray(rows, dtype=np.float64)


@pytest.mark.parametrize(
    "name", ["DKLA_log171.bin", "PFC_test_log_centre_position.BIN"]
)
def test_matches_pymavlink(name: str) -> None:
    path = shared_log(name)
    log = _read(name)
    ref = _pymavlink_columns(path, "IMU2", ["GyrX", "GyrY", "GyrZ", "AccX", "AccY", "AccZ"])
    imu2 = log.imus[1]
    assert ref.shape[0] == len(imu2)
    assert np.array_equal(ref[:, :3], imu2.gyro) and np.array_equal(ref[:, 3:], imu2.accel)
    ref = _pymavlink_columns(path, "GPS", ["Lat", "Lng", "Alt", "Spd", "Status"])
    g = log.gps
    assert ref.shape[0] == len(g)
    assert np.allclose(np.radians(ref[:, 0]), g.lat, rtol=0, atol=1e-12)
    assert np.allclose(np.radians(ref[:, 1]), g.lon, rtol=0, atol=1e-12)
    assert np.allclose(ref[:, 2], g.alt_m) and np.allclose(ref[:, 3], g.speed)
    assert np.array_equal(ref[:, 4], g.fix_type)


# ----------------------------------------------------------------------- synthetic


def _truth(n_imu: int = 20_000, rate: float = 200.0, seed: int = 3):  # noqa: ANN202
    rng = np.random.default_rng(seed)
    t = (5_000_000 + np.round(np.arange(n_imu) * 1e6 / rate)).astype(np.int64)
    imu = ImuSamples(
        t, rng.normal(0, 0.05, (n_imu, 3)), rng.normal([0, 0, -9.81], 0.3, (n_imu, 3)),
        instance=2,
    )
    k = int(rate // 5)
    tg = t[::k] + 1234
    ng = tg.shape[0]
    lat = np.radians(47.1 + np.cumsum(rng.normal(0, 1e-6, ng)))
    lon = np.radians(8.5 + np.cumsum(rng.normal(0, 1e-6, ng)))
    vel = rng.normal(0, 3.0, (ng, 3))
    gps = GpsSamples(
        tg, lat, lon, 430 + rng.normal(0, 2, ng), np.where(np.arange(ng) < 5, 1, 3),
        vel_ned=vel, hacc=rng.uniform(0.3, 2, ng), vacc=rng.uniform(0.5, 3, ng),
        sacc=rng.uniform(0.1, 0.5, ng), nsats=np.full(ng, 14), instance=1,
    )
    tm = t[:: int(rate // 10)] + 77
    mag = MagSamples(tm, rng.normal([0.2, 0.0, 0.43], 0.05, (tm.shape[0], 3)))
    baro = BaroSamples(tm + 5, rng.normal(96000, 20, tm.shape[0]), alt_m=rng.normal(3, 0.5, tm.shape[0]),
                       temperature_c=rng.normal(25, 1, tm.shape[0]))
    return imu, gps, mag, baro


@pytest.fixture(scope="module")
def synth(tmp_path_factory: pytest.TempPathFactory):  # noqa: ANN201
    imu, gps, mag, baro = _truth()
    d = tmp_path_factory.mktemp("df")
    paths = {}
    for style in ("modern", "old"):
        paths[style] = d / f"synth_{style}.bin"
        write_dataflash(paths[style], imu, gps, mag, baro, style=style)
    return imu, gps, mag, baro, paths


@pytest.mark.parametrize("style", ["modern", "old"])
def test_writer_reader_round_trip(synth, style: str) -> None:  # noqa: ANN001
    imu, gps, mag, baro, paths = synth
    log = read_dataflash(paths[style], imu=2 if style == "modern" else 0, gps=None)
    assert log.warnings == []
    tol_t = 0 if style == "modern" else 500  # old style logs milliseconds
    assert len(log.imu) == len(imu)
    assert np.abs(log.imu.t_us - imu.t_us).max() <= tol_t
    assert np.allclose(log.imu.gyro, imu.gyro, rtol=1e-7, atol=1e-9)  # float32
    assert np.allclose(log.imu.accel, imu.accel, rtol=1e-7, atol=1e-6)
    g = log.gps
    assert len(g) == len(gps) and np.abs(g.t_us - gps.t_us).max() <= tol_t
    assert np.array_equal(g.fix_type, gps.fix_type)
    assert np.abs(np.degrees(g.lat - gps.lat)).max() <= 0.51e-7  # 'L' resolution
    assert np.abs(np.degrees(g.lon - gps.lon)).max() <= 0.51e-7
    assert np.abs(g.alt_m - gps.alt_m).max() <= 0.0051  # 'e' centimetres
    vtol = 1e-5 if style == "modern" else 0.02  # old: Spd cm/s, GCrs centidegrees
    assert np.allclose(g.vel_ned, gps.vel_ned, atol=vtol)
    assert np.array_equal(g.nsats, gps.nsats)
    if style == "modern":
        assert g.instance == 1 and log.imu.instance == 2
        assert np.allclose(g.hacc, gps.hacc, atol=0.0051)
        assert np.allclose(g.sacc, gps.sacc, atol=0.0051)
    else:
        assert np.all(np.isnan(g.hacc))
        raw = dataflash_messages(paths[style], ["GPS"])["GPS"]
        # the trap: TimeMS is GPS time of week, T the boot ms we must use
        assert np.array_equal(raw["TimeMS"].astype(np.int64), raw["T"].astype(np.int64) + GPS_TOW_AT_BOOT_MS)
    assert np.allclose(log.mag.field_b, mag.field_b, atol=0.00051)  # integer milligauss
    assert np.allclose(log.baro.pressure_pa, baro.pressure_pa, rtol=1e-7)
    assert np.allclose(log.baro.alt_m, baro.alt_m, atol=1e-5)
    assert np.allclose(log.baro.temperature_c, baro.temperature_c, atol=0.0051)


def test_instance_selection(synth) -> None:  # noqa: ANN001
    *_, paths = synth
    log = read_dataflash(paths["modern"])  # default: the only instances present
    assert log.imu.instance == 2 and log.gps.instance == 1
    with pytest.raises(InputError, match=r"no IMU instance 0 \(have 2\)"):
        read_dataflash(paths["modern"], imu=0)
    with pytest.raises(InputError, match="no GPS instance 5"):
        read_dataflash(paths["modern"], gps=5)


def test_dkla_second_imu_selected() -> None:
    log = read_dataflash(shared_log("DKLA_log171.bin"), imu=2)
    assert log.imu.instance == 2 and log.imu.source.endswith("IMU3")


def test_calibrated_offsets_are_recognised(synth) -> None:  # noqa: ANN001
    """MagX..Z are logged after the offsets OfsX..Z: DKLA's compass was calibrated
    (COMPASS_OFS -98, 118, 213 mGauss, logged in MAG.OfsX..Z), the simulator's
    writer logs zero offsets, an uncalibrated compass."""
    dkla = read_dataflash(shared_log("DKLA_log171.bin"))
    raw = dataflash_messages(shared_log("DKLA_log171.bin"), ["MAG"])["MAG"]
    assert np.all(raw["OfsX"] == -97) and np.all(raw["OfsZ"] == 213)
    assert dkla.mag.calibrated and "calibrated offsets applied" in dkla.mag.source
    *_, paths = synth
    for style in ("modern", "old"):
        log = read_dataflash(paths[style], imu=2 if style == "modern" else 0, gps=None)
        assert not log.mag.calibrated and "no calibrated offsets" in log.mag.source


def _record_offsets(path: Path) -> np.ndarray:
    from strapnav.io.dataflash import _Log

    log = _Log(path)
    try:
        return log.offsets.copy()
    finally:
        log.close()


def test_truncated_mid_record(synth, tmp_path: Path) -> None:  # noqa: ANN001
    imu, gps, *_, paths = synth
    data = paths["modern"].read_bytes()
    last = int(_record_offsets(paths["modern"])[-1])
    assert data[last + 2] == TYPE_IMU  # the last record (by time) is an IMU record
    cut = len(data) - 20  # cut inside it
    p = tmp_path / "cut.bin"
    p.write_bytes(data[:cut])
    log = read_dataflash(p)
    assert len(log.imu) == len(imu) - 1
    assert len(log.gps) == len(gps)
    assert len(log.warnings) == 1
    assert f"incomplete record of {cut - last} bytes at byte {last}" in log.warnings[0]
    assert str(p) in log.warnings[0]


def test_garbage_between_messages(synth, tmp_path: Path) -> None:  # noqa: ANN001
    imu, gps, mag, baro, paths = synth
    data = paths["modern"].read_bytes()
    rng = np.random.default_rng(7)
    garbage = bytearray(rng.integers(0, 256, 3000, dtype=np.uint8).tobytes())
    # plenty of fake record headers inside the garbage (not at its first byte: a record
    # directly after a valid one is accepted without look-ahead, as pymavlink does)
    for k in range(5, 3000, 97):
        garbage[k : k + 3] = bytes([0xA3, 0x95, TYPE_IMU])
    offs = _record_offsets(paths["modern"])  # insert at two record boundaries
    pos, pos2 = int(offs[len(offs) // 2]), int(offs[3 * len(offs) // 4])
    bad = data[:pos] + bytes(garbage) + data[pos:pos2] + bytes(garbage[:500]) + data[pos2:]
    p = tmp_path / "garbage.bin"
    p.write_bytes(bad)
    log = read_dataflash(p)
    assert len(log.imu) == len(imu) and len(log.gps) == len(gps) and len(log.mag) == len(mag)
    assert len(log.imus) == 1 and len(log.gpss) == 1
    assert np.array_equal(log.imu.gyro, read_dataflash(paths["modern"]).imu.gyro)
    assert len(log.warnings) == 1
    assert f"skipped 3500 unreadable bytes in 2 place(s) (first at byte {pos}" in log.warnings[0]


def test_missing_fmt(synth, tmp_path: Path) -> None:  # noqa: ANN001
    imu, gps, mag, baro, paths = synth
    data = paths["modern"].read_bytes()
    for typ, present in ((TYPE_MAG, True), (TYPE_IMU, False)):
        fmt_at = data.index(bytes([0xA3, 0x95, 0x80, typ]))
        assert fmt_at < 1000  # FMTs come first
        bad = data[:fmt_at] + data[fmt_at + FMT_LEN :]
        first = bad.index(bytes([0xA3, 0x95, typ]), fmt_at)
        p = tmp_path / f"nofmt{typ}.bin"
        p.write_bytes(bad)
        if present:
            log = read_dataflash(p)
            assert log.mag is None and log.mags == []
            assert len(log.imu) == len(imu) and len(log.gps) == len(gps)
            assert len(log.baro) == len(baro)
            assert len(log.warnings) == 1
            assert f"first at byte {first}, record type {typ} without FMT" in log.warnings[0]
        else:
            msgs = dataflash_messages(p)
            assert "IMU" not in msgs and len(msgs["GPS"]) == len(gps)
            with pytest.raises(InputError, match="no IMU records"):
                read_dataflash(p)


def test_unusable_files(tmp_path: Path, synth) -> None:  # noqa: ANN001
    imu, gps, *_ = synth
    cases = {
        "text.bin": b"hello, this is not a flight log\n" * 100,
        "random.bin": np.random.default_rng(1).integers(0, 256, 5000, dtype=np.uint8).tobytes(),
        "empty.bin": b"",
        "ulog.bin": b"ULog\x01\x12\x35\x01" + bytes(200),
    }
    for name, content in cases.items():
        p = tmp_path / name
        p.write_bytes(content)
        with pytest.raises(InputError) as exc:
            read_dataflash(p)
        assert str(exc.value).startswith(f"{p}: ")
        assert "\n" not in str(exc.value)
    with pytest.raises(InputError, match="cannot read"):
        read_dataflash(tmp_path / "missing.bin")
    p = tmp_path / "nogps.bin"
    write_dataflash(p, imu, gps.select(np.zeros(len(gps), dtype=bool)))
    with pytest.raises(InputError, match="no GPS records"):
        read_dataflash(p)


def test_sniff() -> None:
    head = shared_log("DKLA_log171.bin").read_bytes()[:4096]
    assert sniff_dataflash(head)
    assert not sniff_dataflash(b"ULog\x01\x12\x35")
    assert not sniff_dataflash(b"\xfe\x1c" + bytes(100))
    assert not sniff_dataflash(b"")


def test_progress_reports_bytes(synth) -> None:  # noqa: ANN001
    *_, paths = synth
    seen: list[float] = []
    read_dataflash(paths["old"], progress=seen.append)
    size = paths["old"].stat().st_size
    assert seen[0] == 0 and seen[-1] == size and seen == sorted(seen)
    assert math.isfinite(sum(seen))


def test_uncompiled_scan_source_matches_compiled(synth) -> None:  # noqa: ANN001
    """Without numba the record scan runs its own source as plain Python: same result,
    garbage and a truncated tail included."""
    from strapnav.io import dataflash as df

    if not hasattr(df._scan_nb, "py_func"):
        pytest.skip("numba not installed: only one path exists")
    data = synth[4]["modern"].read_bytes()
    rng = np.random.default_rng(3)
    bad = data[:4000] + rng.integers(0, 256, 700, dtype=np.uint8).tobytes() + data[4000:-7]
    buf = np.frombuffer(bad, dtype=np.uint8)

    def lengths() -> np.ndarray:
        ln = np.full(256, -1, dtype=np.int32)
        ln[df.FMT_TYPE] = df.FMT_LEN
        return ln

    fast = df._scan_nb(buf, lengths())
    slow = df._scan_nb.py_func(buf, lengths())
    np.testing.assert_array_equal(fast[0], slow[0])
    np.testing.assert_array_equal(fast[1], slow[1])  # record lengths
    assert fast[2:] == slow[2:]
    assert fast[3] > 0 and fast[6] >= 0  # the garbage and the cut tail were seen


@pytest.mark.parametrize(("params", "messages", "expected"), [
    ({"GPS_DELAY_MS": 150.0, "GPS_TYPE": 1.0}, [], (0.15, "GPS_DELAY_MS")),
    # 0: the driver's lag, by the u-blox generation it reports (AP_GPS_UBLOX::get_lag)
    ({"GPS_DELAY_MS": 0.0, "GPS_TYPE": 1.0}, ["u-blox 1 HW: 00080000 SW: EXT CORE 3.01 (107900)"], 0.12),
    ({"GPS_DELAY_MS": 0.0, "GPS_TYPE": 2.0}, ["u-blox 1 HW: 00040007 SW: 7.03 (45969)"], 0.22),
    ({"GPS_DELAY_MS": 0.0, "GPS_TYPE": 1.0}, ["GPS 1: detected as u-blox at 115200 baud"], 0.22),
    ({"GPS_DELAY_MS": 0.0, "GPS_TYPE": 1.0}, [], None),  # not known which receiver
    ({"GPS_DELAY_MS": 0.0, "GPS_TYPE": 5.0}, ["u-blox 1 HW: 00080000"], None),  # NMEA: another driver
    ({"EK2_GPS_DELAY": 220.0}, [], (0.22, "EK2_GPS_DELAY")),  # before GPS_DELAY_MS
    ({"EKF_POS_DELAY": 200.0, "EKF_VEL_DELAY": 200.0}, [], (0.2, "EKF_POS_DELAY")),
    ({}, ["u-blox 1 HW: 00080000"], None),
])
def test_autopilot_gps_delay_from_params_and_messages(params: dict, messages: list, expected: object) -> None:
    from strapnav.io.ardupilot import autopilot_gps_delay

    got = autopilot_gps_delay(params, messages)
    if expected is None:
        assert got is None
    elif isinstance(expected, tuple):
        assert got == (pytest.approx(expected[0]), expected[1])
    else:  # the driver's lag: the source names the receiver
        assert got is not None and got[0] == pytest.approx(expected) and "u-blox" in got[1]
