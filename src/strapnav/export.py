"""Exports for data and GIS tools: Parquet, KML and GPX.

* **Parquet** (``replay -o OUT.parquet``, :func:`write_parquet`): the CSV contract's
  columns in the same order, plus ``time_utc`` where the log has GPS time, and the run's
  metadata (log, format, parameters, strapnav version, origin) as JSON under the schema
  key ``strapnav``. Needs pyarrow (``pip install "strapnav[pandas]"``).
* **GPX 1.1** (:func:`write_gpx`), written with gpxpy: three tracks, the fused strapnav
  track (each point's 1-σ north/east/down in a ``strapnav:`` extension), the GPS fixes
  and the onboard estimate.
* **KML 2.2** (:func:`write_kml`), written with the standard library's ElementTree:
  the same three tracks as ``LineString`` placemarks, the fused one with its σ summary
  as description and ``ExtendedData``. Why not a library: simplekml has had no release
  since 2021, and fastkml brings its own geometry and date stacks for what here is
  three placemarks; the KML written is small, and the tests parse it with an XML parser.

Times in GPX are UTC (from the log's GPS time); a log without GPS time gives points
without ``<time>``.
"""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from .errors import InputError

GPX_NS = "https://strapnav.invalid/xmlns/gpx-ext/1"  #: namespace of strapnav's GPX extensions
KML_NS = "http://www.opengis.net/kml/2.2"


@dataclass
class Track:
    """A named track: boot-clock times [us] and geodetic lat/lon [deg], alt [m]."""

    name: str
    t_us: np.ndarray
    lat_deg: np.ndarray
    lon_deg: np.ndarray
    alt_m: np.ndarray
    sd_ned_m: np.ndarray | None = None  # (n, 3) 1-sigma north/east/down [m]
    description: str = ""

    def __len__(self) -> int:
        return int(self.t_us.shape[0])


def _log(sol: Any, log: Any) -> Any:
    log = log if log is not None else sol.meta.get("log")
    if log is None:
        raise InputError("the solution does not carry its log: pass log=")
    return log


def fused_track(sol: Any) -> Track:
    from .ekf.state import E_D, E_E, E_N, E_POS, I_H, I_LAT, I_LON

    sd = sol.sd[:, E_POS]
    h = np.hypot(sol.sd[:, E_N], sol.sd[:, E_E])
    v = sol.sd[:, E_D]
    desc = ""
    if len(sol):
        desc = (f"strapnav fused solution, 1-sigma horizontal median {np.median(h):.2f} m "
                f"(max {h.max():.2f} m), vertical median {np.median(v):.2f} m "
                f"(max {v.max():.2f} m)")
    return Track("strapnav", sol.t_us, np.degrees(sol.x[:, I_LAT]), np.degrees(sol.x[:, I_LON]),
                 sol.x[:, I_H].copy(), sd, desc)


def gps_track(log: Any, min_fix: int = 3) -> Track:
    g = log.gps.select(log.gps.good(min_fix))
    return Track("GPS", g.t_us, np.degrees(g.lat), np.degrees(g.lon), g.alt_m,
                 description=f"GPS fixes ({g.source or 'GPS'}, fix type >= {min_fix})")


def onboard_track(log: Any) -> Track | None:
    """The autopilot's own position estimate (same preference order as ``--compare``)."""
    from .compare import LAST, PRIORITY

    refs = log.reference or {}
    names = ([n for n in PRIORITY if n in refs] + sorted(n for n in refs if n not in PRIORITY and n not in LAST)
             + [n for n in LAST if n in refs])
    for name in names:
        r = refs[name]
        ok = np.isfinite(r.lat) & np.isfinite(r.lon) & ~((r.lat == 0) & (r.lon == 0))
        if len(r) > 1 and ok.mean() > 0.5:
            r = r.select(ok)
            alt = np.where(np.isfinite(r.alt_m), r.alt_m, 0.0)
            return Track(f"onboard ({name})", r.t_us, np.degrees(r.lat), np.degrees(r.lon), alt,
                         description=f"the autopilot's own estimate, {name}")
    return None


def tracks(sol: Any, log: Any = None) -> list[Track]:
    """[fused, GPS, onboard] (onboard left out when the log has none)."""
    log = _log(sol, log)
    params = sol.meta.get("params")
    min_fix = params.gps.min_fix if params is not None else 3
    out = [fused_track(sol), gps_track(log, min_fix)]
    ob = onboard_track(log)
    if ob is not None:
        out.append(ob)
    return out


