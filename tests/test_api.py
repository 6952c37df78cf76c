"""The Python API (issue 11): the README's example, DataFrames by name, innovations per
source, UTC time, Parquet, ``python -m strapnav`` and the missing-extra message.

References: the CSV contract's column list copied from the contract text (not from
strapnav.output), pymap3d for geodetic -> NED, the filter's own accept/reject
decisions against the χ² quantiles from scipy, the dates in the shared logs' file names
and folders, and the CSV that ``replay`` writes.
"""

from __future__ import annotations

import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, SHARED_LOGS, shared_log

pd = pytest.importorskip("pandas")

DEMO = ROOT / "data" / "demo.tlog"

#: the CSV contract (docs/contracts.md), copied from its text
CONTRACT_COLUMNS = (
    "time_s,lat_deg,lon_deg,alt_m,north_m,east_m,down_m,vn_mps,ve_mps,vd_mps,roll_deg,pitch_deg,yaw_deg,"
    "north_sd_m,east_sd_m,down_sd_m,vn_sd_mps,ve_sd_mps,vd_sd_mps,roll_sd_deg,pitch_sd_deg,yaw_sd_deg"
).split(",")


def readme_python_blocks() -> list[str]:
    """The ```python blocks of the README's "Python" section."""
    text = (ROOT / "README.md").read_text()
    m = re.search(r"^## Python\n(.*?)(?=^## )", text, flags=re.S | re.M)
    assert m, "README has no '## Python' section"
    return re.findall(r"```python\n(.*?)```", m.group(1), flags=re.S)


@pytest.fixture(scope="module")
def demo_sol():  # noqa: ANN201
    import strapnav

    return strapnav.replay(DEMO, rate_hz=10)


