"""Live MAVLink fusion (``strapnav live``) and the vehicle stand-in (``strapnav stream``).

References are independent of the code under test: offline ``replay`` of the same log
(a different engine: the compiled kernel over the whole log), the simulator's truth,
and pymavlink's own packers for the packets sent to ``live`` and for decoding what
``live --forward`` publishes. Network traffic stays on 127.0.0.1.
"""

from __future__ import annotations

import math
import os
import re
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2

from conftest import run_cli_in_process, shared_log
from strapnav.earth import geodetic_to_ned
from strapnav.ekf.state import FLAG_GPS_COAST
from strapnav.errors import InputError
from strapnav.io.live import OnlineClock, parse_connection, reset_parser
from strapnav.io.tlog import iter_tlog, read_tlog
from strapnav.output import read_solution_csv
from strapnav.pipeline import replay
from strapnav.pipeline.live import LiveFusion
from strapnav.sim import simulate
from strapnav.stream import Record, VehicleStandIn

SIM_SECONDS = 40.0
UNIX0 = 1_717_236_000_000_000  # the tlog writer's fixed epoch of boot time 0


# ------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory):
    """A simulated multirotor flight with motion, as a tlog, plus truth and replay. The
    IMU at 100 Hz (the simulator's default is 200): streamed at 20x that is still about
    2,500 packets a second over loopback, and the suite's dozen fusions of this flight
    take half the CPU."""
    res = simulate("multirotor", seed=3, duration_s=SIM_SECONDS, imu_rate_hz=100.0)
    path = tmp_path_factory.mktemp("live") / "flight.tlog"
    res.write_tlog(path)
    sol = replay(read_tlog(path))
    msgs = list(iter_tlog(path.read_bytes()))
    return {"path": path, "truth": res.truth, "replay": sol, "msgs": msgs}


def _fuse(msgs, **kw) -> tuple[LiveFusion, dict[str, np.ndarray]]:
    rows = []
    f = LiveFusion(on_final=rows.append, **kw)
    for ts, m in msgs:
        f.add(m, ts)
    f.finish()
    return f, {
        "t": np.array([r.t_us for r in rows], dtype=np.int64),
        "x": np.array([r.x for r in rows]),
        "sd": np.array([r.sd for r in rows]),
        "flags": np.array([r.flags for r in rows], dtype=np.int64),
        "gsf": np.array([r.gsf for r in rows]).reshape(len(rows), 2),
    }


