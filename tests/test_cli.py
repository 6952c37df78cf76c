"""The command-line contract of SPEC §3, exercised through real subprocesses.

Every run goes through ``python -m strapnav.cli`` (the same ``main`` as the installed
``strapnav`` entry point, which one test also calls). References are independent of
the code under test: the SPEC column list, the demo log's own IMU time stamps and GPS
fixes read back through :func:`strapnav.io.open_log`, and ``pymap3d`` for the
geodetic -> NED conversion.
"""

from __future__ import annotations

import csv
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, run_cli_in_process, shared_log

DEMO = ROOT / "data" / "demo.tlog"

#: SPEC §3, copied from the SPEC text (not from strapnav.output)
SPEC_COLUMNS = (
    "time_s,lat_deg,lon_deg,alt_m,north_m,east_m,down_m,vn_mps,ve_mps,vd_mps,roll_deg,pitch_deg,yaw_deg,"
    "north_sd_m,east_sd_m,down_sd_m,vn_sd_mps,ve_sd_mps,vd_sd_mps,roll_sd_deg,pitch_sd_deg,yaw_sd_deg"
).split(",")

COMMANDS = ("replay", "info", "report", "export", "batch", "holdout", "sim", "live", "stream", "tune", "allan")

pytestmark = pytest.mark.skipif(not DEMO.is_file(), reason="data/demo.tlog missing (scripts/make_demo.py)")


