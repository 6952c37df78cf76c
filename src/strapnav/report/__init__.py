"""``strapnav report``: one self-contained, offline HTML file per run.

The page embeds plotly.js (no CDN, no network: it works from a USB stick) and draws
interactive figures (zoom, pan, hover, legend toggles):

* the run summary, the comparison with the onboard estimate, and the notes ``info``
  prints (sensor rates, gaps, boot clock, low IMU rate);
* the track in local NED metres: strapnav, GPS fixes, onboard estimate;
* position, velocity and attitude over time with the ±3σ band and the onboard estimate;
* innovations (with ±3√S) and NIS per aiding source, the χ² gate, rejected updates and
  position/velocity resets;
* the parameters the filter ran with (TOML).

Long series are decimated to :data:`MAX_POINTS` per trace so a report stays a few MB
(plotly.js itself is ~4.8 MB). Needs plotly (``pip install "strapnav[report]"``).
"""

from __future__ import annotations

import html
import math
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError

#: longest series drawn per trace (every k-th sample beyond that)
MAX_POINTS = 3000

_BLUE, _GREEN, _RED, _GREY, _ORANGE = "#1f77b4", "#2ca02c", "#d62728", "#7f7f7f", "#ff7f0e"


def _dec(n: int, limit: int = MAX_POINTS) -> slice:
    return slice(None, None, max(1, math.ceil(n / limit)))


def _onboard(log: Any, sol: Any) -> dict[str, tuple[str, np.ndarray, np.ndarray]]:
    """channel group -> (source name, t_s, (n, 3) values): onboard NED position [m],
    velocity [m/s], attitude [deg], picked as in ``--compare``."""
    from ..compare import LAST, PRIORITY
    from ..earth import geodetic_to_ned

    refs = log.reference or {}
    names = ([n for n in PRIORITY if n in refs] + sorted(n for n in refs if n not in PRIORITY and n not in LAST)
             + [n for n in LAST if n in refs])
    out: dict[str, tuple[str, np.ndarray, np.ndarray]] = {}
    prefer_att = "ATT" if (log.meta.get("params") or {}).get("AHRS_EKF_USE", 1.0) == 0.0 else None
    for group in ("pos", "vel", "att"):
        order = names if not (group == "att" and prefer_att in refs) else [prefer_att] + names
        for name in order:
            r = refs[name]
            col = {"pos": r.lat, "vel": r.vel_ned[:, 0], "att": r.euler[:, 0]}[group]
            if len(r) < 2 or np.isfinite(col).mean() <= 0.5:
                continue
            t = r.t_us * 1e-6
            if group == "pos":
                v = geodetic_to_ned(np.column_stack([r.lat, r.lon, r.alt_m]), sol.origin_llh)
            elif group == "vel":
                v = r.vel_ned
            else:
                v = np.degrees(r.euler.copy())
                v[np.all(r.euler == 0.0, axis=1)] = np.nan
            out[group] = (name, t, v)
            break
    return out


def _f32(fig: Any) -> Any:
    """Send the data as float32 (plotly base64-encodes typed arrays): half the bytes,
    still 1e-7 relative, far finer than a screen pixel."""
    for tr in fig.data:
        for key in ("x", "y"):
            v = getattr(tr, key, None)
            if isinstance(v, np.ndarray) and v.dtype == np.float64:
                setattr(tr, key, v.astype(np.float32))
    return fig


def _figure_html(fig: Any, div_id: str) -> str:
    _f32(fig)
    return fig.to_html(full_html=False, include_plotlyjs=False, div_id=div_id,
                       config={"displaylogo": False, "responsive": True})