def _assert_same_as_replay(out: dict[str, np.ndarray], sol) -> None:  # noqa: ANN001
    assert out["t"].shape == sol.t_us.shape
    np.testing.assert_array_equal(out["t"], sol.t_us)
    np.testing.assert_allclose(out["x"], sol.x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(out["sd"], sol.sd, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(out["flags"], sol.flags)
    np.testing.assert_allclose(out["gsf"], sol.gsf, rtol=0, atol=1e-9)  # the EKF-GSF columns too


def _pack(msg, sysid: int = 1, compid: int = 1, seq: int = 0):  # noqa: ANN001, ANN202
    link = mav2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    link.seq = seq % 256
    buf = msg.pack(link)
    return mav2.MAVLink(None).decode(bytearray(buf))


# ------------------------------------------------------------------------ connections
def test_parse_connection_forms() -> None:
    assert parse_connection("udpin:127.0.0.1:14550").port == 14550
    s = parse_connection("udpin:14551")
    assert (s.kind, s.host, s.port) == ("udpin", "127.0.0.1", 14551)  # loopback unless told otherwise
    assert parse_connection("udpin::14552").host == "127.0.0.1"
    assert parse_connection("udp:0.0.0.0:14553").host == "0.0.0.0"
    assert parse_connection("udp:0.0.0.0:14553").kind == "udpin"
    assert parse_connection("tcp:localhost:5760").kind == "tcp"
    for bad in ("udpin:127.0.0.1:0", "udpin:abc", "udpout::14550", "tcp:host:99999", ""):
        with pytest.raises(InputError):
            parse_connection(bad)


def test_parse_connection_refuses_files(tmp_path: Path, flight) -> None:  # noqa: ANN001
    """A file is never handed to mavutil (SPEC §4), whatever its name looks like."""
    for name in (str(flight["path"]), "/bin/true", "log.tlog", "x.elf", str(tmp_path)):
        with pytest.raises(InputError) as ei:
            parse_connection(name)
        assert "not a connection" in str(ei.value) or "serial" in str(ei.value)
    with pytest.raises(InputError, match="file"):
        parse_connection(str(flight["path"]))
    plain = tmp_path / "ttyFAKE"
    plain.write_text("")
    with pytest.raises(InputError):
        parse_connection(str(plain))


# ----------------------------------------------------------------- fusion, in-process
def test_fusion_in_record_order_equals_replay(flight) -> None:  # noqa: ANN001
    """The tlog's own order puts the IMU sample before the GPS fix of the same time;
    offline replay fuses the fix first. Rollback makes the rows identical."""
    f, out = _fuse(flight["msgs"])
    _assert_same_as_replay(out, flight["replay"])
    assert f.stats.reordered > 0  # the tie case was exercised
    assert f.stats.seq_lost == 0 and f.stats.bad_packets == 0


def test_fusion_shuffled_ties_duplicates_and_strangers(flight) -> None:  # noqa: ANN001
    """Same-time packets in random order, every 7th packet twice, another vehicle and a
    GCS on the link: still the replay rows; the extras are counted."""
    rng = np.random.default_rng(5)
    msgs = list(flight["msgs"])
    # shuffle within groups of equal record time
    out_msgs = []
    i = 0
    while i < len(msgs):
        j = i
        while j < len(msgs) and msgs[j][0] == msgs[i][0]:
            j += 1
        grp = msgs[i:j]
        out_msgs.extend(grp[k] for k in rng.permutation(len(grp)))
        i = j
    hb_gcs = _pack(mav2.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3), sysid=255, compid=190)
    other = _pack(mav2.MAVLink_highres_imu_message(5_000_000, 1, 2, 3, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 63),
                  sysid=2)
    stream = []
    for k, (ts, m) in enumerate(out_msgs):
        stream.append((ts, m))
        if k % 7 == 3:
            stream.append((ts + 10, m))
        if k % 50 == 0:
            stream.append((ts, hb_gcs))
            stream.append((ts, other))
    f, out = _fuse(stream)
    _assert_same_as_replay(out, flight["replay"])
    assert f.stats.duplicates > 0
    assert f.stats.other_systems[255] > 0 and f.stats.other_systems[2] > 0


def test_malformed_packets_are_counted_never_fatal(flight) -> None:  # noqa: ANN001
    """Corrupted copies (bad CRC) and junk datagrams between the real packets: counted
    as malformed, the rows are still replay's."""
    parser = mav2.MAVLink(None)
    parser.robust_parsing = True
    stream = []
    rng = np.random.default_rng(2)
    for k, (ts, m) in enumerate(flight["msgs"]):
        buf = bytearray(m.get_msgbuf())
        chunks = [bytes(buf)]
        if k % 25 == 0:
            bad = bytearray(buf)
            bad[-1] ^= 0xFF  # CRC
            chunks.insert(0, bytes(bad))
        if k % 40 == 0:
            chunks.insert(0, rng.integers(0, 256, 17, dtype=np.uint8).tobytes())
        for c in chunks:  # one datagram each, as over UDP
            for mm in parser.parse_buffer(bytearray(c)) or []:
                stream.append((ts, mm))
            if parser.buf_index < len(parser.buf):
                reset_parser(parser)
    f, out = _fuse(stream)
    _assert_same_as_replay(out, flight["replay"])
    assert f.stats.bad_packets >= len(flight["msgs"]) // 25


def _without(msgs, mtype: str, t0_s: float, t1_s: float):  # noqa: ANN001, ANN202
    lo, hi = UNIX0 + int(t0_s * 1e6), UNIX0 + int(t1_s * 1e6)
    return [(ts, m) for ts, m in msgs if not (m.get_type() == mtype and lo <= ts < hi)]


def test_short_imu_gap_is_predicted_across(flight) -> None:  # noqa: ANN001
    f, out = _fuse(_without(flight["msgs"], "HIGHRES_IMU", 20.0, 20.4))
    assert f.stats.reinits == 0
    t = out["t"] * 1e-6
    gap = np.diff(t)
    assert 0.39 < gap.max() < 0.45  # one long step over the gap, then rows again
    assert t[-1] > SIM_SECONDS
    truth = flight["truth"]
    k = np.searchsorted(truth.t_us, out["t"])
    err = geodetic_to_ned(out["x"][:, :3], truth.origin_llh) - truth.ned[k]
    after = (t > 20.4) & (t < 21.5)
    assert np.abs(err[after]).max() < 5.0


def test_long_imu_gap_handled_as_replay_handles_it(flight) -> None:  # noqa: ANN001
    """A 3 s IMU gap: the live path follows the pipeline's policy, exactly as replay of
    the same data does (predict across; re-initialise only if the filter diverges)."""
    from dataclasses import replace

    f, out = _fuse(_without(flight["msgs"], "HIGHRES_IMU", 20.0, 23.0))
    log = read_tlog(flight["path"])
    def cut(s):  # noqa: ANN001, ANN202 - HIGHRES_IMU carries the IMU and the magnetometer
        return s.select((s.t_us < 20_000_000) | (s.t_us >= 23_000_000))

    sol = replay(replace(log, imu=cut(log.imu), mag=cut(log.mag)))
    _assert_same_as_replay(out, sol)
    t = out["t"] * 1e-6
    assert t[-1] > SIM_SECONDS - 1.0 and not ((t > 20.0) & (t < 23.0)).any()
    truth = flight["truth"]
    k = np.searchsorted(truth.t_us, out["t"])
    err = geodetic_to_ned(out["x"][:, :3], truth.origin_llh) - truth.ned[k]
    assert np.abs(err[t > 26.0, :2]).max() < 5.0


def test_origin_kept_while_realigning(flight) -> None:  # noqa: ANN001
    """While the navigator re-aligns (after a 3 s IMU hole) the session still knows the
    NED origin its rows are written in (found by the fuzzer: the live CSV writer asserted)."""
    msgs = _without(flight["msgs"], "HIGHRES_IMU", 20.0, 23.0)
    f = LiveFusion()
    seen_unaligned = False
    for ts, m in msgs:
        f.add(m, ts)
        if ts > UNIX0 + 23_000_000 and not f.nav.aligned and f.nav.first_init is not None:
            seen_unaligned = True
            assert f.origin is not None
            np.testing.assert_allclose(f.origin, flight["replay"].origin_llh)
    assert seen_unaligned, "the hole must make the navigator re-align"


def test_gps_loss_coasts_and_sigma_grows(flight) -> None:  # noqa: ANN001
    f, out = _fuse(_without(flight["msgs"], "GPS_RAW_INT", 20.0, 32.0))
    t = out["t"] * 1e-6
    coast = (out["flags"] & FLAG_GPS_COAST) != 0
    assert not coast[t < 19.9].any()
    assert coast[(t > 23.0) & (t < 32.0)].all()
    assert not coast[t > 34.0].any()
    sd_h = np.hypot(out["sd"][:, 0], out["sd"][:, 1])
    at = lambda s: sd_h[np.searchsorted(t, s)]  # noqa: E731
    assert at(31.9) > 2.0 * at(19.9)
    assert at(38.0) < 0.5 * at(31.9)
    assert f.stats.rows_coast > 0


def test_online_clock_reboot_step_and_epoch() -> None:
    c = OnlineClock()
    arr0 = 1_700_000_000_000_000

    def push(key: str, t_raw: int, t_arr: int) -> list[tuple[int | None, str]]:
        return [(t, st) for _, t, st, _, _ in c.push(key, t_raw, (0.0,) * 12, t_arr)]

    for k in range(50):
        boot = 100_000_000 + k * 20_000
        assert push("IMU:HIGHRES_IMU:0", boot, arr0 + boot + 50_000) == [(boot, "ok")]
    # UNIX-epoch GPS time, mapped through SYSTEM_TIME
    unix0 = 1_690_000_000_000_000
    c.system_time(unix0 + 101_000_000, 101_000_000)
    assert push("GPS:GPS_RAW_INT:0", unix0 + 100_500_000, arr0 + 100_500_000 + 80_000) == [(100_500_000, "ok")]
    # GPS stamp 0: given the boot stamp of the boot-stamped sample received before it
    # (whatever the link's pace)
    assert push("GPS:GPS_RAW_INT:0", 0, arr0 + 100_700_000 + 50_000) == [(100_980_000, "ok")]
    assert c.timed_by_arrival == 1
    # the ground station's clock steps 60 s: boot time goes on; the samples are held
    # until five more confirm the step, then all of them are released (none dropped)
    out = []
    for k in range(6):
        b = 101_100_000 + k * 20_000
        out += push("IMU:HIGHRES_IMU:0", b, arr0 + 60_000_000 + b)
    assert [st for _, st in out] == ["ok"] * 6 and c.gcs_steps == 1 and c.holding == 0
    # a lone junk stamp (d off for one sample only) is dropped, its neighbours kept
    out = push("IMU:HIGHRES_IMU:0", 101_300_000, arr0 + 160_000_000 + 101_300_000)
    for k in range(1, 6):
        b = 101_300_000 + k * 20_000
        out += push("IMU:HIGHRES_IMU:0", b, arr0 + 60_000_000 + b)
    assert [st for _, st in out] == ["junk"] + ["ok"] * 5 and c.holding == 0 and c.junk == 1
    # reboot: boot time restarts near zero; the first sample of the new boot is kept
    out = []
    for k in range(6):
        out += push("IMU:HIGHRES_IMU:0", 1_000_000 + k * 20_000, arr0 + 200_000_000 + k * 20_000)
    assert [st for _, st in out] == ["reboot"] + ["ok"] * 5 and c.reboots == 1 and out[0][0] == 1_000_000


def test_online_clock_decides_as_the_tlog_reader(tmp_path: Path) -> None:
    """A simulated tlog with an autopilot reboot and a junk stamp: the online clock keeps
    exactly the samples, with exactly the stamps, that the tlog reader keeps."""
    from strapnav.io.mavlink import message_rows
    from strapnav.io.tlog import iter_tlog

    res = simulate("multirotor", seed=2, duration_s=30.0, imu_rate_hz=50.0)
    p1, p2 = tmp_path / "a.tlog", tmp_path / "b.tlog"
    res.write_tlog(p1)
    res.write_tlog(p2, unix_epoch_start_us=UNIX0 + 60_000_000)  # boots again a minute later
    both = tmp_path / "reboot.tlog"
    both.write_bytes(p1.read_bytes() + p2.read_bytes())
    log = read_tlog(both)
    assert len(log.boot_segments) == 2
    c = OnlineClock()
    kept: dict[int, list[int]] = {0: [], 1: []}
    seg = 0
    for ts, m in iter_tlog(both.read_bytes()):
        for key, traw, row in message_rows(m):
            for k, t, st, _, _ in c.push(key, traw, row, ts):
                seg += st == "reboot"
                if k == "IMU:HIGHRES_IMU:0" and t is not None:
                    kept[seg].append(t)
    for k, t, _st, _, _ in c.flush():
        if k == "IMU:HIGHRES_IMU:0" and t is not None:
            kept[seg].append(t)
    for i, s in enumerate(log.boot_segments):
        np.testing.assert_array_equal(np.array(kept[i]), s.imu.t_us)


def test_stand_in_answers_requests_and_thins(flight) -> None:  # noqa: ANN001
    class FakeLink:
        signed = False
        spec = "fake"

        def __init__(self) -> None:
            self.mav = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
            self.sent: list = []
            self.raw: list[bytes] = []

        def send(self, msg, sysid=None, compid=None):  # noqa: ANN001, ANN202
            self.sent.append((msg, sysid, compid, self.mav.seq))

        def send_raw(self, buf: bytes) -> None:
            self.raw.append(buf)

        def recv(self, timeout: float) -> list:
            return []

    recs = [Record(ts, bytes(m.get_msgbuf()), m) for ts, m in flight["msgs"][:2000]]
    fl = FakeLink()
    v = VehicleStandIn(recs, fl, speed=1000.0, wait_gcs=False)
    req = _pack(mav2.MAVLink_command_long_message(1, 1, mav2.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                  mav2.MAVLINK_MSG_ID_SCALED_PRESSURE, 100_000, 0, 0, 0, 0, 0),
                sysid=255, compid=190)
    v.handle(req)
    ack = fl.sent[-1][0]
    assert ack.get_type() == "COMMAND_ACK" and ack.command == 511 and ack.result == mav2.MAV_RESULT_ACCEPTED
    assert fl.sent[-1][1:3] == (1, 1)
    v.handle(_pack(mav2.MAVLink_command_long_message(1, 1, mav2.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                     mav2.MAVLINK_MSG_ID_SYSTEM_TIME, -1, 0, 0, 0, 0, 0),
                   sysid=255, compid=190))
    v.run()
    types = [mav2.MAVLink(None).decode(bytearray(b)).get_type() for b in fl.raw]
    n_rec_baro = sum(r.msg.get_type() == "SCALED_PRESSURE" for r in recs)
    assert abs(types.count("SCALED_PRESSURE") - n_rec_baro / 2) <= 1  # 20 Hz thinned to 10 Hz
    assert types.count("SYSTEM_TIME") == 0
    assert types.count("HIGHRES_IMU") == sum(r.msg.get_type() == "HIGHRES_IMU" for r in recs)


# --------------------------------------------------------------- over loopback UDP
def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "strapnav.cli", *args]


