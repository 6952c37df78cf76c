"""strapnav's Python API: open a log, run the filter, get pandas DataFrames.

Everything here is re-exported by the package itself::

    import strapnav
    log = strapnav.open_log("flight.bin")
    sol = strapnav.replay(log, smooth=False, rate_hz=10)
    df = sol.to_pandas()                   # the CSV contract's columns, indexed by time_s
    nis = sol.innovations["gps_pos"]       # one DataFrame per aiding source
    cmp = sol.comparison()                 # strapnav - onboard, at the onboard epochs

pandas is an optional dependency (``pip install "strapnav[pandas]"``); the filter
itself needs only numpy. Functions here read only :class:`~strapnav.pipeline.Solution`'s
public fields (``t_us``, ``x``, ``sd``, ``flags``, ``origin_llh``, ``innovations``,
``init``, ``meta``).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .errors import InputError

if TYPE_CHECKING:  # pragma: no cover
    import pandas as pd

    from .ekf.innovation import InnovationLog
    from .params import FilterParams
    from .pipeline.solution import Solution
    from .sensors import SensorLog

__all__ = [
    "open_log", "replay", "solution_frame", "innovation_frames", "innovation_frame",
    "comparison_frame", "comparison_stats_frame", "utc_offset_us", "require",
]

#: the optional extras and what they bring (shown when one is missing)
EXTRAS = {
    "pandas": "pandas", "pyarrow": "pandas", "plotly": "report", "gpxpy": "export",
    "dask": "dask", "distributed": "dask",
}


def require(module: str, what: str = "") -> Any:
    """Import an optional dependency, or raise one clear :class:`InputError` that says
    which extra installs it."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        extra = EXTRAS.get(module.split(".")[0], "all")
        need = f" for {what}" if what else ""
        raise InputError(
            f"{module} is needed{need} but is not installed; install it with "
            f'pip install "strapnav[{extra}]"'
        ) from None


def open_log(path: str | Path, imu: int | None = None, gps: int | None = None,
             quiet: bool = True, mag: int | None = None) -> SensorLog:
    """Read a DataFlash ``.bin``, MAVLink ``.tlog``, PX4 ``.ulg`` or legacy ``.px4log``
    into a :class:`~strapnav.sensors.SensorLog` (recognised by content); ``imu``,
    ``gps``, ``mag``: sensor instances (default: the primary ones)."""
    from .io import open_log as _open

    return _open(path, imu=imu, gps=gps, quiet=quiet, mag=mag)


def replay(log_or_path: SensorLog | str | Path, params: FilterParams | str | Path | None = None,
           smooth: bool = False, rate_hz: float = 50.0, engine: str = "kernel",
           origin_llh: np.ndarray | None = None, imu: int | None = None,
           gps: int | None = None, progress: Callable[[float], None] | None = None,
           mag: int | None = None) -> Solution:
    """Run the filter over a log (a :class:`SensorLog` or a path) and return the
    :class:`Solution`.

    ``params`` is a :class:`~strapnav.params.FilterParams`, a path to a params TOML or
    None (defaults). ``imu``/``gps``/``mag``: sensor instances when a path is given.
    ``smooth`` gives the Rauch-Tung-Striebel smoothed rows. The
    solution keeps the log and the parameters it ran with in ``meta["log"]`` and
    ``meta["params"]`` (what :meth:`Solution.comparison`, the report and the exports
    read).
    """
    from .params import FilterParams
    from .pipeline import replay as _replay
    from .pipeline.profile import log_specific

    log = (open_log(log_or_path, imu=imu, gps=gps, mag=mag) if isinstance(log_or_path, (str, Path))
           else log_or_path)
    if params is None:
        p = FilterParams()
    elif isinstance(params, (str, Path)):
        p = FilterParams.load(params)
    else:
        p = params
    p = copy.deepcopy(p).validate()  # never change the caller's object
    if log.mag is None and p.mag.use:
        p.mag.use = False
    if not (0.0 < rate_hz <= 1000.0):
        raise InputError(f"rate_hz must be within (0, 1000] Hz, got {rate_hz}")
    sol = _replay(log, p, rate_hz=rate_hz, engine=engine, origin_llh=origin_llh,
                  progress=progress, smooth=smooth)
    sol.meta["log"] = log
    sol.meta["params"] = log_specific(p, log)
    sol.innovations.params = sol.meta["params"]  # type: ignore[attr-defined] # gates for sol.innovations[src]
    sol.meta["rate_hz"] = float(rate_hz)
    return sol


