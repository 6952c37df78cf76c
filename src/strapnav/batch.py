"""Reprocess many logs: one output per log and a summary table.

:func:`process_log` is the unit of work: it reads one log, runs the filter, writes the
log's output (CSV or Parquet, optionally an HTML report) and returns one summary row.
It never raises: a bad log becomes a row with ``status = "error"`` and its message
(``"failed"`` for an internal error), so one corrupt file never ends a run.

:func:`run_batch` sends the same tasks either to a local pool of worker processes
(``jobs``) or to a Dask distributed cluster (``scheduler="tcp://HOST:PORT"``), collects
the rows in input order and writes ``summary.csv`` and ``summary.parquet``.

On a cluster, the workers read the logs and write the outputs themselves: every worker
needs strapnav installed (the same version) and the input and output paths on a shared
file system (the same path on every machine).
"""

from __future__ import annotations

import csv
import math
import os
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .errors import InputError

#: file name endings taken from a folder (files named explicitly are always taken)
LOG_SUFFIXES = (".bin", ".tlog", ".ulg", ".px4log")

#: the summary's columns, in order
SUMMARY_COLUMNS = (
    "log", "format", "vehicle", "duration_s", "rows",
    "gps_accepted", "gps_rejected", "gps_vel_accepted", "gps_vel_rejected", "yaw_resets", "reinits",
    "nis_dof_gps_pos", "nis_dof_gps_vel", "nis_dof_mag", "nis_dof_mag3d", "nis_dof_baro",
    "onboard", "rms_horiz_m", "rms_down_m", "rms_vn_mps", "rms_ve_mps", "rms_vd_mps",
    "rms_roll_deg", "rms_pitch_deg", "rms_yaw_deg", "sd_yaw_deg", "yaw_in_3sd",
    "compare_from_s", "compare_to_s", "soft_iron_half_diff", "soft_iron_xy",
    "output", "status", "error",
)
_FLOAT = {c for c in SUMMARY_COLUMNS if c.startswith(("nis_", "rms_", "soft_iron_"))
          or c in ("duration_s", "sd_yaw_deg", "yaw_in_3sd", "compare_from_s", "compare_to_s")}
_INT = {"rows", "gps_accepted", "gps_rejected", "gps_vel_accepted", "gps_vel_rejected", "yaw_resets", "reinits"}


@dataclass
class BatchOptions:
    """What every task runs with (picklable; sent to the workers)."""

    out_format: str = "csv"  # "csv" or "parquet"
    rate_hz: float = 50.0
    smooth: bool = False
    params: Any = None  # FilterParams or None (defaults)
    report: bool = False
    imu: int | None = None
    gps: int | None = None
    mag: int | None = None
    #: fit each log's compass soft iron before its run, as replay does: None (the
    #: default) unless ``params`` hold one (a params file that sets it, as tune's do, or
    #: FilterParams with a non-zero one), True always (``--mag-cal``), False never
    #: (``--no-mag-cal``)
    mag_cal: bool | None = None


def find_logs(inputs: Sequence[str | Path]) -> list[Path]:
    """Logs named directly, plus those in given folders (recursively, by file ending),
    each once, in the order given (folders sorted)."""
    out: list[Path] = []
    seen: set[Path] = set()
    for item in inputs:
        p = Path(item)
        if p.is_dir():
            found = sorted(q for q in p.rglob("*") if q.is_file() and q.suffix.lower() in LOG_SUFFIXES)
        elif p.exists() or p.is_symlink():
            found = [p]
        else:
            raise InputError(f"{p}: no such file or folder")
        for q in found:
            key = q.resolve()
            if key not in seen:
                seen.add(key)
                out.append(q)
    if not out:
        raise InputError(f"no logs found in {', '.join(map(str, inputs))} "
                         f"(folders are searched for {', '.join(LOG_SUFFIXES)})")
    return out