def _utc(log: Any) -> int | None:
    from .api import utc_offset_us

    off = utc_offset_us(log.meta)
    return None if off is None else off[0]


def _check_target(path: Path, log: Any) -> None:
    src = log.meta.get("path")
    if src and Path(src).exists() and path.exists() and path.resolve() == Path(src).resolve():
        raise InputError(f"{path}: refusing to overwrite the input log")


# ------------------------------------------------------------------------- GPX
def write_gpx(path: str | Path, sol: Any, log: Any = None) -> list[tuple[str, int]]:
    """Write the three tracks as GPX 1.1; returns [(track name, points)]."""
    from .api import require

    require("gpxpy", "GPX export")
    import gpxpy.gpx as gg

    log = _log(sol, log)
    p = Path(path)
    _check_target(p, log)
    off = _utc(log)
    gpx = gg.GPX()
    gpx.creator = "strapnav"
    gpx.name = Path(log.meta.get("path", "log")).name
    gpx.nsmap["strapnav"] = GPX_NS
    counts = []
    for tr in tracks(sol, log):
        trk = gg.GPXTrack(name=tr.name, description=tr.description or None)
        seg = gg.GPXTrackSegment()
        for i in range(len(tr)):
            t = None
            if off is not None:
                t = datetime.fromtimestamp((int(tr.t_us[i]) + off) * 1e-6, tz=UTC)
            # 1e-9 deg is 0.1 mm, 1 mm in height: far below any σ
            pt = gg.GPXTrackPoint(round(float(tr.lat_deg[i]), 9), round(float(tr.lon_deg[i]), 9),
                                  elevation=round(float(tr.alt_m[i]), 3) if math.isfinite(tr.alt_m[i]) else None,
                                  time=t)
            ext = ET.Element(f"{{{GPX_NS}}}boot_time_s")
            ext.text = f"{tr.t_us[i] * 1e-6:.6f}"
            pt.extensions.append(ext)
            if tr.sd_ned_m is not None:
                for name, v in zip(("north_sd_m", "east_sd_m", "down_sd_m"), tr.sd_ned_m[i], strict=True):
                    e = ET.Element(f"{{{GPX_NS}}}{name}")
                    e.text = f"{v:.3f}"
                    pt.extensions.append(e)
            seg.points.append(pt)
        trk.segments.append(seg)
        gpx.tracks.append(trk)
        counts.append((tr.name, len(tr)))
    try:
        p.write_text(gpx.to_xml(version="1.1"), encoding="utf-8")
    except OSError as exc:
        raise InputError(f"{p}: cannot write GPX ({exc.strerror})") from None
    return counts


# ------------------------------------------------------------------------- KML
_COLOURS = {"strapnav": "ff0000ff", "GPS": "ff00ff00"}  # aabbggrr: red, green; onboard blue


