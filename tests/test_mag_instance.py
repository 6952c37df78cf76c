"""``--mag N``: the magnetometer instance the filter fuses (as ``--imu N`` / ``--gps N``).

A vehicle with an internal and an external compass logs both; which one the filter
fuses changes its heading (DKLA's second compass: yaw against EKF1 2.26 -> 2.52 deg).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from conftest import run_cli_in_process, shared_log
from strapnav.io import open_log
from strapnav.params import FilterParams
from strapnav.pipeline import replay


def test_the_chosen_compass_is_the_one_the_filter_fuses() -> None:
    path = shared_log("DKLA_log171.bin")
    default = open_log(path, quiet=True)
    chosen = open_log(path, quiet=True, mag=1)
    assert [m.instance for m in default.mags] == [0, 1, 2]
    assert default.mag.instance == 0 and chosen.mag.instance == 1
    assert "MAG2" in chosen.mag.source  # DataFlash's second compass
    np.testing.assert_array_equal(chosen.mag.field_b, default.mags[1].field_b)
    # everything else is the same log
    np.testing.assert_array_equal(chosen.imu.accel, default.imu.accel)
    np.testing.assert_array_equal(chosen.gps.lat, default.gps.lat)
    p = FilterParams()
    sol = replay(chosen, p, rate_hz=5.0)
    same = replay(replace(default, mag=default.mags[1]), p, rate_hz=5.0)
    np.testing.assert_array_equal(sol.x, same.x)
    other = replay(default, p, rate_hz=5.0)
    assert sol.x.shape == other.x.shape
    dyaw = np.degrees(np.angle(np.exp(1j * (sol.yaw - other.yaw))))
    assert np.mean(np.abs(dyaw)) > 0.2  # the compass matters: it is not ignored


def test_each_boot_segment_takes_the_chosen_compass() -> None:
    path = shared_log("PHX_2018-09-17_16-44-06.tlog")  # an autopilot reboot: two segments
    log = open_log(path, quiet=True, mag=1)
    assert len(log.boot_segments) == 2 and log.mag.instance == 1
    for seg in log.boot_segments:
        assert [m.instance for m in seg.mags] == [0, 1, 2]  # RAW_IMU, SCALED_IMU2, SCALED_IMU3
        assert seg.mag.instance == 1, seg.mag.source


@pytest.mark.parametrize("command", ["replay", "tune"])
def test_an_absent_compass_is_one_line_and_nothing_is_written(command: str, tmp_path) -> None:  # noqa: ANN001
    path = shared_log("ALD_log_0036_mechanical_failure.bin")
    out = tmp_path / ("out.csv" if command == "replay" else "out.toml")
    extra = ("-j", "1") if command == "tune" else ()
    r = run_cli_in_process(command, str(path), "--mag", "3", "-o", str(out), *extra)
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert lines[-1].endswith("no MAG instance 3 (have 0, 1)"), r.stderr
    assert "Traceback" not in r.stderr
    assert not out.exists()


def test_replay_says_which_compass(tmp_path) -> None:  # noqa: ANN001
    path = shared_log("ALD_log_0036_mechanical_failure.bin")
    r = run_cli_in_process("replay", str(path), "--mag", "1", "--rate", "1", "-o", str(tmp_path / "a.csv"),
                           "--no-mag-cal")
    assert r.returncode == 0, r.stderr
    assert "magnetometer 1: DataFlash MAG2" in r.stderr


def test_tune_and_the_api_read_the_chosen_compass() -> None:
    from strapnav import api
    from strapnav.tuning.fit import Evaluator

    path = shared_log("DKLA_log171.bin")
    with Evaluator([path], mag=2) as ev:
        assert [lg.mag.instance for lg in ev._logs] == [2]
    sol = api.replay(path, mag=2, rate_hz=5.0)
    assert sol.meta["log"].mag.instance == 2


def test_live_takes_the_chosen_compass_as_replay_does() -> None:
    """``live --mag N``: the real SITL tlog's records through the live fusion (in record
    order) give replay's rows with the same compass, and those differ from the
    default's."""
    from strapnav.io.tlog import iter_tlog
    from strapnav.pipeline.live import LiveFusion

    path = shared_log("UAVLV_vtol.tlog")  # RAW_IMU and SCALED_IMU2 carry a compass each
    rows = []
    f = LiveFusion(on_final=rows.append, mag_instance=1)
    for ts, m in iter_tlog(path.read_bytes()):
        f.add(m, ts)
    f.finish()
    got = np.array([r.x for r in rows])
    sol = replay(open_log(path, quiet=True, mag=1))
    assert got.shape == sol.x.shape
    np.testing.assert_allclose(got, sol.x, rtol=0, atol=1e-9)
    default = replay(open_log(path, quiet=True))  # (live equals replay by default: test_live.py)
    assert default.x.shape != got.shape or not np.allclose(default.x, got)