def output_names(logs: Sequence[Path], suffix: str) -> list[str]:
    """One distinct output file name per log: its stem, with ``_2``, ``_3`` ... for
    repeated stems."""
    names: list[str] = []
    used: set[str] = set()
    for p in logs:
        stem = p.stem or p.name
        name, k = f"{stem}{suffix}", 2
        while name.lower() in used:
            name, k = f"{stem}_{k}{suffix}", k + 1
        used.add(name.lower())
        names.append(name)
    return names


def empty_row(path: str | Path) -> dict[str, Any]:
    row: dict[str, Any] = dict.fromkeys(SUMMARY_COLUMNS)
    for c in _FLOAT:
        row[c] = math.nan
    row.update(log=str(path), format="", vehicle="", onboard="", output="", status="", error="")
    return row


def process_log(path: str | Path, out_path: str | Path, opts: BatchOptions) -> dict[str, Any]:
    """Run one log and write its output; the summary row (never raises)."""
    row = empty_row(path)
    try:
        _process(Path(path), Path(out_path), opts, row)
        row["status"] = "ok"
    except InputError as exc:
        row["status"], row["error"] = "error", " ".join(str(exc).split())
    except MemoryError:
        row["status"], row["error"] = "failed", "out of memory"
    except Exception as exc:  # noqa: BLE001 - one bad log must not end the run
        row["status"], row["error"] = "failed", f"internal error: {type(exc).__name__}: {' '.join(str(exc).split())}"
    return row


def _process(path: Path, out: Path, opts: BatchOptions, row: dict[str, Any]) -> None:
    import numpy as np

    from . import api
    from .compare import compare_over_window
    from .ekf.state import FLAG_YAW_RESET
    from .output import write_solution_csv

    log = api.open_log(path, imu=opts.imu, gps=opts.gps, mag=opts.mag)
    meta = log.meta
    row["format"] = str(meta.get("format", ""))
    row["vehicle"] = str(meta.get("vehicle_type") or meta.get("firmware") or "")
    from .params import FilterParams, sets_soft_iron
    from .tuning.magcal import wants_mag_cal

    params, choice = opts.params, opts.mag_cal
    if isinstance(params, (str, Path)):
        written = FilterParams.read(params)
        params = FilterParams.from_dict(written, where=str(params))
        if choice is None and sets_soft_iron(written):
            choice = False  # as replay: a params file that sets the soft iron is used as it is
    params = params or FilterParams()
    if wants_mag_cal(choice, log, params):
        from .tuning.magcal import fit_soft_iron

        params = fit_soft_iron(log, params).apply(params)
    sol = api.replay(log, params, smooth=opts.smooth, rate_hz=opts.rate_hz)
    used = sol.meta.get("params")
    if used is not None and log.mag is not None and used.mag.use:
        row["soft_iron_half_diff"] = float(used.mag.soft_iron_half_diff)
        row["soft_iron_xy"] = float(used.mag.soft_iron_xy)
    n = len(sol)
    row["rows"] = n
    row["duration_s"] = float((sol.t_us[-1] - sol.t_us[0]) * 1e-6) if n > 1 else 0.0
    summ = sol.innovations.summary()
    for src, (a, r) in (("gps_pos", ("gps_accepted", "gps_rejected")),
                        ("gps_vel", ("gps_vel_accepted", "gps_vel_rejected"))):
        s = summ.get(src)
        row[a], row[r] = (int(s["accepted"]), int(s["rejected"])) if s else (0, 0)
    for src in ("gps_pos", "gps_vel", "mag", "mag3d", "baro"):
        s = summ.get(src)
        if s and s["dof"] and math.isfinite(s["mean_nis"]):
            row[f"nis_dof_{src}"] = float(s["mean_nis"] / s["dof"])
    row["yaw_resets"] = int(np.count_nonzero(sol.flags & FLAG_YAW_RESET))
    row["reinits"] = len(sol.meta.get("reinit_s") or [])
    # the window of replay --compare: the start skipped, the end before a violent event
    cmp, _ = compare_over_window(sol, log)
    if cmp is not None:
        st = cmp.stats()
        row["onboard"] = ",".join(f"{k}={v}" for k, v in cmp.sources.items())
        row["compare_from_s"], row["compare_to_s"] = float(cmp.window[0]), float(cmp.window[1])
        for ch in ("horiz_m", "down_m", "vn_mps", "ve_mps", "vd_mps", "roll_deg", "pitch_deg", "yaw_deg"):
            if ch in st:
                row[f"rms_{ch}"] = float(st[ch][0])
        inside = cmp.within(3.0)
        if "yaw_deg" in inside:
            row["sd_yaw_deg"] = cmp.median_sd("yaw_deg")
            row["yaw_in_3sd"] = inside["yaw_deg"]
    if out.exists() and out.resolve() == path.resolve():
        raise InputError(f"{out}: refusing to overwrite the input log")
    if opts.out_format == "parquet":
        from .export import write_parquet

        write_parquet(out, sol, log)
    else:
        write_solution_csv(out, sol.t_us, sol.x, sol.sd, sol.flags, sol.origin_llh, sol.gsf)
    row["output"] = out.name
    if opts.report:
        from .report import write_report

        write_report(out.with_suffix(".html"), sol, log)