# ------------------------------------------------------------------------ UTC time
#: GPS - UTC [s] from the given UTC instant on (IERS Bulletin C leap seconds, 2006-2017;
#: none have been added since 2017-01-01)
_LEAP = ((1136073600, 14), (1230768000, 15), (1341100800, 16), (1435708800, 17), (1483228800, 18))
GPS_EPOCH_UNIX_S = 315964800  #: 1980-01-06T00:00:00Z


def gps_minus_utc_s(unix_s: float) -> int:
    """Leap seconds between GPS time and UTC at a (UTC) UNIX time (13 before 2006)."""
    out = 13
    for t, n in _LEAP:
        if unix_s >= t:
            out = n
    return out


def gps_to_unix_us(week: np.ndarray, tow_ms: np.ndarray) -> np.ndarray:
    """UNIX time [us] (UTC) of GPS week / time-of-week [ms] stamps."""
    gps_s = GPS_EPOCH_UNIX_S + np.asarray(week, np.float64) * 604800.0 + np.asarray(tow_ms, np.float64) * 1e-3
    leap = np.array([gps_minus_utc_s(v) for v in np.atleast_1d(gps_s)], dtype=np.float64)
    return np.round((gps_s - leap.reshape(np.shape(gps_s))) * 1e6).astype(np.int64)


def utc_offset_us(meta: dict[str, Any]) -> tuple[int, str] | None:
    """(UTC - boot clock [us], where it came from) for a log, or None when the log has
    no GPS (or GPS-disciplined) time."""
    v = meta.get("utc_minus_boot_us")  # set by the readers from GPS time (0 is valid:
    if isinstance(v, (int, float)) and math.isfinite(v):  # SITL logs stamp in UNIX time)
        return int(v), str(meta.get("utc_source", "GPS time"))
    v = meta.get("unix_minus_boot_us")  # MAVLink SYSTEM_TIME (the autopilot's GPS clock)
    if isinstance(v, (int, float)) and v > 1e15:
        return int(v), "SYSTEM_TIME.time_unix_usec"
    return None


# ---------------------------------------------------------------------- DataFrames
def _pd() -> Any:
    return require("pandas", "DataFrames")


def solution_frame(sol: Solution, utc: bool = True) -> pd.DataFrame:
    """The solution as a DataFrame: the CSV contract's columns by name (``time_s`` as the
    index), plus ``time_utc`` (tz-aware UTC) when the log has GPS time."""
    from .output import CSV_COLUMNS, EXTRA_COLUMNS, csv_table

    pd = _pd()
    table = csv_table(sol.t_us, sol.x, sol.sd, sol.flags, sol.origin_llh, sol.gsf)
    cols = list(CSV_COLUMNS + EXTRA_COLUMNS)
    df = pd.DataFrame(table, columns=cols)
    df["flags"] = df["flags"].astype(np.int64)
    off = utc_offset_us(sol.meta.get("log").meta) if utc and sol.meta.get("log") is not None else None
    if off is not None:
        df["time_utc"] = pd.to_datetime(sol.t_us + off[0], unit="us", utc=True)
    df = df.set_index("time_s")
    df.attrs["origin_llh_deg"] = [math.degrees(sol.origin_llh[0]), math.degrees(sol.origin_llh[1]),
                                  float(sol.origin_llh[2])]
    if off is not None:
        df.attrs["utc_source"] = off[1]
    return df