def write_kml(path: str | Path, sol: Any, log: Any = None) -> list[tuple[str, int]]:
    """Write the three tracks as KML 2.2 LineStrings; returns [(track name, points)]."""
    log = _log(sol, log)
    p = Path(path)
    _check_target(p, log)
    ET.register_namespace("", KML_NS)
    k = f"{{{KML_NS}}}"
    root = ET.Element(f"{k}kml")
    doc = ET.SubElement(root, f"{k}Document")
    ET.SubElement(doc, f"{k}name").text = Path(log.meta.get("path", "log")).name
    ET.SubElement(doc, f"{k}description").text = (
        "strapnav fused track, GPS fixes and the onboard estimate; altitudes as in the log "
        f"({log.meta.get('gps_alt_ref', log.gps.alt_ref)})")
    counts = []
    off = _utc(log)
    for tr in tracks(sol, log):
        colour = _COLOURS.get(tr.name, "ffff0000")
        sid = "style_" + "".join(c if c.isalnum() else "_" for c in tr.name)
        st = ET.SubElement(doc, f"{k}Style", id=sid)
        ls = ET.SubElement(st, f"{k}LineStyle")
        ET.SubElement(ls, f"{k}color").text = colour
        ET.SubElement(ls, f"{k}width").text = "3" if tr.name == "strapnav" else "2"
        pm = ET.SubElement(doc, f"{k}Placemark")
        ET.SubElement(pm, f"{k}name").text = tr.name
        t0, t1 = (tr.t_us[0] * 1e-6, tr.t_us[-1] * 1e-6) if len(tr) else (0.0, 0.0)
        ET.SubElement(pm, f"{k}description").text = (
            f"{tr.description}; boot clock {t0:.2f} .. {t1:.2f} s, {len(tr)} points")
        if off is not None and len(tr):
            span = ET.SubElement(pm, f"{k}TimeSpan")
            ET.SubElement(span, f"{k}begin").text = _iso(int(tr.t_us[0]) + off)
            ET.SubElement(span, f"{k}end").text = _iso(int(tr.t_us[-1]) + off)
        ET.SubElement(pm, f"{k}styleUrl").text = f"#{sid}"
        if tr.sd_ned_m is not None and len(tr):
            ed = ET.SubElement(pm, f"{k}ExtendedData")
            h = np.hypot(tr.sd_ned_m[:, 0], tr.sd_ned_m[:, 1])
            for name, v in (("horizontal_sd_median_m", np.median(h)), ("horizontal_sd_max_m", h.max()),
                            ("vertical_sd_median_m", np.median(tr.sd_ned_m[:, 2])),
                            ("vertical_sd_max_m", tr.sd_ned_m[:, 2].max())):
                d = ET.SubElement(ed, f"{k}Data", name=name)
                ET.SubElement(d, f"{k}value").text = f"{v:.3f}"
        ls_el = ET.SubElement(pm, f"{k}LineString")
        ET.SubElement(ls_el, f"{k}altitudeMode").text = "absolute"
        ET.SubElement(ls_el, f"{k}coordinates").text = " ".join(
            f"{lo:.8f},{la:.8f},{al:.3f}" for la, lo, al in zip(tr.lat_deg, tr.lon_deg, tr.alt_m, strict=True))
        counts.append((tr.name, len(tr)))
    tree = ET.ElementTree(root)
    ET.indent(tree, space=" ")
    try:
        tree.write(p, encoding="utf-8", xml_declaration=True)
    except OSError as exc:
        raise InputError(f"{p}: cannot write KML ({exc.strerror})") from None
    return counts


def _iso(unix_us: int) -> str:
    return datetime.fromtimestamp(unix_us * 1e-6, tz=UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


# ---------------------------------------------------------------------- Parquet
def run_metadata(sol: Any, log: Any = None) -> dict[str, Any]:
    """What a file needs to say where it came from: log, format, parameters, version."""
    from . import __version__
    from .api import utc_offset_us

    log = log if log is not None else sol.meta.get("log")
    params = sol.meta.get("params")
    meta = log.meta if log is not None else {}
    off = utc_offset_us(meta) if log is not None else None
    return {
        "strapnav_version": __version__,
        "log": str(meta.get("path", "")),
        "format": meta.get("format", ""),
        "vehicle": str(meta.get("vehicle_type") or meta.get("firmware") or ""),
        "engine": sol.meta.get("engine", ""),
        "smoothed": bool(sol.meta.get("smoothed", False)),
        "rate_hz": sol.meta.get("rate_hz"),
        "origin_lat_deg": math.degrees(float(sol.origin_llh[0])),
        "origin_lon_deg": math.degrees(float(sol.origin_llh[1])),
        "origin_alt_m": float(sol.origin_llh[2]),
        "utc_source": off[1] if off else None,
        "utc_minus_boot_us": off[0] if off else None,
        "params": params.to_dict() if params is not None else None,
    }


def write_parquet(path: str | Path, sol: Any, log: Any = None) -> int:
    """The solution as Parquet (CSV contract columns + ``time_utc``), with the run's
    metadata under the schema metadata key ``strapnav``. Returns the rows written."""
    from .api import require, solution_frame

    require("pyarrow", "Parquet output")
    import pyarrow as pa
    import pyarrow.parquet as pq

    p = Path(path)
    if log is not None and sol.meta.get("log") is None:
        sol.meta["log"] = log
    if sol.meta.get("log") is not None:
        _check_target(p, sol.meta["log"])
    df = solution_frame(sol).reset_index()
    table = pa.Table.from_pandas(df, preserve_index=False)
    md = dict(table.schema.metadata or {})
    md[b"strapnav"] = json.dumps(run_metadata(sol, log), default=str).encode()
    table = table.replace_schema_metadata(md)
    try:
        pq.write_table(table, p)
    except OSError as exc:
        raise InputError(f"{p}: cannot write Parquet ({exc.strerror or exc})") from None
    return len(df)


def read_parquet_metadata(path: str | Path) -> dict[str, Any]:
    """The ``strapnav`` metadata of a Parquet file written by :func:`write_parquet`."""
    import pyarrow.parquet as pq

    md = pq.read_schema(path).metadata or {}
    return json.loads(md.get(b"strapnav", b"{}"))