def _pair(tlog: Path, csv: Path, drop: float = 0.0, speed: float = 20.0, live_extra: tuple[str, ...] = (),
          stream_extra: tuple[str, ...] = ()) -> tuple[subprocess.CompletedProcess, subprocess.CompletedProcess]:
    """``strapnav stream`` (a process: the vehicle) into ``strapnav live`` (this process)
    over UDP. The stream waits for live's first heartbeat (``--wait-timeout``)."""
    port = _free_port()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    # the stream's output goes to files: nobody reads a pipe while live runs here
    with open(csv.with_suffix(".stream.out"), "w+") as so, open(csv.with_suffix(".stream.err"), "w+") as se:
        st = subprocess.Popen(
            _cli("stream", str(tlog), f"udpout:127.0.0.1:{port}", "--speed", str(speed), "--drop", str(drop),
                 "--seed", "11", "--wait-timeout", "25", *stream_extra),
            stdout=so, stderr=se, text=True, env=env)
        try:
            live = run_cli_in_process("live", f"udpin:127.0.0.1:{port}", "-o", str(csv), "--idle-exit",
                                      "1.5", "--heartbeat-timeout", "25", *live_extra)
            st.wait(timeout=60)
        finally:
            if st.poll() is None:
                st.kill()
                st.wait()
        so.seek(0)
        se.seek(0)
        return live, subprocess.CompletedProcess(st.args, st.returncode, so.read(), se.read())


