"""``strapnav batch`` over every shared log plus one corrupted file, on a local process
pool and on a ``dask.distributed.LocalCluster`` with 2 worker processes (issue 11).

One test on purpose: both runs cover the same logs, and the second is only meaningful
next to the first (the two summaries must be equal). A coarse output rate (1 Hz)
keeps it to a few seconds; the filter itself runs at the IMU rate either way.

References: the folder listing of the shared logs (every log is a row), the corrupted
file's own bytes (a real DataFlash header, then noise), each output CSV read back
(its row count is the summary's), and the log's own IMU time span.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from conftest import SHARED_LOGS, first_violent_imu_s
from strapnav.ekf.state import FLAG_YAW_RESET
from strapnav.output import read_solution_csv

pd = pytest.importorskip("pandas")
pytest.importorskip("pyarrow")


def test_batch_local_and_dask_agree_and_a_bad_log_is_a_row(shared_logs_dir: Path, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture) -> None:
    distributed = pytest.importorskip("distributed")
    import strapnav
    from strapnav.batch import LOG_SUFFIXES, SUMMARY_COLUMNS
    from strapnav.cli import main

    # a corrupted log: a real DataFlash header (formats, parameters) and then noise
    head = (SHARED_LOGS / "DKLA_log171.bin").read_bytes()[:20000]
    bad = tmp_path / "in" / "corrupted.bin"
    bad.parent.mkdir()
    bad.write_bytes(head + np.random.default_rng(0).bytes(60000))
    logs = sorted(p for p in shared_logs_dir.iterdir() if p.suffix.lower() in LOG_SUFFIXES)
    assert len(logs) >= 10

    args = [str(shared_logs_dir), str(bad), "--rate", "1"]
    t0 = time.perf_counter()
    rc_local = main(["batch", *args, "-o", str(tmp_path / "local"), "--jobs", "2"])
    t_local = time.perf_counter() - t0
    err = capsys.readouterr().err
    assert f"[{len(logs) + 1}/{len(logs) + 1}]" in err  # progress over logs
    # the dask path on one log of each container format and the corrupted file (every
    # log again would double the test's time for no new path through the code)
    some = [p for p in logs if p.name.startswith(("PHX_", "PXRS_", "ERLE_pxf_plane"))]
    assert len(some) == 3
    t0 = time.perf_counter()
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        t_up = time.perf_counter() - t0
        rc_dask = main(["batch", *map(str, some), str(bad), "--rate", "1", "-o", str(tmp_path / "dask"),
                        "--scheduler", cluster.scheduler_address])
    t_dask = time.perf_counter() - t0
    err = capsys.readouterr().err
    print(f"batch of {len(logs) + 1} logs locally {t_local:.1f} s; {len(some) + 1} logs on dask {t_dask:.1f} s "
          f"(cluster start {t_up:.1f} s)")
    assert rc_local == rc_dask == 2  # some logs failed: exit 2, after writing everything
    assert "Traceback" not in err

    local = pd.read_parquet(tmp_path / "local" / "summary.parquet")
    dask = pd.read_parquet(tmp_path / "dask" / "summary.parquet")
    same = local[local["log"].isin([str(p) for p in [*some, bad]])].reset_index(drop=True)
    assert len(same) == len(some) + 1
    pd.testing.assert_frame_equal(same, dask)
    csv_local = (tmp_path / "local" / "summary.csv").read_text().splitlines()
    csv_dask = (tmp_path / "dask" / "summary.csv").read_text().splitlines()
    assert csv_dask[0] == csv_local[0] and len(csv_dask) == len(some) + 2
    assert all(line in csv_local for line in csv_dask[1:])
    assert list(local.columns) == list(SUMMARY_COLUMNS)

    # every shared log is a row, in the order given, and the corrupted file is the last
    assert [Path(v).name for v in local["log"]] == [p.name for p in logs] + [bad.name]
    row = local.iloc[-1]
    assert row["status"] == "error"
    assert str(bad) in row["error"] and "DataFlash" in row["error"]
    assert not (tmp_path / "local" / "corrupted.csv").exists()
    ok = local[local["status"] == "ok"]
    assert len(ok) >= 10
    assert (local.loc[local["status"] != "ok", "error"].str.len() > 0).all()
    for _, r in ok.iterrows():
        out = tmp_path / "local" / r["output"]
        n_lines = len(out.read_text().splitlines()) - 1
        assert n_lines == r["rows"] > 0, r["log"]
        assert r["gps_accepted"] > 0 and r["format"]
        # the yaw resets the summary counts are the output's rows flagged so
        flags = read_solution_csv(out)["flags"].astype(np.int64)
        assert r["yaw_resets"] == np.count_nonzero(flags & FLAG_YAW_RESET), r["log"]
        if np.isfinite(r["rms_yaw_deg"]):
            assert 0.0 <= r["yaw_in_3sd"] <= 1.0 and r["sd_yaw_deg"] > 0.0, r["log"]
    by_name = {Path(v).name: r for v, (_, r) in zip(local["log"], local.iterrows(), strict=True)}
    # DKLA crashes at 239 s (re-initialised after it); ERLE copter flies through; both
    # fuse their compass as a 3-axis field
    assert by_name["DKLA_log171.bin"]["reinits"] >= 1 and by_name["ERLE_pxf_copter_5-12-2014_218.BIN"]["reinits"] == 0
    for name in ("DKLA_log171.bin", "ERLE_pxf_copter_5-12-2014_218.BIN"):
        assert 0.0 < by_name[name]["nis_dof_mag3d"] < 1.0, name
        assert by_name[name]["yaw_in_3sd"] > 0.9, name
    # the rms_* window is replay --compare's: it ends 1 s before DKLA's first violent IMU
    # sample (|gyro| > 10 rad/s or |accel| > 5 g, found here from the log's own IMU)
    first = first_violent_imu_s(strapnav.open_log(shared_logs_dir / "DKLA_log171.bin").imu)
    dkla = by_name["DKLA_log171.bin"]
    assert first - 2.0 < dkla["compare_to_s"] <= first - 1.0 + 1.0, (dkla["compare_to_s"], first)  # 1 Hz rows
    assert dkla["compare_from_s"] < dkla["compare_to_s"]
    assert dkla["rms_yaw_deg"] < 4.0  # the crash left out (8.85 deg with it)
    # durations within the logs' own IMU spans
    span = {p.name: strapnav.open_log(p).imu.duration_s for p in logs[:3]}
    for _, r in local.iterrows():
        if Path(r["log"]).name in span and r["status"] == "ok":
            assert 0 < r["duration_s"] <= span[Path(r["log"]).name]