# ---------------------------------------------------------------------- progress
class LogProgress:
    """A bar over logs on a terminal; one line per finished log otherwise."""

    def __init__(self, total: int, quiet: bool = False, stream: Any = None) -> None:
        self.total, self.done, self.failed = total, 0, 0
        self.quiet = quiet
        self.stream = stream or sys.stderr
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.t0 = time.monotonic()

    def update(self, row: dict[str, Any]) -> None:
        self.done += 1
        self.failed += row["status"] != "ok"
        if self.quiet:
            return
        el = time.monotonic() - self.t0
        if self.tty:
            w = 30
            k = round(w * self.done / max(self.total, 1))
            self.stream.write(f"\rbatch [{'#' * k}{'.' * (w - k)}] {self.done}/{self.total} logs, "
                              f"{self.failed} failed, {el:5.1f} s")
            if self.done == self.total:
                self.stream.write("\n")
        else:
            what = "ok" if row["status"] == "ok" else f"{row['status']}: {row['error']}"
            self.stream.write(f"[{self.done}/{self.total}] {Path(row['log']).name}: {what}\n")
        self.stream.flush()


# ---------------------------------------------------------------------- runners
def _run_local(tasks: list[tuple[str, str]], opts: BatchOptions, jobs: int,
               on_row: Callable[[int, dict[str, Any]], None]) -> None:
    if jobs <= 1 or len(tasks) == 1:
        for i, (p, o) in enumerate(tasks):
            on_row(i, process_log(p, o, opts))
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    # fork (where there is one) shares the compiled kernel with the workers
    ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else None
    if ctx is not None:
        _warm_up()
    pool = ProcessPoolExecutor(min(jobs, len(tasks)), mp_context=ctx)
    try:
        futs = {pool.submit(process_log, p, o, opts): i for i, (p, o) in enumerate(tasks)}
        for f in as_completed(futs):
            i = futs[f]
            try:
                row = f.result()
            except Exception as exc:  # noqa: BLE001 - a worker that died (e.g. killed)
                row = empty_row(tasks[i][0])
                row["status"], row["error"] = "failed", f"worker died: {type(exc).__name__}: {exc}"
            on_row(i, row)
    finally:  # on Ctrl-C: do not start the logs still queued
        pool.shutdown(wait=True, cancel_futures=True)


def _warm_up() -> None:
    """Bind (load or compile) the filter kernel in this process before workers fork:
    a short simulated flight through every aiding path."""
    try:
        from .pipeline import replay
        from .sim import simulate

        replay(simulate("multirotor", seed=0, duration_s=8.0, imu_rate_hz=50.0).log, rate_hz=1.0)
    except Exception:  # noqa: BLE001 - only a speed-up
        pass