def _pos_error(csv: dict[str, np.ndarray], truth) -> np.ndarray:  # noqa: ANN001
    t_us = np.round(csv["time_s"] * 1e6).astype(np.int64)
    k = np.searchsorted(truth.t_us, t_us)
    assert np.array_equal(truth.t_us[k], t_us)
    llh = np.stack([np.radians(csv["lat_deg"]), np.radians(csv["lon_deg"]), csv["alt_m"]], axis=1)
    return np.linalg.norm(geodetic_to_ned(llh, truth.origin_llh) - truth.ned[k], axis=1)


def _assert_csv_equals_replay(got: dict[str, np.ndarray], sol, n: int | None = None) -> None:  # noqa: ANN001
    """The live CSV equals offline replay's rows (all of them, or the first ``n``), to
    the CSV's printed precision."""
    from strapnav.output import csv_table

    ref = csv_table(sol.t_us, sol.x, sol.sd, sol.flags, sol.origin_llh)
    if n is None:
        assert got["time_s"].shape[0] == ref.shape[0] == len(sol)
    else:
        ref = ref[:n]
        got = {k: v[:n] for k, v in got.items()}
        assert got["time_s"].shape[0] == n
    np.testing.assert_allclose(got["time_s"], ref[:, 0], atol=1e-6)
    for j, name in enumerate(("lat_deg", "lon_deg"), start=1):
        np.testing.assert_allclose(got[name], ref[:, j], atol=1e-8)  # CSV keeps 9 decimals
    for j, name in list(enumerate(("alt_m", "north_m", "east_m", "down_m", "vn_mps", "ve_mps", "vd_mps",
                                   "roll_deg", "pitch_deg", "yaw_deg"), start=3)):
        np.testing.assert_allclose(got[name], ref[:, j], atol=1e-6 + 5e-5)  # printed to 4 decimals
    np.testing.assert_array_equal(got["flags"], sol.flags[: got["flags"].shape[0]])