def test_readme_python_example_runs(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> None:
    blocks = readme_python_blocks()
    assert len(blocks) >= 2
    monkeypatch.chdir(ROOT)
    ns: dict = {}
    exec(compile(blocks[0], "README.md:python[0]", "exec"), ns)  # noqa: S102 - our own README
    df = ns["df"]
    assert isinstance(df, pd.DataFrame)
    assert df.index.name == "time_s"
    assert list(df.columns[: len(CONTRACT_COLUMNS) - 1]) == CONTRACT_COLUMNS[1:]
    assert len(df) > 1000 and np.all(np.diff(df.index.to_numpy()) > 0)
    gps = ns["gps"]
    assert {"nis", "accepted", "gate", "innov_north_m", "sd_north_m"} <= set(gps.columns)
    out = capsys.readouterr().out
    assert "GPS position: mean NIS" in out
    # the second block reads a shared real log (path as in the README, relative to the repo)
    if not (SHARED_LOGS / "ERLE_pxf_copter_5-12-2014_218.BIN").is_file():
        shared_log("ERLE_pxf_copter_5-12-2014_218.BIN")  # skips, or fails under CI
    code = blocks[1].replace("../shared/data/logs/", f"{SHARED_LOGS.as_posix()}/")
    exec(compile(code, "README.md:python[1]", "exec"), ns)  # noqa: S102
    cmp = ns["cmp"]
    assert isinstance(cmp, pd.DataFrame) and cmp.index.name == "time_s"
    assert {"north_m", "horiz_m", "yaw_deg"} <= set(cmp.columns)
    assert cmp.attrs["sources"]["position"] == "EKF1"


def test_frame_matches_state_and_pymap3d(demo_sol) -> None:  # noqa: ANN001
    from strapnav.ekf.state import I_LAT, I_LON, I_YAW, VEL

    pymap3d = pytest.importorskip("pymap3d")
    df = demo_sol.to_pandas()
    assert np.allclose(df.index.to_numpy(), demo_sol.t_us * 1e-6)
    assert np.allclose(df["lat_deg"], np.degrees(demo_sol.x[:, I_LAT]), atol=1e-12)
    assert np.allclose(df["lon_deg"], np.degrees(demo_sol.x[:, I_LON]), atol=1e-12)
    assert np.allclose(df[["vn_mps", "ve_mps", "vd_mps"]].to_numpy(), demo_sol.x[:, VEL])
    assert np.allclose(np.radians(df["yaw_deg"]), demo_sol.x[:, I_YAW])
    lat0, lon0, h0 = np.degrees(demo_sol.origin_llh[0]), np.degrees(demo_sol.origin_llh[1]), demo_sol.origin_llh[2]
    n, e, d = pymap3d.geodetic2ned(df["lat_deg"].to_numpy(), df["lon_deg"].to_numpy(), df["alt_m"].to_numpy(),
                                   lat0, lon0, h0)
    assert np.max(np.abs(df["north_m"] - n)) < 1e-3
    assert np.max(np.abs(df["east_m"] - e)) < 1e-3
    assert np.max(np.abs(df["down_m"] - d)) < 1e-3
    assert df["flags"].dtype == np.int64


def test_innovations_per_source_agree_with_the_filters_gate(demo_sol) -> None:  # noqa: ANN001
    from scipy.stats import chi2

    frames = demo_sol.innovations.to_pandas()
    assert set(frames) == {"gps_pos", "gps_vel", "mag", "mag3d", "baro", "zaru"}
    assert list(demo_sol.innovations) == list(frames) and "mag" in demo_sol.innovations
    with pytest.raises(KeyError, match="unknown aiding source"):
        demo_sol.innovations["gps"]
    params = demo_sol.meta["params"]
    prob = {"gps_pos": params.gps.gate_pos, "gps_vel": params.gps.gate_vel,
            "mag": params.mag.gate, "mag3d": params.mag.gate_3d, "baro": params.baro.gate,
            "zaru": params.imu.zaru_gate}
    summary = demo_sol.innovations.summary()
    for name, df in frames.items():
        assert len(df) == summary[name]["used"]
        assert int(df["accepted"].sum()) == summary[name]["accepted"]
        gate = chi2.ppf(prob[name], df["dof"].to_numpy())
        assert np.allclose(df["gate"], gate)
        # the filter's own decisions are those of its χ² gate on the NIS
        assert np.array_equal(df["accepted"].to_numpy(), df["nis"].to_numpy() <= gate)
        # NIS of a 1-dof source is (innovation / sd)^2
        if (df["dof"] == 1).all():
            c = [col for col in df.columns if col.startswith("innov_")][0]
            sd = df["sd_" + c[len("innov_"):]]
            assert np.allclose(df["nis"], (df[c] / sd) ** 2, rtol=1e-6)
    # the demo is strapnav's own simulation: a consistent filter's mean NIS is near the dof
    assert 0.5 < frames["gps_pos"]["nis"].mean() / 3 < 2.0


@pytest.mark.parametrize("name, date, hours", [
    ("ERLE_pxf_copter_5-12-2014_218.BIN", "2014-12-05", None),  # folder pxf/copter/5-12-2014
    # the tlog is named by the ground station's local clock, 16:44 on 2018-09-17 (Pacific
    # daylight time, UTC-7): its data start minutes later in UTC
    ("PHX_2018-09-17_16-44-06.tlog", "2018-09-17", (23 + 44 / 60, 24.0)),
])
def test_utc_column_from_gps_time(name: str, date: str, hours: tuple | None) -> None:
    import strapnav

    sol = strapnav.replay(shared_log(name), rate_hz=1)
    utc = sol.to_pandas()["time_utc"]
    assert str(utc.dt.tz) == "UTC"
    t0 = utc.iloc[0]
    assert t0.strftime("%Y-%m-%d") == date
    if hours:
        h = t0.hour + t0.minute / 60
        assert hours[0] <= h < hours[1]
    # the UTC column runs on the boot clock: same spacing to the microsecond
    d_boot = utc.index.to_numpy() - utc.index[0]
    d_utc = (utc - t0).dt.total_seconds().to_numpy()
    assert np.allclose(d_boot, d_utc, atol=2e-6)


def test_parquet_output_matches_csv_and_carries_metadata(tmp_path: Path) -> None:
    pytest.importorskip("pyarrow")
    from strapnav.cli import main
    from strapnav.export import read_parquet_metadata

    log = shared_log("ASCEND_test.ulg")
    assert main(["replay", str(log), "-o", str(tmp_path / "a.csv"), "--rate", "5", "-q"]) == 0
    assert main(["replay", str(log), "-o", str(tmp_path / "a.parquet"), "--rate", "5", "-q"]) == 0
    csv = pd.read_csv(tmp_path / "a.csv")
    pq = pd.read_parquet(tmp_path / "a.parquet")
    assert list(pq.columns[: len(csv.columns)]) == list(csv.columns)
    assert list(csv.columns[: len(CONTRACT_COLUMNS)]) == CONTRACT_COLUMNS
    assert len(pq) == len(csv)
    for c in csv.columns:  # the CSV rounds to 4-9 decimals
        assert np.allclose(pq[c], csv[c], atol=1e-4, rtol=0), c
    assert "time_utc" in pq.columns and str(pq["time_utc"].dt.tz) == "UTC"
    md = read_parquet_metadata(tmp_path / "a.parquet")
    import strapnav

    assert md["strapnav_version"] == strapnav.__version__
    assert md["log"] == str(log) and md["format"] == "ULog"
    assert md["rate_hz"] == 5.0
    assert math.isclose(md["params"]["gps"]["gate_pos"], strapnav.FilterParams().gps.gate_pos)


def test_python_dash_m_strapnav() -> None:
    res = subprocess.run([sys.executable, "-m", "strapnav", "--version"], capture_output=True,
                         text=True, timeout=60, cwd=ROOT)
    assert res.returncode == 0 and res.stdout.startswith("strapnav ")
    res = subprocess.run([sys.executable, "-m", "strapnav", "--help"], capture_output=True,
                         text=True, timeout=60, cwd=ROOT)
    assert res.returncode == 0
    assert "SPEC" not in res.stdout and "Thin:" not in res.stdout
    for cmd in ("replay", "report", "export", "batch"):
        assert cmd in res.stdout


def test_missing_extra_says_how_to_install(monkeypatch: pytest.MonkeyPatch, demo_sol) -> None:  # noqa: ANN001
    from strapnav.errors import InputError

    monkeypatch.setitem(sys.modules, "pandas", None)  # import pandas now raises ImportError
    with pytest.raises(InputError, match=r'pip install "strapnav\[pandas\]"'):
        demo_sol.to_pandas()


def test_replay_does_not_change_the_callers_params() -> None:
    import strapnav

    p = strapnav.FilterParams()
    before = p.to_dict()
    strapnav.replay(shared_log("ERLE_pxf_plane_5-12-2014_05_12_2014_E.BIN"), p, rate_hz=1)  # no mag in it
    assert p.to_dict() == before


def test_gps_time_to_utc_leap_seconds() -> None:
    """GPS - UTC from IERS Bulletin C: 15 s until 2012-06-30, 16 s from 2012-07-01,
    17 s from 2015-07-01, 18 s from 2017-01-01; GPS week 0 began 1980-01-06."""
    from datetime import UTC, datetime

    from strapnav.api import gps_minus_utc_s, gps_to_unix_us

    def unix(*ymd: int) -> float:
        return datetime(*ymd, tzinfo=UTC).timestamp()

    assert gps_minus_utc_s(unix(2012, 6, 30, 12)) == 15
    assert gps_minus_utc_s(unix(2012, 7, 1, 12)) == 16
    assert gps_minus_utc_s(unix(2016, 12, 31, 12)) == 17
    assert gps_minus_utc_s(unix(2017, 1, 1, 12)) == 18
    # the second GPS week-number rollover: week 2048 began 2019-04-07 00:00:00 GPS time,
    # i.e. 2019-04-06 23:59:42 UTC; and the first, week 1024, at 1999-08-22 00:00:00 GPS
    # (GPS - UTC was 13 s then)
    t = gps_to_unix_us(np.array([2048, 1024]), np.array([0.0, 0.0]))
    assert t[0] == int(unix(2019, 4, 6, 23, 59, 42) * 1e6)
    assert t[1] == int(unix(1999, 8, 21, 23, 59, 47) * 1e6)