def _track_figure(sol: Any, log: Any, onboard: dict) -> Any:
    import plotly.graph_objects as go

    from ..earth import geodetic_to_ned

    fig = go.Figure()
    ned = sol.ned
    s = _dec(len(sol))
    good = log.gps.good(sol.meta["params"].gps.min_fix if sol.meta.get("params") else 3)
    g = log.gps.select(good)
    if len(g):
        gn = geodetic_to_ned(g.llh, sol.origin_llh)
        sg = _dec(len(g))
        fig.add_trace(go.Scatter(x=gn[sg, 1], y=gn[sg, 0], mode="markers", name="GPS fixes",
                                   marker={"size": 4, "color": _GREEN}))
    if "pos" in onboard:
        name, _, v = onboard["pos"]
        so = _dec(v.shape[0])
        fig.add_trace(go.Scatter(x=v[so, 1], y=v[so, 0], mode="lines", name=f"onboard ({name})",
                                   line={"color": _ORANGE, "dash": "dash"}))
    fig.add_trace(go.Scatter(x=ned[s, 1], y=ned[s, 0], mode="lines", name="strapnav",
                               line={"color": _BLUE, "width": 2}))
    fig.update_layout(title="Track (local NED, origin at the first accepted GPS fix)",
                      xaxis_title="east [m]", yaxis_title="north [m]", height=620,
                      yaxis={"scaleanchor": "x", "scaleratio": 1}, legend={"orientation": "h"})
    return fig


def _states_figure(sol: Any, log: Any, onboard: dict) -> Any:
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    from ..compare import vehicle_attitude
    from ..ekf.state import ATT, E_ATT, E_POS, E_VEL, VEL

    t = sol.t_us * 1e-6
    s = _dec(len(sol))
    ts = t[s]
    att = vehicle_attitude(sol.x[:, ATT], log.meta.get("params") or {})
    groups = [
        ("pos", "position", sol.ned, sol.sd[:, E_POS], ("north [m]", "east [m]", "down [m]"), 1.0),
        ("vel", "velocity", sol.x[:, VEL], sol.sd[:, E_VEL], ("vN [m/s]", "vE [m/s]", "vD [m/s]"), 1.0),
        ("att", "attitude", np.degrees(att), np.degrees(sol.sd[:, E_ATT]), ("roll [°]", "pitch [°]", "yaw [°]"), 1.0),
    ]
    titles = [lab for g in groups for lab in g[4]]
    fig = make_subplots(rows=3, cols=3, shared_xaxes=True, subplot_titles=titles,
                        vertical_spacing=0.07, horizontal_spacing=0.06)
    for c, (key, group, val, sd, _, _) in enumerate(groups, start=1):
        ob = onboard.get(key)
        for r in range(3):
            v, e = val[s, r], 3.0 * sd[s, r]
            yaw = key == "att" and r == 2
            if yaw:  # unwrapped, so a turn through north is not a jump of 360 degrees
                v = np.degrees(np.unwrap(np.radians(v)))
            first = (c == 1 and r == 0)
            fig.add_trace(go.Scatter(x=np.concatenate([ts, ts[::-1]]), y=np.concatenate([v + e, (v - e)[::-1]]),
                                     fill="toself", fillcolor="rgba(31,119,180,0.18)", line={"width": 0},
                                     hoverinfo="skip", name="±3σ", legendgroup="sd", showlegend=first),
                          row=r + 1, col=c)
            fig.add_trace(go.Scatter(x=ts, y=v, mode="lines", line={"color": _BLUE, "width": 1.2},
                                       name="strapnav", legendgroup="sn", showlegend=first),
                          row=r + 1, col=c)
            if ob is not None:
                name, to, vo = ob
                so = _dec(to.shape[0])
                yo = vo[so, r]
                if yaw:  # onboard yaw on the same turn as strapnav's at that time
                    near = np.interp(to[so], ts, v)
                    yo = near + (yo - near + 180.0) % 360.0 - 180.0
                fig.add_trace(go.Scatter(x=to[so], y=yo, mode="lines",
                                           line={"color": _ORANGE, "width": 1, "dash": "dash"},
                                           name=f"onboard {group} ({name})", legendgroup=f"ob{key}",
                                           showlegend=(r == 0)), row=r + 1, col=c)
    _mark_resets(fig, sol, 9)
    for col in range(1, 4):
        fig.update_xaxes(title_text="boot time [s]", row=3, col=col)
    fig.update_layout(title="Position, velocity and attitude (±3σ band; onboard dashed; resets dotted red)",
                      height=900, legend={"orientation": "h", "y": -0.08})
    return fig


def _reset_times(sol: Any, limit: int = 60) -> list[float]:
    from ..ekf.state import FLAG_RESET

    t = sol.t_us[(sol.flags & FLAG_RESET) != 0] * 1e-6
    out = sorted(set(np.round(t, 3).tolist()) | set(sol.meta.get("reinit_s") or []))
    return out[:limit]