#: measurement component names (and whether the unit is an angle) per aiding source
COMPONENTS: dict[str, tuple[tuple[str, ...], str]] = {
    "gps_pos": (("north", "east", "down"), "m"),
    "gps_vel": (("vn", "ve", "vd"), "mps"),
    "mag": (("yaw",), "deg"),
    "baro": (("alt",), "m"),
    "level": (("roll", "pitch"), "deg"),
    "mag3d": (("x", "y", "z"), "gauss"),
    "zaru": (("x", "y", "z"), "radps"),
    "side": (("fy",), "mps2"),
}


def gates(params: FilterParams | None) -> dict[tuple[str, int], float]:
    """χ² gate threshold per (source, dof), as the filter applies it."""
    from .ekf.packing import (
        P_GATE_BARO,
        P_GATE_MAG,
        P_GATE_MAG3,
        P_GATE_POS3,
        P_GATE_SIDE,
        P_GATE_VEL2,
        P_GATE_VEL3,
        P_GATE_ZARU,
        pack,
    )
    from .params import FilterParams

    p = pack(params or FilterParams())
    return {("gps_pos", 3): float(p[P_GATE_POS3]), ("gps_vel", 3): float(p[P_GATE_VEL3]),
            ("gps_vel", 2): float(p[P_GATE_VEL2]), ("mag", 1): float(p[P_GATE_MAG]),
            ("baro", 1): float(p[P_GATE_BARO]), ("level", 2): math.inf,
            ("mag3d", 3): float(p[P_GATE_MAG3]), ("zaru", 3): float(p[P_GATE_ZARU]),
            ("side", 1): float(p[P_GATE_SIDE])}


def innovation_frame(il: InnovationLog, source: str, params: FilterParams | None = None) -> pd.DataFrame:
    """One aiding source's updates: ``time_s``, the innovation ``innov_<c>_<unit>`` (z -
    predicted z) and its σ ``sd_<c>_<unit>`` (√ of the diagonal of S) per component,
    ``nis``, ``dof``, the χ² ``gate`` and ``accepted``. Only updates the filter
    evaluated (not rate-decimated ones)."""
    from .ekf.state import KIND_NAMES

    pd = _pd()
    if source not in KIND_NAMES:
        raise KeyError(f"unknown aiding source {source!r}; one of {', '.join(KIND_NAMES)}")
    k = KIND_NAMES.index(source)
    sel = np.flatnonzero(il.used & (il.kind == k))
    names, unit = COMPONENTS[source]
    y = il.z[sel] - il.z_pred[sel]
    scale = 1.0
    if unit == "deg":
        y = (y + np.pi) % (2 * np.pi) - np.pi
        scale = 180.0 / np.pi
    sd = np.sqrt(np.clip(np.diagonal(il.S[sel], axis1=1, axis2=2), 0.0, None))
    dof = il.dof[sel]
    data: dict[str, Any] = {"time_s": il.t_us[sel] * 1e-6}
    m = int(dof.max()) if sel.size else len(names)
    for j in range(min(m, len(names))):
        valid = dof > j
        data[f"innov_{names[j]}_{unit}"] = np.where(valid, y[:, j] * scale, np.nan)
        data[f"sd_{names[j]}_{unit}"] = np.where(valid, sd[:, j] * scale, np.nan)
    g = gates(params)
    data["nis"] = il.nis[sel]
    data["dof"] = dof
    data["gate"] = np.array([g.get((source, int(d)), np.nan) for d in dof], dtype=np.float64)
    data["accepted"] = il.accepted[sel].astype(bool)
    return pd.DataFrame(data).set_index("time_s")