def run_cli(*args: str, cwd: Path | None = None, timeout: float = 120.0) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    env.pop("STRAPNAV_DEMO", None)
    return subprocess.run([sys.executable, "-m", "strapnav.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)


def assert_one_line_error(res: subprocess.CompletedProcess, *needles: str) -> None:
    """Exit code 2, exactly one non-empty line on stderr, no traceback."""
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.returncode == 2, f"exit {res.returncode}, stderr:\n{res.stderr}"
    assert "Traceback" not in res.stderr
    assert len(lines) == 1, f"expected one line on stderr, got:\n{res.stderr}"
    for n in needles:
        assert n in lines[0], f"{n!r} not in {lines[0]!r}"


def read_csv(path: Path) -> tuple[list[str], dict[str, np.ndarray]]:
    with path.open(newline="") as fh:
        rows = list(csv.reader(fh))
    header = rows[0]
    data = np.array([[v if v != "" else "nan" for v in r] for r in rows[1:]], dtype=float)
    return header, {name: data[:, i] for i, name in enumerate(header)}


# -- the demo run (no LOG) ---------------------------------------------------------------


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, subprocess.CompletedProcess]:
    cwd = tmp_path_factory.mktemp("demo_cwd")
    res = run_cli("replay", cwd=cwd)
    return cwd, res


@pytest.fixture(scope="module")
def demo_log():  # noqa: ANN201 - SensorLog
    from strapnav.io import open_log

    return open_log(DEMO, quiet=True)


def test_replay_without_log_runs_demo_and_says_where(demo_run) -> None:  # noqa: ANN001
    cwd, res = demo_run
    assert res.returncode == 0, res.stderr
    assert "Traceback" not in res.stderr
    out = cwd / "strapnav_out" / "demo.csv"
    assert out.is_file()
    assert str(Path("strapnav_out") / "demo.csv") in res.stdout


def test_csv_header_spec_columns_first_in_order(demo_run) -> None:  # noqa: ANN001
    cwd, _ = demo_run
    header, _ = read_csv(cwd / "strapnav_out" / "demo.csv")
    assert header[: len(SPEC_COLUMNS)] == SPEC_COLUMNS
    assert len(set(header)) == len(header)


def test_csv_units_and_boot_clock(demo_run, demo_log) -> None:  # noqa: ANN001
    cwd, _ = demo_run
    _, c = read_csv(cwd / "strapnav_out" / "demo.csv")
    n = c["time_s"].size
    assert n > 100
    for name in SPEC_COLUMNS:
        assert np.isfinite(c[name]).all(), name
    # degrees at the edge, within the SPEC bounds
    assert (np.abs(c["roll_deg"]) <= 180).all()
    assert (np.abs(c["pitch_deg"]) <= 90).all()
    assert (np.abs(c["yaw_deg"]) <= 180).all()
    assert (np.abs(c["lat_deg"]) <= 90).all() and (np.abs(c["lon_deg"]) <= 180).all()
    # the demo flight is a multirotor: tilt stays far from +-90 deg, so radians would show
    # as values < 1.6 and degrees fill a wider range of yaw
    assert np.ptp(c["yaw_deg"]) > 10.0
    for name in SPEC_COLUMNS:
        if "_sd_" in name:
            assert (c[name] > 0).all(), name
    # time_s on the boot clock: every row is one of the log's IMU epochs
    imu_s = demo_log.imu.t_us * 1e-6
    j = np.clip(np.searchsorted(imu_s, c["time_s"]), 1, imu_s.size - 1)
    nearest = np.minimum(np.abs(imu_s[j] - c["time_s"]), np.abs(imu_s[j - 1] - c["time_s"]))
    assert nearest.max() < 2e-6
    assert np.all(np.diff(c["time_s"]) > 0)
    # default rate 50 Hz
    rate = (n - 1) / (c["time_s"][-1] - c["time_s"][0])
    assert rate == pytest.approx(50.0, rel=0.05)


def test_csv_position_consistent_with_gps_and_pymap3d(demo_run, demo_log) -> None:  # noqa: ANN001
    """north/east/down are the takeoff-origin NED of lat/lon/alt (origin = first 3D fix),
    checked against pymap3d; lat/lon/alt track the demo's GPS fixes."""
    pymap3d = pytest.importorskip("pymap3d")
    cwd, _ = demo_run
    _, c = read_csv(cwd / "strapnav_out" / "demo.csv")
    g = demo_log.gps
    good = g.good()
    lat0, lon0, h0 = np.degrees(g.lat[good][0]), np.degrees(g.lon[good][0]), g.alt_m[good][0]
    n, e, d = pymap3d.geodetic2ned(c["lat_deg"], c["lon_deg"], c["alt_m"], lat0, lon0, h0)
    assert np.max(np.abs(n - c["north_m"])) < 0.01
    assert np.max(np.abs(e - c["east_m"])) < 0.01
    assert np.max(np.abs(d - c["down_m"])) < 0.01
    # the solution follows the GPS track (metres, not degrees or radians)
    gt = g.t_us[good] * 1e-6
    lat_i = np.interp(c["time_s"], gt, np.degrees(g.lat[good]))
    lon_i = np.interp(c["time_s"], gt, np.degrees(g.lon[good]))
    gn, ge, _ = pymap3d.geodetic2ned(lat_i, lon_i, c["alt_m"], lat0, lon0, h0)
    horiz = np.hypot(gn - c["north_m"], ge - c["east_m"])
    assert np.sqrt(np.mean(horiz**2)) < 3.0
    assert np.ptp(c["east_m"]) > 50.0  # the demo flies > 100 m


def test_output_plot_and_rate(tmp_path: Path, demo_log, monkeypatch: pytest.MonkeyPatch) -> None:  # noqa: ANN001
    out = tmp_path / "sub" / "out.csv"
    png = tmp_path / "p.png"
    monkeypatch.chdir(tmp_path)
    res = run_cli_in_process("replay", str(DEMO), "-o", str(out), "--plot", str(png), "--rate", "10", "-q",
                             "--no-mag-cal")  # the soft-iron fit has its own tests (test_magcal.py)
    assert res.returncode == 0, res.stderr
    assert res.stderr.strip() == ""  # --quiet
    assert out.is_file() and str(out) in res.stdout
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert png.stat().st_size > 10_000
    assert not (tmp_path / "strapnav_out").exists()
    _, c = read_csv(out)
    t = c["time_s"]
    rate = (t.size - 1) / (t[-1] - t[0])
    assert rate == pytest.approx(10.0, rel=0.05)
    # rows cover the demo from alignment to the last IMU sample
    assert t[-1] == pytest.approx(demo_log.imu.t_us[-1] * 1e-6, abs=0.2)


def test_info_demo() -> None:
    res = run_cli_in_process("info", str(DEMO))
    assert res.returncode == 0, res.stderr
    assert "tlog" in res.stdout
    assert "IMU" in res.stdout and "GPS" in res.stdout
    # the simulator's tlog records no autopilot GPS delay
    assert "GPS delay: not in the log (replay uses gps.delay_s, 0)" in res.stdout


@pytest.mark.parametrize(("name", "says"), [
    ("ALD_log_0036_mechanical_failure.bin", "220 ms, the autopilot's (EK2_GPS_DELAY; replay uses it)"),
    ("PFC_test_log_centre_position.BIN",
     "120 ms, the autopilot's (GPS_DELAY_MS = 0: the u-blox driver's lag (HW 00080000); replay uses it)")])
def test_info_says_the_autopilot_gps_delay(name: str, says: str) -> None:
    """info says which GPS delay replay takes and how to fit it: ALD_0036's EKF2 parameter
    (its own fit says 54 ms, docs/compare.md), PFC's u-blox M8 driver lag, which
    ArduPilot applies when GPS_DELAY_MS is 0 (the log's text messages name the hardware)."""
    res = run_cli_in_process("info", str(shared_log(name)))
    assert res.returncode == 0, res.stderr
    assert f"GPS delay: {says}; replay --gps-delay auto fits it" in res.stdout


# -- bad input: exit 2, one line, no traceback ---------------------------------------------


def test_missing_file(tmp_path: Path) -> None:
    missing = tmp_path / "nope.bin"
    assert_one_line_error(run_cli("replay", str(missing)), "nope.bin")  # a real process
    assert_one_line_error(run_cli_in_process("info", str(missing)), "nope.bin")


def test_empty_file(tmp_path: Path) -> None:
    p = tmp_path / "empty.bin"
    p.write_bytes(b"")
    assert_one_line_error(run_cli_in_process("replay", str(p)), "empty.bin")
    assert_one_line_error(run_cli_in_process("info", str(p)), "empty.bin")


@pytest.mark.parametrize("suffix", [".bin", ".tlog", ".ulg", ".dat"])
def test_random_bytes(tmp_path: Path, suffix: str) -> None:
    p = tmp_path / f"random{suffix}"
    p.write_bytes(np.random.default_rng(7).integers(0, 256, 50_000, dtype=np.uint8).tobytes())
    assert_one_line_error(run_cli_in_process("replay", str(p)), p.name)
    assert_one_line_error(run_cli_in_process("info", str(p)), p.name)


@pytest.mark.parametrize("name", ["DKLA_log171.bin", "ALD_log_0036_mechanical_failure.bin"])
def test_truncated_dataflash(tmp_path: Path, name: str) -> None:
    """The first 5000 bytes of a real log: FMT records and no usable IMU/GPS."""
    src = shared_log(name)
    p = tmp_path / f"head_{name}"
    p.write_bytes(src.read_bytes()[:5000])
    assert_one_line_error(run_cli("replay", str(p)), p.name)  # a real process
    assert_one_line_error(run_cli_in_process("info", str(p)), p.name)


@pytest.mark.parametrize("name", ["PXRS_esc_status_log.ulg"])
def test_truncated_ulog(tmp_path: Path, name: str) -> None:
    src = shared_log(name)
    p = tmp_path / f"head_{name}"
    p.write_bytes(src.read_bytes()[:5000])
    assert_one_line_error(run_cli_in_process("replay", str(p)), p.name)


@pytest.mark.parametrize(
    "text, needle",
    [
        ("bogus_key = 1\n", "bogus_key"),  # unknown top-level key
        ("[gps]\nbogus = 2\n", "bogus"),  # unknown key in a section
        ('[gps]\ndelay_s = "abc"\n', "delay_s"),  # wrong type
        ("[gps]\ndelay_s = -5.0\n", "delay_s"),  # out of range
        ("[imu]\naccel_noise = nan\n", "accel_noise"),  # not finite
        ("[gps\nx = 1\n", "TOML"),  # invalid TOML
    ],
)
def test_bad_params_file(tmp_path: Path, text: str, needle: str) -> None:
    p = tmp_path / "p.toml"
    p.write_text(text)
    assert_one_line_error(run_cli_in_process("replay", "--params", str(p)), "p.toml", needle)


def test_bad_params_file_process(tmp_path: Path) -> None:
    p = tmp_path / "p.toml"
    p.write_text("[gps\nx = 1\n")
    assert_one_line_error(run_cli("replay", "--params", str(p)), "p.toml")


def test_params_file_missing(tmp_path: Path) -> None:
    assert_one_line_error(run_cli_in_process("replay", "--params", str(tmp_path / "none.toml")), "none.toml")


@pytest.mark.parametrize("rate", ["-1", "0", "abc"])
def test_bad_rate(rate: str) -> None:
    assert_one_line_error(run_cli_in_process("replay", "--rate", rate), "--rate")


def test_bad_plot_suffix(tmp_path: Path) -> None:
    assert_one_line_error(run_cli_in_process("replay", "--plot", str(tmp_path / "x.jpg")), "x.jpg")


def test_unwritable_output_proc(tmp_path: Path) -> None:
    assert_one_line_error(run_cli_in_process("replay", "-o", "/proc/xyz.csv"), "/proc/xyz.csv")


def test_unwritable_plot(tmp_path: Path) -> None:
    res = run_cli_in_process("replay", "-q", "-o", str(tmp_path / "x.csv"), "--plot", "/proc/xyz.png")
    # refused before the log is read: nothing is computed that the failed plot would lose
    assert_one_line_error(res, "/proc/xyz.png")
    assert "cannot write in /proc" in res.stderr
    assert not (tmp_path / "x.csv").exists()


@pytest.mark.parametrize("where", ["file", "proc"])
def test_unwritable_output_directory(tmp_path: Path, where: str) -> None:
    """-o under a path whose parent directory cannot be created."""
    if where == "file":
        (tmp_path / "afile").write_text("x")
        out = str(tmp_path / "afile" / "x.csv")  # parent is a regular file
    else:
        out = "/proc/strapnav_no_such_dir/x.csv"  # cannot mkdir in /proc
    res = run_cli_in_process("replay", "-o", out)
    assert_one_line_error(res, "x.csv")
    assert "solution:" not in res.stderr  # refused before the work (no summary)


@pytest.mark.parametrize("argv", [
    ("report", "DEMO", "-o", "/proc/strapnav.html"),
    ("export", "DEMO", "--kml", "/proc/strapnav.kml"),
    ("tune", "DEMO", "-o", "/proc/strapnav.toml"),
    ("sim", "-o", "/proc/strapnav.tlog"),
    ("allan", "DEMO", "--plot", "/proc/strapnav.png"),
], ids=lambda a: a[0])
def test_every_command_refuses_an_unwritable_output_before_the_work(argv: tuple[str, ...]) -> None:
    """A file that cannot be created in an existing folder (/proc) is refused up front, in
    one line, not after minutes of tuning or filtering whose result would then be lost."""
    res = run_cli_in_process(*(str(DEMO) if a == "DEMO" else a for a in argv))
    assert_one_line_error(res, "cannot write in /proc")


def test_an_existing_output_is_checked_itself_not_its_folder(tmp_path: Path,
                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    """The up-front check probes the folder only for a file still to be created: an
    existing output (a file to replace, ``/dev/null``, ``/dev/stdout``) is opened in place,
    so a folder where this user cannot create files (``/dev``) must not refuse it. The
    folder probe is made to fail here as it would for a non-root user."""
    import strapnav.paths as paths
    from strapnav.errors import InputError

    def no_new_files(*args: object, **kwargs: object) -> None:
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(paths.tempfile, "TemporaryFile", no_new_files)
    existing = tmp_path / "old.csv"
    existing.write_text("x")
    paths.check_writable([("-o", existing), ("-o", "/dev/null")])  # no error
    with pytest.raises(InputError, match="cannot write in"):
        paths.check_writable([("-o", tmp_path / "new.csv")])
    monkeypatch.undo()
    res = run_cli_in_process("sim", "-o", "/dev/null", "--truth", str(tmp_path / "t.csv"), "--duration", "5")
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "t.csv").stat().st_size > 100


# -- help and usage ------------------------------------------------------------------------


def test_help_exits_0() -> None:
    res = run_cli("--help")
    assert res.returncode == 0
    for name in ("replay", "info"):
        assert name in res.stdout


@pytest.mark.parametrize("cmd", COMMANDS)
def test_subcommand_help_exits_0(cmd: str) -> None:
    from strapnav.cli import build_parser

    registered = build_parser()._subparsers._group_actions[0].choices  # type: ignore[union-attr]
    if cmd not in registered:
        pytest.skip(f"sub-command {cmd} not built yet")
    res = run_cli_in_process(cmd, "--help") if cmd != "replay" else run_cli(cmd, "--help")
    assert res.returncode == 0, res.stderr
    assert "usage:" in res.stdout and cmd in res.stdout


def test_no_command_exits_2() -> None:
    res = run_cli()
    assert res.returncode == 2
    assert "Traceback" not in res.stderr


def test_unknown_command_exits_2() -> None:
    assert_one_line_error(run_cli_in_process("frobnicate"), "frobnicate")


def test_the_parser_imports_no_filter() -> None:
    """Every command's options are built for any command line (``strapnav stream``,
    ``--help``), so building them must not import the filter, numba or the plotting and
    table libraries: an interpreter start of ``strapnav stream`` cost 0.9 s instead of
    0.3 s when one command's module imported the pipeline at parser time."""
    code = ("import sys; from strapnav.cli import build_parser; build_parser(); "
            "print(' '.join(m for m in ('numba', 'scipy', 'filterpy', 'pymavlink', 'matplotlib', 'pandas', "
            "'strapnav.pipeline', 'strapnav.ekf') if m in sys.modules))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "", f"imported while building the parser: {res.stdout}"


def test_installed_entry_point() -> None:
    exe = shutil.which("strapnav")
    if exe is None:
        pytest.skip("strapnav entry point not on PATH")
    res = subprocess.run([exe, "--help"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0
    assert "replay" in res.stdout


@pytest.mark.parametrize("command", ["replay", "info", "report", "export", "holdout", "tune", "allan"])
def test_every_log_command_names_every_format_it_reads(command: str) -> None:
    """The LOG help of each command that reads a log names the four formats
    ``strapnav.io.open_log`` recognises (the legacy .px4log was missing from some), and a
    file of none of them is refused naming them too (below)."""
    res = run_cli_in_process(command, "--help")
    assert res.returncode == 0
    text = " ".join(res.stdout.split())  # argparse wraps the help
    for ext in (".bin", ".tlog", ".ulg", ".px4log"):
        assert ext in text, f"{command} --help does not name {ext}"


def test_an_unknown_format_is_refused_naming_the_four(tmp_path: Path) -> None:
    p = tmp_path / "flight.dat"
    p.write_bytes(b"\x00" * 4096)
    res = run_cli_in_process("info", str(p))
    assert_one_line_error(res, p.name)
    for ext in (".bin", ".tlog", ".ulg", ".px4log"):
        assert ext in res.stderr