def _mark_resets(fig: Any, sol: Any, n_subplots: int) -> None:
    """A dotted red vertical line at every reset, in each subplot (make_subplots names
    the axes x, x2, ... row by row). One layout update: add_vline per line is slow."""
    shapes = []
    for x in _reset_times(sol):
        for k in range(1, n_subplots + 1):
            ax = "" if k == 1 else str(k)
            shapes.append({"type": "line", "xref": f"x{ax}", "yref": f"y{ax} domain", "x0": x, "x1": x,
                           "y0": 0, "y1": 1, "line": {"color": _RED, "width": 1, "dash": "dot"}})
    if shapes:
        fig.update_layout(shapes=shapes)


def _innovation_figure(sol: Any) -> Any | None:
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    from ..api import innovation_frames

    frames = innovation_frames(sol)
    if not frames:
        return None
    srcs = list(frames)
    titles = []
    for name in srcs:
        titles += [f"{name}: innovation (±3√S)", f"{name}: NIS (gate dashed, rejects ×)"]
    fig = make_subplots(rows=len(srcs), cols=2, shared_xaxes=True, subplot_titles=titles,
                        vertical_spacing=0.25 / max(len(srcs), 1), horizontal_spacing=0.06)
    colours = (_BLUE, _ORANGE, _GREEN)
    shown_rej = False
    for r, name in enumerate(srcs, start=1):
        df = frames[name]
        t = df.index.to_numpy()
        s = _dec(t.shape[0])
        comps = [c for c in df.columns if c.startswith("innov_")]
        for j, c in enumerate(comps):
            sdc = "sd_" + c[len("innov_"):]
            y, e = df[c].to_numpy()[s], 3.0 * df[sdc].to_numpy()[s]
            col = colours[j % 3]
            fig.add_trace(go.Scatter(x=t[s], y=y, mode="markers", marker={"size": 3, "color": col},
                                       name=f"{name} {c[len('innov_'):]}", showlegend=True), row=r, col=1)
            fig.add_trace(go.Scatter(x=t[s], y=e, mode="lines", line={"color": col, "width": 0.8, "dash": "dot"},
                                       hoverinfo="skip", showlegend=False), row=r, col=1)
            fig.add_trace(go.Scatter(x=t[s], y=-e, mode="lines", line={"color": col, "width": 0.8, "dash": "dot"},
                                       hoverinfo="skip", showlegend=False), row=r, col=1)
        acc = df["accepted"].to_numpy()
        nis = df["nis"].to_numpy()
        fig.add_trace(go.Scatter(x=t[s], y=nis[s], mode="markers", marker={"size": 3, "color": _BLUE},
                                   name=f"{name} NIS", showlegend=False), row=r, col=2)
        rej = np.flatnonzero(~acc)
        if rej.size:
            rs = rej[_dec(rej.size)]
            fig.add_trace(go.Scatter(x=t[rs], y=nis[rs], mode="markers",
                                       marker={"size": 7, "color": _RED, "symbol": "x"},
                                       name="rejected", legendgroup="rej", showlegend=not shown_rej),
                          row=r, col=2)
            shown_rej = True
        gate = df["gate"].to_numpy()
        if np.isfinite(gate).any() and t.size:
            gv = float(np.nanmax(gate[np.isfinite(gate)]))
            fig.add_trace(go.Scatter(x=[t[0], t[-1]], y=[gv, gv], mode="lines",
                                     line={"color": _RED, "dash": "dash", "width": 1},
                                     name=f"{name} gate {gv:.1f}", showlegend=False), row=r, col=2)
        fig.update_yaxes(type="log", row=r, col=2)
    _mark_resets(fig, sol, 2 * len(srcs))
    fig.update_xaxes(title_text="boot time [s]", row=len(srcs), col=1)
    fig.update_xaxes(title_text="boot time [s]", row=len(srcs), col=2)
    fig.update_layout(title="Innovations and NIS per aiding source (resets dotted red)",
                      height=260 * len(srcs) + 120, legend={"orientation": "h", "y": -0.05})
    return fig