@pytest.fixture(scope="module")
def udp_noloss(flight, tmp_path_factory: pytest.TempPathFactory):  # noqa: ANN001
    d = tmp_path_factory.mktemp("udp")
    csv = d / "live.csv"
    fwd_port = _free_port()
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)  # capped by net.core.rmem_max
    rx.bind(("127.0.0.1", fwd_port))
    rx.settimeout(0.2)
    packets: list[bytes] = []
    done = threading.Event()

    def drain() -> None:  # a ground station reading the forwarded state
        while not done.is_set():
            try:
                packets.append(rx.recv(65535))
            except TimeoutError:
                continue

    th = threading.Thread(target=drain, daemon=True)
    th.start()
    try:
        live, st = _pair(flight["path"], csv, live_extra=("--forward", f"udpout:127.0.0.1:{fwd_port}",
                                                          "--forward-rate", "50"))
    finally:
        time.sleep(0.3)
        done.set()
        th.join(5)
        rx.close()
    return {"live": live, "stream": st, "csv": csv, "forward": packets}


def test_udp_stream_into_live_equals_replay(flight, udp_noloss) -> None:  # noqa: ANN001
    live, st = udp_noloss["live"], udp_noloss["stream"]
    assert st.returncode == 0, st.stderr
    assert live.returncode == 0, live.stderr
    assert "Traceback" not in live.stderr
    assert "acknowledged" in live.stderr  # SET_MESSAGE_INTERVAL answered by the stand-in
    _assert_csv_equals_replay(read_solution_csv(udp_noloss["csv"]), flight["replay"])