# ----------------------------------------------- the compass the autopilot fused (DataFlash)
def _dkla_with(tmp_path, **values: float):  # noqa: ANN001, ANN202
    """A copy of DKLA with some PARM values patched (the input is never written)."""
    import struct

    data = bytearray(shared_log("DKLA_log171.bin").read_bytes())
    for name, v in values.items():
        i = data.find(name.encode() + b"\x00")  # PARM: Name char[16], then Value float
        assert i > 0 and data[i - 1] == 0x81, name
        data[i + 16:i + 20] = struct.pack("<f", v)
    path = tmp_path / "dkla_patched.bin"
    path.write_bytes(bytes(data))
    return path


def test_compass_primary_picks_the_compass_the_autopilot_fused(tmp_path) -> None:  # noqa: ANN001
    path = _dkla_with(tmp_path, COMPASS_PRIMARY=1.0)
    log = open_log(path, quiet=True)
    assert log.mag.instance == 1 and "MAG2" in log.mag.source
    assert log.meta["autopilot_compass"] == {"instance": 1, "why": "COMPASS_PRIMARY = 1"}
    assert open_log(path, quiet=True, mag=0).mag.instance == 0  # --mag overrides it
    r = run_cli_in_process("info", str(path))
    assert "MAG 1 is the compass the autopilot fused (COMPASS_PRIMARY = 1)" in r.stdout, r.stdout
    assert "*MAG 1" in r.stdout and " MAG 0" in r.stdout
    # a primary that is not used for yaw: the first compass that is
    unused = _dkla_with(tmp_path, COMPASS_PRIMARY=1.0, COMPASS_USE2=0.0)
    log = open_log(unused, quiet=True)
    assert log.mag.instance == 0 and "autopilot_compass" not in log.meta


def test_autopilot_compass_rules() -> None:
    from strapnav.io.ardupilot import autopilot_compass

    assert autopilot_compass({}, [0, 1, 2]) is None  # no COMPASS_PRIMARY: the first
    assert autopilot_compass({"COMPASS_PRIMARY": 0.0}, [0, 1]) is None
    assert autopilot_compass({"COMPASS_PRIMARY": 2.0}, [0, 1, 2]) == (2, "COMPASS_PRIMARY = 2")
    got = autopilot_compass({"COMPASS_PRIMARY": 0.0, "COMPASS_USE": 0.0}, [0, 1])
    assert got is not None and got[0] == 1 and "COMPASS_USE = 0" in got[1]
    assert autopilot_compass({"COMPASS_PRIMARY": 1.0}, [0]) is None  # only compass 0 logged
    assert autopilot_compass({"COMPASS_PRIMARY": 0.0, "COMPASS_USE": 0.0, "COMPASS_USE2": 0.0}, [0, 1]) is None


def test_live_says_when_the_chosen_compass_never_came() -> None:
    from strapnav.io.tlog import iter_tlog
    from strapnav.pipeline.live import LiveFusion

    path = shared_log("UAVLV_vtol.tlog")
    f = LiveFusion(mag_instance=5)
    for k, (ts, m) in enumerate(iter_tlog(path.read_bytes())):
        f.add(m, ts)
        if k > 3000:
            break
    f.finish()
    text = "\n".join(f.summary_lines(1.0))
    assert "no MAG instance 5 on the link (have 0, 1)" in text, text
    # and no other compass fused in its place (the default fuses mag3d from the start)
    assert not any(name.startswith("mag") for name in f.stats.innov), f.stats.innov


def test_info_gives_each_compass_strength_against_the_wmm() -> None:
    """DKLA's third compass (no calibrated offsets) reads 1.3x the WMM's field: what a
    user looks at before choosing --mag. Checked against pygeomag directly."""
    import re

    from pygeomag import GeoMag

    from strapnav.geomag import log_year

    path = shared_log("DKLA_log171.bin")
    log = open_log(path, quiet=True)
    g = log.gps.select(log.gps.good())
    year = log_year(log)
    wmm = GeoMag(coefficients_file="wmm/WMM_2015.COF").calculate(
        glat=float(np.degrees(g.lat[0])), glon=float(np.degrees(g.lon[0])), alt=float(g.alt_m[0]) / 1000.0,
        time=year, allow_date_outside_lifespan=True).f * 1e-5
    assert 2015.0 <= year < 2020.0
    r = run_cli_in_process("info", str(path))
    line = next(ln for ln in r.stdout.splitlines() if "compass field strength" in ln)
    assert f"WMM's {wmm:.3f} gauss" in line, line
    got = {int(i): (float(b), float(x)) for i, b, x in re.findall(r"MAG (\d) ([\d.]+) \(([\d.]+)x\)", line)}
    assert sorted(got) == [0, 1, 2]
    for i, m in enumerate(log.mags):
        b = float(np.median(np.linalg.norm(m.field_b, axis=1)))
        assert got[i][0] == pytest.approx(b, abs=6e-4) and got[i][1] == pytest.approx(b / wmm, abs=6e-3)
    assert got[2][1] > 1.25 and 0.85 < got[0][1] < 1.15