def _summary_table(sol: Any) -> str:
    rows = []
    for name, st in sol.innovations.summary().items():
        ratio = st["mean_nis"] / st["dof"] if st["dof"] and math.isfinite(st["mean_nis"]) else float("nan")
        rows.append(f"<tr><td>{html.escape(name)}</td><td>{st['used']}</td><td>{st['accepted']}</td>"
                    f"<td>{st['rejected']}</td><td>{st['mean_nis']:.2f}</td><td>{st['dof']:.0f}</td>"
                    f"<td>{ratio:.2f}</td></tr>")
    return ("<table><tr><th>source</th><th>used</th><th>accepted</th><th>rejected</th><th>mean NIS</th>"
            "<th>dof</th><th>NIS/dof</th></tr>" + "".join(rows) + "</table>")


def build_report(sol: Any, log: Any = None) -> str:
    """The report page as one HTML string (plotly.js inlined)."""
    from .. import __version__
    from ..api import require, utc_offset_us
    from ..commands.info import describe
    from ..compare import compare_over_window, format_stats
    from ..output import summary_lines

    require("plotly", "the HTML report")
    import plotly.offline as po

    log = log if log is not None else sol.meta.get("log")
    if log is None:
        raise InputError("the solution does not carry its log: pass log=")
    if len(sol) < 2:
        raise InputError(f"{log.meta.get('path', 'log')}: fewer than 2 solution rows, nothing to report")
    onboard = _onboard(log, sol)
    name = Path(log.meta.get("path", "log")).name
    # the window of `replay --compare` and docs/compare.md: the start skipped, the end
    # before a violent event (a crash), with the reasons printed
    cmp, win = compare_over_window(sol, log)
    cmp_text = "\n".join(format_stats(cmp, win.notes)) if cmp is not None else "the log has no onboard estimate"
    off = utc_offset_us(log.meta)
    utc = ""
    if off is not None:
        t0 = datetime.fromtimestamp((int(sol.t_us[0]) + off[0]) * 1e-6, tz=UTC)
        utc = f"<p>first row at {t0:%Y-%m-%d %H:%M:%S} UTC (from {html.escape(off[1])})</p>"
    params = sol.meta.get("params")
    params_text = params.to_toml() if params is not None else "(defaults)"
    figs = [("track", _track_figure(sol, log, onboard)), ("states", _states_figure(sol, log, onboard))]
    inn = _innovation_figure(sol)
    if inn is not None:
        figs.append(("innovations", inn))
    body = "\n".join(f'<section class="fig">{_figure_html(f, f"strapnav-{k}")}</section>' for k, f in figs)
    esc = html.escape
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<title>strapnav report: {esc(name)}</title>
<style>
body {{ font-family: system-ui, sans-serif; margin: 1.5em auto; max-width: 1400px; color: #222; }}
pre {{ background: #f6f6f6; padding: .6em; overflow-x: auto; font-size: 12.5px; }}
table {{ border-collapse: collapse; margin: .5em 0; }} td, th {{ border: 1px solid #ccc; padding: 2px 8px; text-align: right; }}
th {{ background: #eee; }} td:first-child {{ text-align: left; }}
section.fig {{ margin: 1.2em 0; }} h2 {{ border-bottom: 1px solid #ddd; }}
</style>
<script type="text/javascript">{po.get_plotlyjs()}</script>
</head><body>
<h1>strapnav report: {esc(name)}</h1>
<p>{esc(str(log.meta.get('format', '')))} log, strapnav {esc(__version__)},
{'RTS-smoothed, ' if sol.meta.get('smoothed') else ''}{len(sol)} rows; times are the log's boot clock.</p>
{utc}
<h2>Run summary</h2>
<pre>{esc(chr(10).join(summary_lines(sol, log)))}</pre>
{_summary_table(sol)}
<h2>strapnav − onboard</h2>
<pre>{esc(cmp_text)}</pre>
<h2>Plots</h2>
{body}
<h2>Log notes (as <code>strapnav info</code> prints them)</h2>
<pre>{esc(chr(10).join(describe(log)))}</pre>
<h2>Parameters used</h2>
<pre>{esc(params_text)}</pre>
</body></html>
"""


def write_report(path: str | Path, sol: Any, log: Any = None) -> int:
    """Write the report; returns its size in bytes."""
    text = build_report(sol, log)
    p = Path(path)
    try:
        p.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise InputError(f"{p}: cannot write report ({exc.strerror})") from None
    return p.stat().st_size
