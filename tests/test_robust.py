"""Issue 10: robust to any input. One test (or a few) per numbered case of the issue
(case 10, the filter after DKLA's crash, belongs to the filter pipeline work).

References are independent of the code under test: values written by the test
itself (synthetic DataFlash records, pymavlink packets), the simulator's truth, byte
hashes of the inputs, the MANIFEST's facts about the shared logs.
"""

from __future__ import annotations

import hashlib
import os
import re
import socket
import struct
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2

from conftest import ROOT, run_cli_in_process, shared_log
from strapnav.io.dataflash_writer import write_dataflash
from strapnav.sensors import ImuSamples
from strapnav.sim import simulate

SRC = ROOT / "src"


def _env(**extra: str) -> dict[str, str]:
    env = dict(os.environ, PYTHONPATH=str(SRC) + os.pathsep + os.environ.get("PYTHONPATH", ""), MPLBACKEND="Agg")
    env.pop("STRAPNAV_DEMO", None)
    env.update(extra)
    return env


def _cli(*args: str, timeout: float = 60.0, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "strapnav.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env=_env(**env))


def _one_line_error(res: subprocess.CompletedProcess, *needles: str) -> str:
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.returncode == 2, f"exit {res.returncode}: {res.stderr}"
    assert "Traceback" not in res.stderr
    assert len(lines) == 1, res.stderr
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def sim():  # noqa: ANN201
    return simulate("multirotor", seed=2, duration_s=40.0, imu_rate_hz=100.0)


@pytest.fixture(scope="module")
def sim_tlog(sim, tmp_path_factory: pytest.TempPathFactory) -> Path:  # noqa: ANN001
    p = tmp_path_factory.mktemp("robust") / "sim.tlog"
    sim.write_tlog(p)
    return p


# ------------------------------------------------------------------ DataFlash by hand
def _fmt(typ: int, length: int, name: str, fmt: str, cols: str) -> bytes:
    return (bytes([0xA3, 0x95, 0x80, typ, length]) + name.encode().ljust(4, b"\0")
            + fmt.encode().ljust(16, b"\0") + cols.encode().ljust(64, b"\0"))


def _rec(typ: int, body: bytes) -> bytes:
    return bytes([0xA3, 0x95, typ]) + body


# ------------------------------------------------------------------ case 1: corrupt logs
def test_case1_redefined_fmt_never_reads_out_of_bounds(tmp_path: Path) -> None:
    """Two logs concatenated, type 30 defined as MAG (34 bytes) and then as MAG2 (26
    bytes), the file ending on a page boundary right after a short record: the gather
    must neither crash (it read past the mapping: a segfault) nor return the second
    definition's records as MAG. Run in a subprocess so that a crash is a failure."""
    first = _fmt(30, 34, "MAG", "QhhhhhhhhhhhB", "TimeUS,MagX,MagY,MagZ,OfsX,OfsY,OfsZ,MOX,MOY,MOZ,A,B,H")
    recs1 = b"".join(_rec(30, struct.pack("<Q11hB", 1000 * k, k, -k, 2 * k, 0, 0, 0, 0, 0, 0, 0, 0, 1))
                     for k in range(1, 6))
    second = _fmt(30, 26, "MAG2", "QhhhhhhhB", "TimeUS,MagX,MagY,MagZ,OfsX,OfsY,OfsZ,A,H")
    rec2 = _rec(30, struct.pack("<Q7hB", 99, 7, 7, 7, 0, 0, 0, 0, 1))
    assert len(rec2) == 26 and len(_rec(30, struct.pack("<Q11hB", *([0] * 13)))) == 34
    data = first + recs1 + second
    n2 = 200
    pad = (-(len(data) + 26 * n2)) % 4096
    data += bytes(pad) + rec2 * n2  # ends exactly on a page boundary, after short records
    assert len(data) % 4096 == 0
    p = tmp_path / "concat.bin"
    p.write_bytes(data)
    code = ("import sys; from strapnav.io.dataflash import dataflash_messages as m\n"
            f"r = m({str(p)!r}, ['MAG'])['MAG']\n"
            "print(len(r), [int(v) for v in r['MagX']], [int(v) for v in r['MagY']])\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, env=_env())
    assert res.returncode == 0, f"exit {res.returncode}: {res.stderr[-500:]}"
    assert res.stdout.split()[0] == "5"  # only the five records of the kept (first) definition
    assert "[1, 2, 3, 4, 5] [-1, -2, -3, -4, -5]" in res.stdout


def _df_log(tmp_path: Path, sim, name: str, accel=None, gyro=None, extra: bytes = b"") -> Path:  # noqa: ANN001
    imu = sim.log.imu
    imu = ImuSamples(imu.t_us, imu.gyro if gyro is None else gyro, imu.accel if accel is None else accel)
    p = tmp_path / name
    write_dataflash(p, imu, sim.log.gps, sim.log.mag, sim.log.baro)
    if extra:
        p.write_bytes(p.read_bytes() + extra)
    return p


def test_case1_all_inf_imu_is_refused_quickly_not_a_hang(tmp_path: Path, sim) -> None:  # noqa: ANN001
    """AccZ = -inf in every IMU record hung the motion alignment (> 120 s): now the
    samples are dropped at the reader and the log is refused in one line."""
    acc = sim.log.imu.accel.copy()
    acc[:, 2] = -np.inf
    p = _df_log(tmp_path, sim, "inf.bin", accel=acc)
    t0 = time.monotonic()
    res = _cli("replay", str(p), "-o", str(tmp_path / "out.csv"), timeout=60)
    assert time.monotonic() - t0 < 30
    _one_line_error(res, "too few usable IMU samples", f"{len(acc)} non-finite or implausible")
    assert not (tmp_path / "out.csv").exists()


def test_case1_nonfinite_samples_dropped_and_counted(tmp_path: Path, sim) -> None:  # noqa: ANN001
    """37 IMU records with NaN, inf or absurd values: dropped, counted in meta and in
    ``info``, the rest read; replay runs without a single warning on stderr."""
    from strapnav.io import open_log

    gyro = sim.log.imu.gyro.copy()
    rng = np.random.default_rng(1)
    idx = rng.choice(np.arange(100, len(gyro)), 37, replace=False)
    gyro[idx[:12], 0] = np.nan
    gyro[idx[12:25], 1] = np.inf
    gyro[idx[25:], 2] = 3.0e38
    p = _df_log(tmp_path, sim, "nan.bin", gyro=gyro)
    log = open_log(p, quiet=True)
    assert len(log.imu) == len(gyro) - 37
    assert log.meta["dropped_samples"] == {"IMU": 37}
    assert np.isfinite(log.imu.gyro).all()
    info = run_cli_in_process("info", str(p))
    assert info.returncode == 0 and "dropped 37 non-finite or implausible sample(s) (IMU 37)" in info.stdout
    rep = run_cli_in_process("replay", str(p), "-o", str(tmp_path / "nan.csv"), "--rate", "5")
    assert rep.returncode == 0, rep.stderr
    assert "Warning" not in rep.stderr and "Traceback" not in rep.stderr


def test_case1_parm_format_qq_is_no_memory_error(tmp_path: Path, sim) -> None:  # noqa: ANN001
    """A PARM format rewritten to "QQ": ``bytes(huge int)`` raised MemoryError; now
    the parameters are ignored with a note and the log reads."""
    parm = _fmt(200, 3 + 16, "PARM", "QQ", "Name,Value")
    recs = b"".join(_rec(200, struct.pack("<QQ", 2**62 + k, 7)) for k in range(5))
    p = _df_log(tmp_path, sim, "parm.bin", extra=parm + recs)
    res = run_cli_in_process("info", str(p))
    assert res.returncode == 0, res.stderr
    assert "PARM: unusable FMT" in res.stdout


def test_case1_ulog_bit_flipped_parameter_type(tmp_path: Path) -> None:  # noqa: ANN001
    """A bit flip in a parameter's type name ("float" -> "fmoat") made pyulog return its
    raw bytes and ``float(b'...')`` raise ValueError; now that parameter is left out."""
    data = bytearray(shared_log("PYULOG_sample_px4_events.ulg").read_bytes())
    pos, hits = 16, 0
    while pos + 3 <= len(data) and hits < 3:  # ULog messages: uint16 size, uint8 type, payload
        size, typ = struct.unpack_from("<HB", data, pos)
        if typ == ord("P") and data[pos + 4:pos + 10] == b"float ":
            data[pos + 5] ^= 0x01  # "float NAME" -> "fmoat NAME": pyulog keeps the raw value bytes
            hits += 1
        pos += 3 + size
    assert hits == 3
    p = tmp_path / "flip.ulg"
    p.write_bytes(bytes(data))
    res = run_cli_in_process("info", str(p))
    assert res.returncode == 0, res.stderr
    assert "Traceback" not in res.stderr


# ------------------------------------------------------------------ case 2: tune --jobs 2
def test_case2_tune_parallel_unreadable_input_is_one_line(tmp_path: Path) -> None:
    p = tmp_path / "random.bin"
    p.write_bytes(np.random.default_rng(0).integers(0, 256, 20000, dtype=np.uint8).tobytes())
    res = _cli("tune", str(p), "--jobs", "2", "-o", str(tmp_path / "t.toml"), timeout=120)
    _one_line_error(res, "random.bin")
    assert "BrokenProcessPool" not in res.stderr


def test_case2_tune_worker_input_error_raised_in_task() -> None:
    """The pool's initializer keeps a worker's InputError for the first task (an
    exception in the initializer would break the pool and lose the message)."""
    from strapnav.errors import InputError
    from strapnav.tuning import fit

    fit._init_worker(["/nonexistent/x.bin"], None, None)
    try:
        with pytest.raises(InputError, match="x.bin"):
            fit._task(0, None, None, 5.0, 0.4)  # type: ignore[arg-type]
    finally:
        fit._WORKER_ERROR = None
        fit._WORKER_LOGS = []


# ------------------------------------------------------------------ case 3: numba cache
_NO_LOCATOR = ("import sys, numba.core.caching as c\n"
               "c.CacheImpl._locator_classes = {classes}\n"
               "from strapnav.cli import main\n"
               "sys.exit(main(['info', {path!r}]))\n")


@pytest.mark.parametrize("classes, needle", [
    ("[]", "compiled for this run only"),  # no cache anywhere: uncached
    ("[c.UserProvidedCacheLocator]", "caching compiled kernels in"),  # only a chosen folder works
])
def test_case3_no_writable_numba_cache_still_runs(tmp_path: Path, sim_tlog: Path, classes: str, needle: str) -> None:
    """numba with no usable cache locator (HOME and site-packages read-only, e.g. user
    ``nobody``) raised "cannot cache function ...: no locator available" at import.
    Reproduced by removing numba's locators in a subprocess."""
    code = _NO_LOCATOR.format(classes=classes, path=str(sim_tlog))
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         env=_env(TMPDIR=str(tmp_path)))
    assert res.returncode == 0, res.stderr[-800:]
    assert "Traceback" not in res.stderr
    notes = [ln for ln in res.stderr.splitlines() if "numba" in ln]
    assert len(notes) == 1 and needle in notes[0], res.stderr
    if "caching" in needle:
        assert any((tmp_path / f"strapnav-numba-{os.getuid()}").iterdir())


def test_case3_a_cold_cache_is_announced(tmp_path: Path) -> None:
    """``will_compile``: true for a cached numba function with nothing compiled in this
    process and nothing in its on-disk cache; false once its cache holds it (the same
    file imported again as another module), and false for what is not a dispatcher."""
    import importlib.util

    pytest.importorskip("numba")
    from strapnav._jit import COMPILE_NOTICE, will_compile

    src = tmp_path / "cold_mod.py"
    src.write_text("import numba\n\n@numba.njit(cache=True)\ndef twice(x):\n    return 2.0 * x\n")

    def load(name: str):  # noqa: ANN202
        spec = importlib.util.spec_from_file_location(name, src)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return mod

    a = load("cold_mod_a")
    assert will_compile(a.twice)
    assert a.twice(1.5) == 3.0  # compiles and writes the cache
    assert not will_compile(a.twice)
    b = load("cold_mod_b")  # a new dispatcher: nothing compiled, but the cache is fresh
    assert not b.twice.signatures and not will_compile(b.twice)
    assert not will_compile(len)
    assert "first run" in COMPILE_NOTICE


# ------------------------------------------------------------------ case 4/5: live link
def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("opts", [("--duration", "1"), ("--idle-exit", "1")])
def test_case4_live_with_nobody_sending(tmp_path: Path, opts: tuple[str, str]) -> None:
    """Nothing arrives: one line saying so, exit 2, no CSV; ``--idle-exit`` counts from
    the start (it waited for a first packet, i.e. for --heartbeat-timeout, 30 s). (In
    this process: the one-line errors of a ``live`` process are tests/test_live.py's.)"""
    port = _free_port()
    csv = tmp_path / "live.csv"
    t0 = time.monotonic()
    res = run_cli_in_process("live", f"udpin:127.0.0.1:{port}", "-o", str(csv), *opts, "-q")
    assert time.monotonic() - t0 < 20
    _one_line_error(res, "no MAVLink messages received on", f"127.0.0.1:{port}")
    assert not csv.exists()


def test_case5_live_udpout_speaks_first() -> None:
    """``live udpout:`` to a vehicle that listens: live sends its heartbeat first, as a
    ground station does (before, both sides waited for the other)."""
    veh = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    veh.bind(("127.0.0.1", 0))
    veh.settimeout(0.2)
    port = veh.getsockname()[1]
    live = subprocess.Popen([sys.executable, "-m", "strapnav.cli", "live", f"udpout:127.0.0.1:{port}",
                             "--duration", "20", "-q"], env=_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    mav = mav2.MAVLink(None)
    got = None
    try:
        t_end = time.monotonic() + 20
        while got is None and time.monotonic() < t_end and live.poll() is None:
            try:
                data, _ = veh.recvfrom(4096)
            except TimeoutError:
                continue
            for m in mav.parse_buffer(bytearray(data)) or []:
                if m.get_type() == "HEARTBEAT":
                    got = m
    finally:
        live.kill()
        live.communicate()
        veh.close()
    assert got is not None, "no heartbeat from live on udpout"
    assert got.type == mav2.MAV_TYPE_GCS and got.get_srcSystem() == 255


# ------------------------------------------------------------------ case 6: outputs vs inputs
def test_case6_replay_refuses_to_overwrite_its_input(tmp_path: Path, sim_tlog: Path) -> None:  # noqa: ANN001
    p = tmp_path / "x.tlog"
    p.write_bytes(sim_tlog.read_bytes())
    h = _sha(p)
    link = tmp_path / "link.csv"
    link.symlink_to(p)
    for args in (("-o", str(p)), ("-o", str(link)), ("-o", str(tmp_path / ".." / tmp_path.name / "x.tlog"))):
        res = run_cli_in_process("replay", str(p), *args)
        _one_line_error(res, "refusing to overwrite an input")
    assert _sha(p) == h


def test_case6_every_command_refuses(tmp_path: Path) -> None:  # noqa: ANN001
    prm = tmp_path / "p.toml"
    prm.write_text("[gps]\ndelay_s = 0.1\n")
    log = tmp_path / "l.bin"
    log.write_bytes(b"\xa3\x95" + bytes(100))
    h = _sha(prm)
    _one_line_error(run_cli_in_process("tune", str(log), "--params", str(prm), "-o", str(prm)), "refusing to overwrite")
    _one_line_error(run_cli_in_process("allan", str(log), "--params", str(prm), "--params-out", str(prm)),
                    "refusing to overwrite")
    _one_line_error(run_cli_in_process("live", "udpin:127.0.0.1:9", "--params", str(prm), "-o", str(prm)),
                    "refusing to overwrite")
    _one_line_error(run_cli_in_process("sim", "-o", str(tmp_path / "a.tlog"), "--truth", str(tmp_path / "a.tlog")),
                    "different files")
    assert _sha(prm) == h


# ------------------------------------------------------------------ case 7: negative values
def test_case7_negative_values_in_options() -> None:  # noqa: ANN001
    from strapnav.cli import build_parser, join_negative_values

    res = run_cli_in_process("replay", "/nonexistent/x.bin", "--origin", "-35.3624,149.1659,590")
    _one_line_error(res, "no such file")  # parsed; was "expected one argument"
    parser = build_parser()
    args = parser.parse_args(join_negative_values(parser, ["replay", "x", "--origin", "-35.3624,-149.1659,-5"]))
    assert args.origin == "-35.3624,-149.1659,-5"
    args = parser.parse_args(join_negative_values(parser, ["live", "udpin:1", "--origin", "-1,-2,-3", "--sysid", "3"]))
    assert args.origin == "-1,-2,-3" and args.sysid == 3
    args = parser.parse_args(join_negative_values(parser, ["allan", "x", "--from", "-5.5", "--to", "-1e1"]))
    assert args.t_from == -5.5 and args.t_to == -10.0


# ------------------------------------------------------------------ case 8/9: --compare
def test_case8_compare_without_onboard_estimate_writes_nothing(tmp_path: Path, sim_tlog: Path) -> None:  # noqa: ANN001
    out = tmp_path / "c.csv"
    res = run_cli_in_process("replay", str(sim_tlog), "-o", str(out), "--compare")
    _one_line_error(res, "--compare", "no onboard estimate", "nothing written")
    assert not out.exists() and not list(tmp_path.glob("c_compare*"))


def _sol_and_log(sim, seconds: float, violent_at: float | None):  # noqa: ANN001, ANN202
    """A replayed simulated flight whose log carries the truth as its "onboard"
    estimate, 20 m off after ``violent_at`` (and a violent IMU sample there)."""
    from dataclasses import replace

    from strapnav.pipeline import replay
    from strapnav.sensors import ReferenceSolution

    log = sim.log
    t_end = log.imu.t_us[0] + int(seconds * 1e6)
    log = replace(log, imu=log.imu.between(0, t_end), gps=log.gps.between(0, t_end),
                  mag=log.mag.between(0, t_end), baro=log.baro.between(0, t_end))
    sol = replay(log, rate_hz=10.0)
    tr = sim.truth
    k = slice(None, None, 10)
    llh = tr.llh[k].copy()
    t = tr.t_us[k]
    if violent_at is not None:
        llh[t * 1e-6 >= violent_at, 0] += 20.0 / 6.37e6  # 20 m north: the "crash"
        gyro = log.imu.gyro.copy()
        gyro[np.argmax(log.imu.t_us * 1e-6 >= violent_at), 0] = 25.0
        log = replace(log, imu=replace(log.imu, gyro=gyro))
    ref = ReferenceSolution(t, llh[:, 0], llh[:, 1], llh[:, 2], tr.vel_ned[k], tr.euler[k], source="truth")
    return sol, replace(log, reference={"XKF1": ref}, meta=dict(log.meta, path="sim.tlog"))


def test_case9_compare_uses_the_tables_window_and_legend_matches(tmp_path: Path, sim, monkeypatch, capsys) -> None:  # noqa: ANN001
    from strapnav import compare as cmpmod
    from strapnav import plot as plotmod

    labels: list[str] = []
    real = plotmod.plot_compare

    def spy(*a, **kw):  # noqa: ANN002, ANN003, ANN202
        labels.extend(real(*a, **kw))
        return labels

    monkeypatch.setattr(plotmod, "plot_compare", spy)
    sol, log = _sol_and_log(sim, 40.0, violent_at=32.0)
    capsys.readouterr()
    cmpmod.run_compare(sol, log, tmp_path / "x.csv", skip_s=10.0)
    err = capsys.readouterr().err
    # the window ends 1 s before the violent event; the 20 m "crash" error is left out
    m = re.search(r"t = ([\d.]+) \.\. ([\d.]+) s", err)
    assert m and abs(float(m.group(2)) - 31.0) < 0.05, err
    assert "violent event from t = 32.00 s" in err
    horiz = float(re.search(r"horiz_m\s+([\d.]+)", err).group(1))
    assert horiz < 3.0, err  # strapnav vs truth, not vs the 20 m jump
    # the plot legend gives the printed RMS
    leg = [lb for lb in labels if lb.startswith("horiz_m")]
    assert leg and f"rms {horiz:.3f}" in leg[0], (leg, horiz)
    stats = (tmp_path / "x_compare_stats.csv").read_text().splitlines()
    row = next(r for r in stats if r.startswith("horiz_m,"))
    cols = row.split(",")
    assert abs(float(cols[1]) - horiz) < 1e-3 and cols[7] == f"{float(m.group(2)):.3f}"
    assert cols[8] == ""  # no sigma for a horizontal distance; the axes have theirs
    north = next(r for r in stats if r.startswith("north_m,")).split(",")
    assert 0.0 <= float(north[8]) <= 1.0


def test_case9_short_log_window_is_explained(sim, tmp_path: Path, capsys) -> None:  # noqa: ANN001
    """A 32 s solution with the 30 s skip covered 2 s without saying why: the skip is
    shortened (as in docs/compare.md) and the reason printed."""
    from strapnav.compare import run_compare

    sol, log = _sol_and_log(sim, 32.0, violent_at=None)
    capsys.readouterr()
    run_compare(sol, log, tmp_path / "s.csv")
    err = capsys.readouterr().err
    assert "the solution spans only" in err and "skip is shortened" in err
    m = re.search(r"t = ([\d.]+) \.\. ([\d.]+) s", err)
    assert float(m.group(2)) - float(m.group(1)) > 15.0


# ------------------------------------------------------------------ case 11: junk before a tlog
def test_case11_tlog_with_leading_junk(tmp_path: Path, sim_tlog: Path) -> None:  # noqa: ANN001
    from strapnav.io import detect_format
    from strapnav.io.tlog import read_tlog

    data = sim_tlog.read_bytes()
    ts = struct.unpack(">Q", data[:8])[0]
    junk = b"".join(struct.pack(">Q", ts - 1000 * (40 - k)) + b"SITL console: waiting for connection %d\n" % k
                    for k in range(40))
    p = tmp_path / "junk.tlog"
    p.write_bytes(junk + data)
    assert detect_format(p) == "tlog"
    clean, dirty = read_tlog(sim_tlog), read_tlog(p)
    assert len(dirty.imu) == len(clean.imu) and len(dirty.gps) == len(clean.gps)
    np.testing.assert_array_equal(dirty.imu.t_us, clean.imu.t_us)
    w = [x for x in dirty.warnings if "skipped" in x]
    assert len(w) == 1 and f"skipped {len(junk)} bytes" in w[0] and "before the first MAVLink record" in w[0]
    assert run_cli_in_process("info", str(p)).returncode == 0


# ------------------------------------------------------------------ case 12: legacy .px4log
def test_case12_px4log_reads_imu_baro_gps_with_start_time() -> None:  # noqa: ANN001
    """Facts from the shared logs' MANIFEST: IMU/IMU1 with mag at ~81 Hz, 5 Hz GPS
    (Fix 3), 70.5 s by TIME.StartTime, start near 40.466, -86.970; ATT/GPOS/LPOS."""
    from strapnav.io import open_log

    path = shared_log("PX4T_01_07_59.px4log")
    log = open_log(path, quiet=True)
    assert log.meta["format"] == "px4log"
    assert abs(log.imu.duration_s - 70.5) < 0.3 and abs(log.imu.rate_hz - 81) < 2
    assert [s.instance for s in log.imus] == [0, 1] and len(log.mags) == 2
    assert abs(log.gps.rate_hz - 5.0) < 0.1 and (log.gps.fix_type == 3).all()
    lat, lon = np.degrees(log.gps.lat[0]), np.degrees(log.gps.lon[0])
    assert abs(lat - 40.466) < 0.001 and abs(lon + 86.970) < 0.001
    g = np.linalg.norm(log.imu.accel[:50], axis=1).mean()
    assert abs(g - 9.8) < 0.3  # m/s^2 at rest at the start
    mag = np.linalg.norm(log.mag.field_b, axis=1).mean()
    assert 0.3 < mag < 0.7  # gauss: the earth's field in Indiana (~0.53 G)
    assert 90_000 < np.median(log.baro.pressure_pa) < 102_000
    assert {"ATT", "GPOS", "LPOS"} <= set(log.reference)


def test_case12_px4log_compare_with_onboard(tmp_path: Path) -> None:  # noqa: ANN001
    path = shared_log("PX4T_01_07_59.px4log")
    res = run_cli_in_process("replay", str(path), "-o", str(tmp_path / "p.csv"), "--compare", "--rate", "10")
    assert res.returncode == 0, res.stderr
    assert "position: GPOS" in res.stderr and "attitude: ATT" in res.stderr
    rms = {m.group(1): float(m.group(2)) for m in re.finditer(r"^\s+(\w+_\w+)\s+([\d.]+)", res.stderr, re.M)}
    assert rms["horiz_m"] < 3.0 and rms["roll_deg"] < 3.0 and rms["pitch_deg"] < 3.0, rms


# ------------------------------------------------------------------ case 13: package data
def test_case13_package_data_lookup_and_wheel_manifest() -> None:  # noqa: ANN001
    from strapnav.resources import data_path, demo_log_path, preset_names, preset_path

    assert demo_log_path().is_file() and demo_log_path().name == "demo.tlog"
    assert "strapnav" in demo_log_path().parts  # inside the package, not the repo root
    assert preset_names() == ["fixedwing", "multirotor", "recommended_gps", "telemetry_lowrate"]
    assert preset_path("multirotor") == data_path("params", "multirotor.toml")
    assert preset_path("../x") is None and preset_path("nope") is None
    # every shipped file is matched by the package-data globs of pyproject.toml
    globs = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["strapnav"]
    pkg = SRC / "strapnav"
    shipped = {str(p.relative_to(pkg)) for g in globs for p in pkg.glob(g)}
    assert {"data/demo.tlog", "data/params/multirotor.toml", "data/params/fixedwing.toml",
            "data/params/telemetry_lowrate.toml"} <= shipped
    # --params takes a preset's name (what a non-editable install can reach)
    res = run_cli_in_process("replay", "/nonexistent.tlog", "--params", "fixedwing")
    _one_line_error(res, "no such file")


def test_case1_fuzz_found_pyulog_resync_loop_is_bounded(tmp_path: Path) -> None:
    """Found by scripts/fuzz_logs.py (campaign seed 10, variant 4199): one corrupted
    ULog message size sends pyulog's resync back and forth over the same bytes forever;
    now the parse is stopped and the file refused in one line."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("fuzz_logs", ROOT / "scripts" / "fuzz_logs.py")
    fz = importlib.util.module_from_spec(spec)
    sys.modules["fuzz_logs"] = fz
    spec.loader.exec_module(fz)  # type: ignore[union-attr]
    base = fz._slice_ulog(shared_log("PXRS_esc_status_log.ulg").read_bytes(), 400_000)
    data, kinds = fz.make_variant(base, "ulg", np.random.default_rng(2373954648145606639), None)
    assert kinds == ["ulog_size"]
    p = tmp_path / "loop.ulg"
    p.write_bytes(data)
    t0 = time.monotonic()
    _one_line_error(_cli("info", str(p), timeout=60), "unreadable ULog")
    assert time.monotonic() - t0 < 30