def _run_dask(tasks: list[tuple[str, str]], opts: BatchOptions, address: str,
              on_row: Callable[[int, dict[str, Any]], None]) -> None:
    from .api import require

    require("distributed", "--scheduler")
    from distributed import Client, as_completed

    try:
        client = Client(address, timeout="15s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise InputError(f"--scheduler {address}: cannot reach the Dask scheduler ({exc})") from None
    try:
        futs = client.map(process_log, [p for p, _ in tasks], [o for _, o in tasks],
                          opts=opts, pure=False)
        index = {f.key: i for i, f in enumerate(futs)}
        for f in as_completed(futs):
            i = index[f.key]
            try:
                row = f.result()
            except Exception as exc:  # noqa: BLE001 - a worker lost with the task
                row = empty_row(tasks[i][0])
                row["status"], row["error"] = "failed", f"worker failed: {type(exc).__name__}: {exc}"
            on_row(i, row)
    finally:
        client.close()


def run_batch(inputs: Iterable[str | Path], outdir: str | Path, opts: BatchOptions | None = None,
              jobs: int | None = None, scheduler: str | None = None, quiet: bool = False,
              progress_stream: Any = None) -> list[dict[str, Any]]:
    """Process every log; write the outputs and ``summary.csv``/``summary.parquet`` into
    ``outdir``; return the summary rows in input order."""
    opts = opts or BatchOptions()
    logs = find_logs(list(inputs))
    out = Path(outdir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"-o {out}: cannot create folder ({exc.strerror})") from None
    from .paths import check_writable

    check_writable([("-o", out / "summary.csv")])  # before the first log, not after the last
    suffix = ".parquet" if opts.out_format == "parquet" else ".csv"
    names = output_names(logs, suffix)
    inputs_resolved = {p.resolve() for p in logs}
    for name in ("summary.csv", "summary.parquet", *names):
        if (out / name).resolve() in inputs_resolved:
            raise InputError(f"{out / name}: refusing to overwrite an input log")
    tasks = [(str(p.absolute()), str((out / n).absolute())) for p, n in zip(logs, names, strict=True)]
    rows: list[dict[str, Any] | None] = [None] * len(tasks)
    bar = LogProgress(len(tasks), quiet=quiet, stream=progress_stream)

    def on_row(i: int, row: dict[str, Any]) -> None:
        row["log"] = str(logs[i])  # as the user named it, in the message too
        if row.get("error"):
            row["error"] = row["error"].replace(tasks[i][0], str(logs[i]))
        rows[i] = row
        bar.update(row)

    try:
        if scheduler:
            _run_dask(tasks, opts, scheduler, on_row)
        else:
            _run_local(tasks, opts, jobs or os.cpu_count() or 1, on_row)
    finally:
        done = [r for r in rows if r is not None]  # keep what was computed, even on Ctrl-C
        if done:
            write_summary(out, done)
    return [r for r in rows if r is not None]


def write_summary(outdir: Path, rows: list[dict[str, Any]]) -> list[Path]:
    """``summary.csv`` always; ``summary.parquet`` too when pyarrow is there."""
    paths = [outdir / "summary.csv"]
    with paths[0].open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(SUMMARY_COLUMNS)
        for r in rows:
            w.writerow([_fmt(c, r.get(c)) for c in SUMMARY_COLUMNS])
    try:
        import pandas  # noqa: F401
        import pyarrow  # noqa: F401
    except ImportError:
        return paths
    summary_frame(rows).to_parquet(outdir / "summary.parquet", index=False)
    paths.append(outdir / "summary.parquet")
    return paths


def summary_frame(rows: list[dict[str, Any]]) -> Any:
    """The summary rows as a DataFrame with fixed column types."""
    import pandas as pd

    df = pd.DataFrame([{c: r.get(c) for c in SUMMARY_COLUMNS} for r in rows], columns=list(SUMMARY_COLUMNS))
    for c in SUMMARY_COLUMNS:
        if c in _FLOAT:
            df[c] = df[c].astype("float64")
        elif c in _INT:
            df[c] = df[c].astype("Int64")
        else:
            df[c] = df[c].fillna("").astype(str)
    return df


def _fmt(col: str, v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return "" if not math.isfinite(v) else f"{v:.6g}"
    return str(v)