@pytest.mark.parametrize("name", ["PHX_2018-09-17_16-44-06.tlog", "UAVLV_vtol.tlog"])
def test_low_rate_real_tlog_streamed_live_equals_replay(name: str, tmp_path: Path) -> None:
    """The two low-rate telemetry logs (0.9 and 3.8 Hz IMU; PHX with an autopilot reboot,
    a divergence and fixes without usable stamps), streamed at 200x with no loss: the
    live CSV is replay's row for row, and the summary counts are replay's. Over TCP:
    at 200x a 2-core machine under the suite's load cannot parse PHX's 29,000 packets as
    fast as they come, and UDP would drop some (UDP is covered by the simulated flight
    at 20x above)."""
    from strapnav.io import open_log

    path = shared_log(name)
    sol = replay(open_log(path, quiet=True))
    csv = tmp_path / "live.csv"
    port = _free_tcp_port()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    here, there = f"tcp:127.0.0.1:{port}", f"tcpin:127.0.0.1:{port}"
    stream = subprocess.Popen(_cli("stream", str(path), there, "--speed", "200", "--wait-timeout", "40"),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        _wait_line(stream, "streaming", 30)  # the server listens before live connects
        # --no-request: the stand-in would otherwise thin bursts to the requested rates
        live = run_cli_in_process("live", here, "-o", str(csv), "--idle-exit", "2", "--heartbeat-timeout", "40",
                                  "--no-request")
        stream.communicate(timeout=60)
    finally:
        if stream.poll() is None:
            stream.kill()
            stream.communicate()
    assert live.returncode == 0, live.stderr
    _assert_csv_equals_replay(read_solution_csv(csv), sol)
    for src, s in sol.innovations.summary().items():
        assert re.search(rf"{src}\s*:\s*{s['accepted']} accepted,\s*{s['rejected']} rejected", live.stderr), src
    n_reinit = len(sol.meta.get("reinit_s", []))
    assert (f"{n_reinit} re-initialisation(s) after divergence" in live.stderr) == (n_reinit > 0)
    assert len(sol.meta.get("segments", [])) == (2 if name.startswith("PHX") else 0)


def test_udp_forward_publishes_the_fused_state(flight, udp_noloss) -> None:  # noqa: ANN001
    parser = mav2.MAVLink(None)
    gpi, att = {}, {}  # by time_boot_ms: the pair of a row (a datagram each; UDP may drop one)
    for p in udp_noloss["forward"]:
        for m in parser.parse_buffer(bytearray(p)) or []:
            if m.get_srcSystem() != 250 or m.get_srcComponent() != 197:
                continue
            if m.get_type() == "GLOBAL_POSITION_INT":
                gpi[m.time_boot_ms] = m
            elif m.get_type() == "ATTITUDE":
                att[m.time_boot_ms] = m
    sol = flight["replay"]
    both = sorted(set(gpi) & set(att))
    assert len(both) > 0.9 * len(sol), (len(gpi), len(att), len(sol))
    t_ms = sol.t_us // 1000
    for t in both[::50]:
        m, a = gpi[t], att[t]
        k = int(np.searchsorted(t_ms, t))
        assert t_ms[k] == t
        assert abs(m.lat * 1e-7 - math.degrees(sol.lat[k])) < 1.1e-7
        assert abs(m.lon * 1e-7 - math.degrees(sol.lon[k])) < 1.1e-7
        assert abs(m.alt * 1e-3 - sol.height[k]) < 1.1e-3
        assert abs(m.vx * 0.01 - sol.vel_ned[k, 0]) < 0.006
        assert abs(a.yaw - sol.yaw[k]) < 1e-6 and abs(a.roll - sol.roll[k]) < 1e-6


def test_udp_five_percent_loss(flight, udp_noloss, tmp_path: Path) -> None:  # noqa: ANN001
    csv = tmp_path / "lossy.csv"
    live, st = _pair(flight["path"], csv, drop=0.05)
    assert st.returncode == 0 and live.returncode == 0, live.stderr
    assert "dropped on purpose" in st.stderr
    lossy = read_solution_csv(csv)
    clean = read_solution_csv(udp_noloss["csv"])
    assert lossy["time_s"][-1] > SIM_SECONDS - 0.1  # ran to the end
    m = [int(x) for x in live.stderr.split("vehicle messages, ")[1].split(" lost")[0:1]]
    assert m[0] > 0.03 * len(flight["msgs"])  # the losses were seen (sequence gaps)
    e_clean = _pos_error(clean, flight["truth"])
    e_lossy = _pos_error(lossy, flight["truth"])
    rms = lambda e: float(np.sqrt(np.mean(e**2)))  # noqa: E731
    assert rms(e_lossy) <= 2.0 * rms(e_clean)
    assert np.max(e_lossy) <= 2.0 * max(np.max(e_clean), 1.0)


def test_udp_signed_link(flight, tmp_path: Path) -> None:  # noqa: ANN001
    """A signed link: with the key it fuses; with the wrong key nothing is accepted."""
    key = ("--signing-key", "correct horse battery staple")
    csv = tmp_path / "signed.csv"
    live, st = _pair(flight["path"], csv, live_extra=key + ("--duration", "8"), stream_extra=key
                     + ("--duration", "3"))
    assert st.returncode == 0 and live.returncode == 0, live.stderr
    got = read_solution_csv(csv)
    sol = flight["replay"]
    n = got["time_s"].shape[0]
    assert n > 100
    np.testing.assert_allclose(got["time_s"], sol.t_us[:n] * 1e-6, atol=1e-6)
    np.testing.assert_allclose(got["north_sd_m"], sol.sd_pos_ned[:n, 0], atol=1e-4)
    bad = tmp_path / "bad.csv"
    # (--idle-exit off: the wrong-key session must end on the heartbeat timeout, not race it)
    live, st = _pair(flight["path"], bad, live_extra=("--signing-key", "wrong", "--heartbeat-timeout", "1",
                                                      "--idle-exit", "60"),
                     stream_extra=key + ("--wait-timeout", "1.5"))
    assert live.returncode == 2
    assert "no heartbeat" in live.stderr and "Traceback" not in live.stderr


def test_live_heartbeat_timeout_is_one_line() -> None:
    """In this process: an interpreter start costs 3 s of CPU, and the link-loss tests
    below run ``live`` as a process of its own."""
    port = _free_port()
    t0 = time.monotonic()
    p = run_cli_in_process("live", f"udpin:{port}", "--heartbeat-timeout", "0.5", "-q")
    assert p.returncode == 2
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "no heartbeat" in lines[0] and f"127.0.0.1:{port}" in lines[0]
    assert time.monotonic() - t0 < 30


def test_live_refuses_a_file_path(flight) -> None:  # noqa: ANN001
    p = subprocess.run(_cli("live", str(flight["path"]), "-q"), capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "replay" in p.stderr and "Traceback" not in p.stderr


# ------------------------------------------------------------ serial (pseudo-terminal)
class _PtyVehicleLink:
    """The vehicle's end of a pseudo-terminal pair, with the few :class:`Link` methods
    :class:`VehicleStandIn` uses: raw bytes out of the master fd, pymavlink's own
    parser for what the ground station sends back."""

    signed = False
    spec = "pty master"

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self.mav = mav2.MAVLink(self, srcSystem=1, srcComponent=1)
        self.mav.robust_parsing = True

    def write(self, buf: bytes) -> None:
        os.write(self.fd, bytes(buf))

    def send(self, msg, sysid: int | None = None, compid: int | None = None) -> None:  # noqa: ANN001
        if sysid is not None:
            self.mav.srcSystem = sysid
        if compid is not None:
            self.mav.srcComponent = compid
        self.mav.send(msg)

    def send_raw(self, buf: bytes) -> None:
        os.write(self.fd, buf)

    def recv(self, timeout: float) -> list:
        import select

        r, _, _ = select.select([self.fd], [], [], timeout)
        if not r:
            return []
        data = os.read(self.fd, 65536)
        return [(0, 0, m) for m in self.mav.parse_buffer(bytearray(data)) or []]


@pytest.mark.skipif(not hasattr(os, "openpty"), reason="needs pseudo-terminals")
def test_serial_pty_live_equals_replay(tmp_path: Path) -> None:
    """`live /dev/pts/N --baud 57600` (pyserial, as for a telemetry radio): a simulated
    flight written into the other end of a pseudo-terminal gives replay's rows. Closing
    that end (the device going away) is a disconnect, not a crash."""
    import tty

    pytest.importorskip("serial")
    res = simulate("multirotor", seed=0, duration_s=25, imu_rate_hz=50)
    path = tmp_path / "pty.tlog"
    res.write_tlog(path)
    sol = replay(read_tlog(path))
    recs = [Record(ts, bytes(m.get_msgbuf()), m) for ts, m in iter_tlog(path.read_bytes())]
    master, slave = os.openpty()
    try:
        tty.setraw(slave)  # no echo / line editing for bytes written before live opens it
        name = os.ttyname(slave)
        assert parse_connection(name, 57600).kind == "serial"
        csv = tmp_path / "pty.csv"
        live = subprocess.Popen(_cli("live", name, "--baud", "57600", "-o", str(csv), "--idle-exit", "2",
                                     "--heartbeat-timeout", "20", "--link-timeout", "0.5"),
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                env=dict(os.environ, PYTHONUNBUFFERED="1"))
        try:
            v = VehicleStandIn(recs, _PtyVehicleLink(master), speed=10.0, wait_timeout_s=20)
            st = v.run()
            # live has taken every packet once it reports the silence after the flight;
            # only then does the device go away (event-driven, no timed sleep)
            seen = _wait_line(live, "link lost: no packets for", 60)
            os.close(master)
            master = -1
            out, err = live.communicate(timeout=30)
            err = seen + err
        finally:
            if live.poll() is None:
                live.kill()
                live.communicate()
    finally:
        for fd in (master, slave):
            if fd >= 0:
                os.close(fd)
    assert st.gcs_seen and st.acks > 0  # live spoke over the tty and asked for rates
    assert live.returncode == 0, err
    assert "Traceback" not in err and f"connected to {name}@57600" in err
    assert "0 malformed" in err and "1 disconnect(s)" in err
    _assert_csv_equals_replay(read_solution_csv(csv), sol)


# ----------------------------------------------- link loss and reconnect (udp and tcp)
def _write_tlog_part(msgs, path: Path) -> Path:  # noqa: ANN001
    """A tlog of some records: 8-byte big-endian UNIX us, then the packet."""
    path.write_bytes(b"".join(struct.pack(">Q", ts) + bytes(m.get_msgbuf()) for ts, m in msgs))
    return path


def _wait_line(proc: subprocess.Popen, needle: str, timeout_s: float) -> str:
    """Read ``proc.stderr`` until a line with ``needle`` (the process is listening)."""
    import select

    t_end = time.monotonic() + timeout_s
    seen = ""
    while time.monotonic() < t_end:
        r, _, _ = select.select([proc.stderr], [], [], 0.2)
        if r:
            line = proc.stderr.readline()
            seen += line
            if needle in line:
                return seen
            if not line:
                break
    raise AssertionError(f"no {needle!r} from {proc.args}: {seen}")


@pytest.mark.parametrize("transport", ["udp", "tcp"])
def test_link_loss_and_reconnect(flight, tmp_path: Path, transport: str) -> None:  # noqa: ANN001
    """The vehicle goes silent for longer than --link-timeout (its first stream process
    ends; over TCP the server closes the connection and is gone), then comes back (a
    second process streams the rest of the flight; over TCP `live` reconnects to it).
    live reports the loss and the reconnect, and -- no packet being lost on loopback --
    the rows, before and after the gap, are still replay's rows."""
    split = UNIX0 + 20_000_000
    part1 = _write_tlog_part([(t, m) for t, m in flight["msgs"] if t < split], tmp_path / "part1.tlog")
    part2 = _write_tlog_part([(t, m) for t, m in flight["msgs"] if t >= split], tmp_path / "part2.tlog")
    port = _free_port() if transport == "udp" else _free_tcp_port()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    csv = tmp_path / "reconnect.csv"
    stream_url = f"udpout:127.0.0.1:{port}" if transport == "udp" else f"tcpin:127.0.0.1:{port}"
    live_url = f"udpin:127.0.0.1:{port}" if transport == "udp" else f"tcp:127.0.0.1:{port}"

    def stream(part: Path) -> subprocess.Popen:
        return subprocess.Popen(_cli("stream", str(part), stream_url, "--speed", "20", "--wait-timeout", "20"),
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)

    procs: list[subprocess.Popen] = []
    try:
        s1 = stream(part1)
        procs.append(s1)
        if transport == "tcp":
            _wait_line(s1, "streaming", 30)  # the server listens before live connects
        live = subprocess.Popen(_cli("live", live_url, "-o", str(csv), "--link-timeout", "0.5",
                                     "--heartbeat-timeout", "25"),
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        procs.append(live)
        s1.communicate(timeout=60)
        assert s1.returncode == 0
        # event-driven, not timed: the vehicle comes back once live has reported the loss
        seen = _wait_line(live, "link lost: no packets for", 60)
        s2 = stream(part2)
        procs.append(s2)
        _, s2_err = s2.communicate(timeout=60)
        assert s2.returncode == 0, s2_err
        assert "requests answered: COMMAND_LONG 511" in s2_err  # live asked again after the gap
        seen += _wait_line(live, "link lost: no packets for", 60)  # silent again after the flight
        live.send_signal(signal.SIGINT)
        out, err = live.communicate(timeout=30)
        err = seen + err
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()
    assert live.returncode == 0, err
    assert "Traceback" not in err
    assert err.count("link lost: no packets for") == 2 and err.count("link back after") == 1
    summary = [ln for ln in err.splitlines() if ln.startswith("link lost ")]
    # lost twice: the gap, and the silence after the flight until the SIGINT
    assert len(summary) == 1 and summary[0].startswith("link lost 2 time(s), longest silence ")
    assert "(still lost at the end)" in summary[0]
    assert float(summary[0].split("longest silence ")[1].split(" s")[0]) >= 0.5  # --link-timeout
    if transport == "tcp":
        # each stream process closed its connection when done; live reconnected to the second
        assert "2 disconnect(s), 1 reconnect(s)" in summary[0]
        assert f"tcp:127.0.0.1:{port}: disconnected; reopening every" in err
        assert f"tcp:127.0.0.1:{port}: reconnected" in err
    got = read_solution_csv(csv)
    assert (got["time_s"] > 30.0).sum() > 100  # rows after the gap
    _assert_csv_equals_replay(got, flight["replay"])


def _free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_tcp_connect_refused_is_one_line() -> None:
    p = run_cli_in_process("live", f"tcp:127.0.0.1:{_free_tcp_port()}", "-q")
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert p.returncode == 2 and len(lines) == 1 and "cannot open link" in lines[0]


# ----------------------------------------------------------------------- Ctrl-C
def test_sigint_ends_cleanly_with_rows_flushed(flight, tmp_path: Path) -> None:  # noqa: ANN001
    """SIGINT mid-flight: exit 0, the CSV holds a header and every row so far (final
    rows equal replay's), the summary is printed one item a line, no traceback."""
    port = _free_port()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    csv = tmp_path / "sigint.csv"
    live = subprocess.Popen(_cli("live", f"udpin:127.0.0.1:{port}", "-o", str(csv), "--heartbeat-timeout", "25"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    st = None
    try:
        st = subprocess.Popen(_cli("stream", str(flight["path"]), f"udpout:127.0.0.1:{port}", "--speed", "4",
                                   "--duration", "12", "--wait-timeout", "25", "-q"),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        t_end = time.monotonic() + 40
        while time.monotonic() < t_end:  # until rows are flowing
            if csv.exists() and csv.read_text().count("\n") > 200:
                break
            time.sleep(0.1)
        live.send_signal(signal.SIGINT)
        t_sig = time.monotonic()
        out, err = live.communicate(timeout=20)
        t_exit = time.monotonic() - t_sig
    finally:
        for p in (live, st):
            if p is not None and p.poll() is None:
                p.kill()
                p.communicate()
    assert live.returncode == 0, err
    assert t_exit < 10
    assert "Traceback" not in err and "KeyboardInterrupt" not in err
    lines = err.splitlines()
    assert "interrupted (SIGINT): finishing" in lines
    assert sum(ln.startswith("solution: ") for ln in lines) == 1
    assert sum(ln.startswith("link: ") for ln in lines) == 1
    assert sum(ln.startswith("streams used: ") for ln in lines) == 1
    assert any(ln.startswith("link lost 0 time(s); ended by interrupted (SIGINT)") for ln in lines)
    text = csv.read_text()
    assert text.startswith("time_s,lat_deg,lon_deg,") and text.endswith("\n")
    got = read_solution_csv(csv)
    n = got["time_s"].shape[0]
    assert f"wrote {csv} ({n} rows)" in out
    sol = flight["replay"]
    assert 200 < n < len(sol)  # stopped mid-flight
    # the last row was still provisional when the signal came: the GPS fix of its time
    # stamp may not have arrived yet, so only the rows before it must equal replay's
    np.testing.assert_allclose(got["time_s"][-1], sol.t_us[n - 1] * 1e-6, atol=1e-6)
    _assert_csv_equals_replay(got, sol, n=n - 1)