def innovation_frames(sol_or_log: Solution | InnovationLog, params: FilterParams | None = None) -> dict[str, pd.DataFrame]:
    """``{source: DataFrame}`` for every aiding source the filter used."""
    from .ekf.state import KIND_NAMES

    il = getattr(sol_or_log, "innovations", sol_or_log)
    if params is None and hasattr(sol_or_log, "meta"):
        params = sol_or_log.meta.get("params")
    return {name: innovation_frame(il, name, params)
            for k, name in enumerate(KIND_NAMES) if (il.used & (il.kind == k)).any()}


def _log_of(sol: Solution, log: SensorLog | None) -> SensorLog:
    log = log if log is not None else sol.meta.get("log")
    if log is None:
        raise InputError("the solution does not carry its log: pass log=")
    return log


def _comparison(sol: Solution, log: SensorLog, skip_s: float, until_s: float | str | None):  # noqa: ANN202
    from .compare import compare, compare_over_window
    from .errors import NoUsableData

    if until_s == "auto":  # the window of replay --compare
        cmp, _ = compare_over_window(sol, log, skip_s)
    elif until_s is None or isinstance(until_s, (int, float)):
        cmp = compare(sol, log, skip_s=skip_s, until_s=None if until_s is None else float(until_s))
    else:
        raise InputError(f"until_s: expected 'auto', None or a time in seconds, got {until_s!r}")
    if cmp is None:
        raise NoUsableData(f"{log.meta.get('path', 'log')}: the log has no onboard estimate to compare with")
    return cmp


def comparison_frame(sol: Solution, log: SensorLog | None = None, skip_s: float = 30.0,
                     until_s: float | str | None = "auto") -> pd.DataFrame:
    """strapnav - onboard at the onboard estimate's epochs (``time_s`` index; columns
    north_m ... yaw_deg as in ``replay --compare``, then strapnav's own 1-sigma of each
    but ``horiz_m``, named as in the solution CSV: north_sd_m ... yaw_sd_deg), over the
    whole overlap. ``attrs["sources"]`` names the onboard messages used and
    ``attrs["window"]`` the time window of the statistics: with ``until_s="auto"``
    that of ``replay --compare`` (the first ``skip_s`` skipped, shortened on a short
    log, and the end 1 s before a violent event such as a crash); ``None``: to the end
    of the solution; a number: to that time [s]."""
    from .compare import CHANNELS

    pd = _pd()
    log = _log_of(sol, log)
    cmp = _comparison(sol, log, skip_s, until_s)
    sd = cmp.sd or {}
    df = pd.DataFrame({"time_s": cmp.t_s, **{c: cmp.diffs[c] for c in CHANNELS if c in cmp.diffs},
                       **{c.replace("_", "_sd_", 1): sd[c] for c in CHANNELS if c in sd}})
    df = df.set_index("time_s")
    df.attrs["sources"] = dict(cmp.sources)
    df.attrs["window"] = tuple(cmp.window)
    return df


def comparison_stats_frame(sol: Solution, log: SensorLog | None = None, skip_s: float = 30.0,
                           until_s: float | str | None = "auto") -> pd.DataFrame:
    """RMS, p95, max of |strapnav - onboard|, the sample count, and the fraction of the
    samples within 3 of strapnav's 1-sigma (``in_3sd``, :meth:`strapnav.compare.
    Comparison.within`; NaN for ``horiz_m``) per channel, over the window of
    :func:`comparison_frame` (by default that of ``replay --compare``, so the figures
    are those of its ``_compare_stats.csv``; ``attrs["window"]`` gives it)."""
    pd = _pd()
    log = _log_of(sol, log)
    cmp = _comparison(sol, log, skip_s, until_s)
    st = cmp.stats()
    inside = cmp.within(3.0)
    df = pd.DataFrame([(k, *v, inside.get(k, float("nan"))) for k, v in st.items()],
                      columns=["channel", "rms", "p95", "max", "n", "in_3sd"]).set_index("channel")
    df.attrs["window"] = tuple(cmp.window)
    return df
