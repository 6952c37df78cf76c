"""PNG plots of a navigation solution and of its differences to the onboard estimate.

matplotlib is imported lazily inside the functions (the CLI only pays for it when
``--plot`` is given) and is used without ``pyplot``: figures are drawn on an Agg
canvas, so no global backend state is touched and no display is needed.

Angles arrive in radians (SI inside) and are drawn in degrees (user-facing edge,
SPEC §1); times are seconds on the log's boot clock (SPEC §2).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .ekf.state import E_ATT, E_POS, E_VEL
from .errors import InputError

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = ["plot_solution", "plot_compare", "MAX_PLOT_POINTS"]

#: Longer series are decimated (every k-th sample) to at most this many points per line.
MAX_PLOT_POINTS: int = 20_000

_DPI = 100
_AXIS_COLORS = ("tab:blue", "tab:orange", "tab:green")
_REF_STYLES = ("--", ":", "-.")
_REF_COLORS = ("tab:red", "tab:purple", "tab:brown", "tab:gray")

ReferenceTrack = tuple[ArrayLike, ArrayLike | None, ArrayLike | None, ArrayLike | None]


# --- helpers -----------------------------------------------------------------------------


def _new_figure(width_in: float, height_in: float) -> Figure:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    # fixed margins (the gridspecs below), not layout="constrained": that engine measures
    # every text's extent before the real draw and took 40 % of a solution plot's time
    fig = Figure(figsize=(width_in, height_in), dpi=_DPI)
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: str | Path) -> None:
    path = Path(path)
    try:
        fig.savefig(path, dpi=_DPI, format="png")
    except OSError as exc:
        reason = exc.strerror or str(exc)
        raise InputError(f"{path}: cannot write plot: {reason}") from None


def _vec(a: ArrayLike, n: int, name: str) -> NDArray[np.float64]:
    arr = np.asarray(a, dtype=np.float64)
    if arr.shape != (n,):
        raise ValueError(f"{name}: expected shape ({n},), got {arr.shape}")
    return arr


def _mat(a: ArrayLike, n: int, cols: int, name: str) -> NDArray[np.float64]:
    arr = np.asarray(a, dtype=np.float64)
    if arr.shape != (n, cols):
        raise ValueError(f"{name}: expected shape ({n}, {cols}), got {arr.shape}")
    return arr


def _stride(n: int) -> int:
    return max(1, math.ceil(n / MAX_PLOT_POINTS))


def _decimate(*arrays: NDArray[np.float64]) -> tuple[NDArray[np.float64], ...]:
    k = _stride(len(arrays[0]))
    return tuple(a[::k] for a in arrays)


def _break_wraps(deg: NDArray[np.float64], jump: float = 180.0) -> NDArray[np.float64]:
    """Insert NaN where a wrapped angle jumps by more than ``jump`` degrees."""
    out = deg.copy()
    if out.size > 1:
        big = np.abs(np.diff(out)) > jump
        out[1:][big] = np.nan
    return out


def _wrap_deg(deg: NDArray[np.float64]) -> NDArray[np.float64]:
    """Wrap degrees to (-180, 180]."""
    w = 180.0 - np.mod(180.0 - deg, 360.0)
    return w + np.where(w <= -180.0, 360.0, 0.0)


def _finite_positive(a: NDArray[np.float64]) -> bool:
    good = a[np.isfinite(a)]
    return good.size > 0 and bool(np.all(good > 0.0))


def _sigma_axes(
    ax: Axes,
    t: NDArray[np.float64],
    sd: NDArray[np.float64],
    labels: tuple[str, ...],
    title: str,
    unit: str,
) -> None:
    td, sdd = t[:: _stride(len(t))], sd[:: _stride(len(t))]
    for i, lab in enumerate(labels):
        ax.plot(td, sdd[:, i], color=_AXIS_COLORS[i], lw=1.0, label=lab)
    if _finite_positive(sdd):
        ax.set_yscale("log")
    ax.set_title(title)
    ax.set_xlabel("time [s]")
    ax.set_ylabel(f"1-sigma [{unit}]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="upper right", fontsize="small")


def _reference_items(
    reference: Mapping[str, ReferenceTrack] | None,
) -> list[tuple[str, NDArray[np.float64], Any, Any, Any, str, str]]:
    items = []
    for j, (name, entry) in enumerate((reference or {}).items()):
        if len(entry) != 4:
            raise ValueError(f"reference {name!r}: expected (t_s, ned, vel_ned, euler)")
        t_r = np.asarray(entry[0], dtype=np.float64).reshape(-1)
        m = t_r.shape[0]
        parts = [None if x is None else _mat(x, m, 3, f"reference {name!r}") for x in entry[1:]]
        k = _stride(m)
        t_r = t_r[::k]
        parts = [None if p is None else p[::k] for p in parts]
        items.append(
            (
                name,
                t_r,
                parts[0],
                parts[1],
                parts[2],
                _REF_COLORS[j % len(_REF_COLORS)],
                _REF_STYLES[j % len(_REF_STYLES)],
            )
        )
    return items


# --- public API --------------------------------------------------------------------------


def plot_solution(
    path: str | Path,
    t_s: ArrayLike,
    ned: ArrayLike,
    llh: ArrayLike,
    vel_ned: ArrayLike,
    euler: ArrayLike,
    sd: ArrayLike,
    gps_ned: tuple[ArrayLike, ArrayLike] | None = None,
    reference: Mapping[str, ReferenceTrack] | None = None,
    title: str = "",
) -> None:
    """Draw the navigation solution on one page and save it as a PNG at ``path``.

    Parameters
    ----------
    t_s : (n,) time, seconds on the log's boot clock.
    ned : (n, 3) takeoff-origin NED position [m] (eq. 2.23).
    llh : (n, 3) geodetic ``[lat, lon, h]`` [rad, rad, m]; the first row is shown in the
        subtitle as the track's start.
    vel_ned : (n, 3) NED velocity [m/s].
    euler : (n, 3) ``[roll, pitch, yaw]`` [rad] (Z-Y-X, eq. 2.35).
    sd : (n, 15) 1-sigma of the filter error state, in the order
        ``[dN, dE, dD (m), dvN, dvE, dvD (m/s), droll, dpitch, dyaw (rad),
        accel bias x3 (m/s^2), gyro bias x3 (rad/s)]``. Only the first nine are drawn.
    gps_ned : optional ``(t_s (m,), ned (m, 3))`` GPS fixes in the same NED frame.
    reference : optional ``{name: (t_s, ned, vel_ned, euler)}`` of another estimate
        (e.g. the autopilot's own EKF) to overlay; ``ned``, ``vel_ned`` or ``euler``
        may be ``None`` when that estimate lacks them.
    title : figure title.

    Panels: track (east vs north, with GPS fixes and references), altitude (-down) with
    a +-3-sigma band, NED velocity, roll/pitch/yaw in degrees, and the 1-sigma of
    position, velocity and attitude. Raises :class:`strapnav.errors.InputError` when
    the file cannot be written and ``ValueError`` on inconsistent array shapes.
    """
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    n = t.shape[0]
    if n == 0:
        raise ValueError("plot_solution: empty solution")
    ned_a = _mat(ned, n, 3, "ned")
    llh_a = _mat(llh, n, 3, "llh")
    vel_a = _mat(vel_ned, n, 3, "vel_ned")
    eul_a = _mat(euler, n, 3, "euler")
    sd_a = np.asarray(sd, dtype=np.float64)
    if sd_a.ndim != 2 or sd_a.shape[0] != n or sd_a.shape[1] < 9:
        raise ValueError(f"sd: expected shape ({n}, 15), got {sd_a.shape}")
    gps_t = gps_p = None
    if gps_ned is not None:
        gps_t = np.asarray(gps_ned[0], dtype=np.float64).reshape(-1)
        gps_p = _mat(gps_ned[1], gps_t.shape[0], 3, "gps_ned")
    refs = _reference_items(reference)

    td, nd, vd, ed, sdd = _decimate(t, ned_a, vel_a, eul_a, sd_a)
    eul_deg = np.rad2deg(ed)

    fig = _new_figure(15.0, 15.0)
    gs = fig.add_gridspec(4, 3, left=0.055, right=0.99, bottom=0.04, top=0.942, wspace=0.2, hspace=0.3)
    ax_track = fig.add_subplot(gs[0:2, 0])
    ax_alt = fig.add_subplot(gs[0, 1:])
    ax_vel = fig.add_subplot(gs[1, 1:], sharex=ax_alt)
    ax_att = [fig.add_subplot(gs[2, i], sharex=ax_alt) for i in range(3)]
    ax_sd = [fig.add_subplot(gs[3, i], sharex=ax_alt) for i in range(3)]

    lat0, lon0, h0 = llh_a[0]
    sub = (
        f"start {abs(math.degrees(lat0)):.6f}\N{DEGREE SIGN}{'N' if lat0 >= 0 else 'S'} "
        f"{abs(math.degrees(lon0)):.6f}\N{DEGREE SIGN}{'E' if lon0 >= 0 else 'W'}, "
        f"h {h0:.1f} m; {n} epochs, {t[0]:.1f}-{t[-1]:.1f} s"
    )
    fig.suptitle(f"{title}\n{sub}" if title else sub)

    # Track: east on x, north on y, equal scale.
    if gps_p is not None and gps_p.shape[0]:
        k = _stride(gps_p.shape[0])
        ax_track.plot(gps_p[::k, 1], gps_p[::k, 0], ".", color="0.55", ms=3, label="GPS fixes")
    for name, _t_r, n_r, _v_r, _e_r, col, ls in refs:
        if n_r is not None:
            ax_track.plot(n_r[:, 1], n_r[:, 0], ls, color=col, lw=1.2, label=name)
    ax_track.plot(nd[:, 1], nd[:, 0], "-", color="tab:blue", lw=1.4, label="strapnav")
    ax_track.plot(ned_a[0, 1], ned_a[0, 0], "^", color="tab:green", ms=9, label="start")
    ax_track.plot(ned_a[-1, 1], ned_a[-1, 0], "s", color="black", ms=7, label="end")
    ax_track.set_aspect("equal", adjustable="datalim")
    ax_track.set_xlabel("east [m]")
    ax_track.set_ylabel("north [m]")
    ax_track.set_title("track (takeoff-origin NED)")
    ax_track.grid(True, alpha=0.3)
    ax_track.legend(loc="best", fontsize="small")

    # Altitude above the takeoff point with +-3 sigma band.
    up = -nd[:, 2]
    band = 3.0 * sdd[:, 2]
    ax_alt.fill_between(
        td,
        up - band,
        up + band,
        color="tab:blue",
        alpha=0.2,
        lw=0,
        label="\N{PLUS-MINUS SIGN}3\N{GREEK SMALL LETTER SIGMA}",
    )
    if gps_p is not None and gps_t is not None and gps_p.shape[0]:
        k = _stride(gps_p.shape[0])
        ax_alt.plot(gps_t[::k], -gps_p[::k, 2], ".", color="0.55", ms=3, label="GPS")
    for name, t_r, n_r, _v_r, _e_r, col, ls in refs:
        if n_r is not None:
            ax_alt.plot(t_r, -n_r[:, 2], ls, color=col, lw=1.2, label=name)
    ax_alt.plot(td, up, "-", color="tab:blue", lw=1.2, label="strapnav")
    # Keep the heights readable when the early sigma is huge: the band may reach at
    # most half the data span beyond the plotted heights.
    lo, hi = float(np.nanmin(up)), float(np.nanmax(up))
    if gps_p is not None and gps_p.shape[0] and np.isfinite(gps_p[:, 2]).any():
        lo = min(lo, float(np.nanmin(-gps_p[:, 2])))
        hi = max(hi, float(np.nanmax(-gps_p[:, 2])))
    span = max(hi - lo, 1.0)
    band_lo = float(np.nanmin(up - band)) if np.isfinite(band).any() else lo
    band_hi = float(np.nanmax(up + band)) if np.isfinite(band).any() else hi
    ax_alt.set_ylim(
        max(band_lo, lo - 0.5 * span) - 0.02 * span, min(band_hi, hi + 0.5 * span) + 0.02 * span
    )
    ax_alt.set_title("height above takeoff point (-down)")
    ax_alt.set_ylabel("up [m]")
    ax_alt.grid(True, alpha=0.3)
    ax_alt.legend(loc="best", fontsize="small", ncol=2)

    # Velocity.
    for i, lab in enumerate(("v north", "v east", "v down")):
        ax_vel.plot(td, vd[:, i], "-", color=_AXIS_COLORS[i], lw=1.1, label=lab)
    for name, t_r, _n_r, v_r, _e_r, _col, ls in refs:
        if v_r is not None:
            for i in range(3):
                ax_vel.plot(
                    t_r,
                    v_r[:, i],
                    ls,
                    color=_AXIS_COLORS[i],
                    lw=1.0,
                    alpha=0.8,
                    label=f"{name}" if i == 0 else None,
                )
    ax_vel.set_title("NED velocity")
    ax_vel.set_ylabel("velocity [m/s]")
    ax_vel.set_xlabel("time [s]")
    ax_vel.grid(True, alpha=0.3)
    ax_vel.legend(loc="best", fontsize="small", ncol=2)

    # Attitude in degrees.
    for i, (ax, lab) in enumerate(zip(ax_att, ("roll", "pitch", "yaw"), strict=True)):
        for name, t_r, _n_r, _v_r, e_r, col, ls in refs:
            if e_r is not None:
                y = np.rad2deg(e_r[:, i])
                if i != 1:
                    y = _break_wraps(_wrap_deg(y))
                ax.plot(t_r, y, ls, color=col, lw=1.1, label=name)
        y = eul_deg[:, i] if i == 1 else _break_wraps(_wrap_deg(eul_deg[:, i]))
        ax.plot(td, y, "-", color="tab:blue", lw=1.1, label="strapnav")
        ax.set_title(lab)
        ax.set_ylabel(f"{lab} [deg]")
        ax.set_xlabel("time [s]")
        ax.grid(True, alpha=0.3)
        if refs:
            ax.legend(loc="best", fontsize="small")
    ax_att[2].set_ylim(-185.0, 185.0)
    ax_att[2].set_yticks(np.arange(-180, 181, 90))

    # 1-sigma of the error state.
    _sigma_axes(ax_sd[0], t, sd_a[:, E_POS], ("north", "east", "down"), "position 1-sigma", "m")
    _sigma_axes(
        ax_sd[1], t, sd_a[:, E_VEL], ("v north", "v east", "v down"), "velocity 1-sigma", "m/s"
    )
    _sigma_axes(
        ax_sd[2], t, np.rad2deg(sd_a[:, E_ATT]), ("roll", "pitch", "yaw"), "attitude 1-sigma", "deg"
    )

    _save(fig, path)


_GROUPS: tuple[tuple[str, str, str], ...] = (
    ("_m", "position difference", "m"),
    ("_mps", "velocity difference", "m/s"),
    ("_deg", "attitude difference", "deg"),
)


def _window_ylim(ys: Sequence[np.ndarray], in_win: np.ndarray) -> tuple[tuple[float, float] | None, float]:
    """The y-limits of a comparison panel: the range of the differences inside the
    statistics' window (and 0), padded by 8 %, when those outside it (a crash, the
    alignment before the window) would otherwise stretch the axis past twice that range
    and flatten what the statistics cover. Returns (limits or None when everything
    fits, the value off the axis that is largest in magnitude, or NaN)."""
    every = [y[np.isfinite(y)] for y in ys]
    inside = [y[np.isfinite(y) & in_win] for y in ys]
    if not any(v.size for v in inside):
        return None, math.nan
    allv, winv = np.concatenate(every), np.concatenate(inside)
    lo, hi = min(float(winv.min()), 0.0), max(float(winv.max()), 0.0)
    span = hi - lo
    if span <= 0.0:
        span = max(abs(lo), abs(hi), 1e-9)
    if max(float(allv.max()), 0.0) - min(float(allv.min()), 0.0) <= 2.0 * span:
        return None, math.nan
    lim = (lo - 0.08 * span, hi + 0.08 * span)
    off = allv[(allv < lim[0]) | (allv > lim[1])]
    return lim, float(off[np.argmax(np.abs(off))])


def plot_compare(
    path: str | Path,
    t_s: ArrayLike,
    diffs: Mapping[str, ArrayLike],
    title: str = "",
    window: tuple[float, float] | None = None,
) -> list[str]:
    """Plot differences strapnav - onboard estimate over time and save a PNG at ``path``.

    ``diffs`` maps a column name to an ``(n,)`` array on the times ``t_s`` (NaN where
    the onboard estimate is missing). Names are grouped into panels by their unit
    suffix: ``*_m`` (e.g. ``north_m``), ``*_mps`` (``vn_mps``) and ``*_deg``
    (``roll_deg``); any other name gets a panel of its own. ``*_deg`` differences are
    wrapped to (-180, 180] deg before drawing. Each legend entry shows the RMS and the
    largest absolute difference over ``window`` (``(t0, t1)`` s; default: all times), the
    statistics ``--compare`` prints; outside it the plot is shaded, and where the
    differences there would flatten the window's (a crash), the axis is scaled to the
    window and says how far off scale they go (:func:`_window_ylim`). Returns the
    legend labels.
    """
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    n = t.shape[0]
    if not diffs:
        raise ValueError("plot_compare: no differences given")
    series = {k: _vec(v, n, k) for k, v in diffs.items()}

    panels: list[tuple[str, str, list[str]]] = []
    used: set[str] = set()
    for suffix, ptitle, unit in _GROUPS:
        keys = [k for k in series if k.endswith(suffix)]
        if keys:
            panels.append((ptitle, unit, keys))
            used.update(keys)
    for k in series:
        if k not in used:
            panels.append((k, "", [k]))

    height_in = 3.2 * len(panels) + 0.8
    fig = _new_figure(12.0, height_in)
    # margins in inches: 0.75 above (the title), 0.55 below (the time axis), 0.5 between
    gap = 0.5 / ((height_in - 1.3 - 0.5 * (len(panels) - 1)) / len(panels))
    axes = fig.subplots(len(panels), 1, sharex=True, squeeze=False,
                        gridspec_kw={"left": 0.075, "right": 0.985, "top": 1 - 0.75 / height_in,
                                     "bottom": 0.55 / height_in, "hspace": gap})[:, 0]
    k_str = _stride(n)
    td = t[::k_str]
    in_win = np.ones(n, dtype=bool) if window is None else (t >= window[0]) & (t <= window[1])
    labels: list[str] = []
    for ax, (ptitle, unit, keys) in zip(axes, panels, strict=True):
        drawn: list[np.ndarray] = []
        for j, key in enumerate(keys):
            y = series[key]
            if key.endswith("_deg"):
                y = _wrap_deg(y)
            drawn.append(y)
            good = np.isfinite(y) & in_win
            if good.any():
                rms = float(np.sqrt(np.mean(y[good] ** 2)))
                peak = float(np.max(np.abs(y[good])))
                lab = f"{key}  (rms {rms:.3f}, max abs {peak:.3f})"
            else:
                lab = f"{key}  (no data)"
            yd = y[::k_str]
            if key.endswith("_deg"):
                yd = _break_wraps(yd)
            ax.plot(td, yd, "-", lw=1.0, color=f"C{j % 10}", label=lab)
            labels.append(lab)
        if window is not None and n:
            for a, b in ((t[0], window[0]), (window[1], t[-1])):
                if b > a:
                    ax.axvspan(a, b, color="0.85", zorder=0)
            lim, off = _window_ylim(drawn, in_win)
            if lim is not None:
                ax.set_ylim(*lim)
                ax.text(0.005, 0.02, f"off scale outside the window: up to {off:+.3g}{' ' + unit if unit else ''}",
                        transform=ax.transAxes, fontsize="small", color="0.35", ha="left", va="bottom")
        ax.axhline(0.0, color="black", lw=0.6)
        ax.set_title(ptitle)
        ax.set_ylabel(f"strapnav - onboard [{unit}]" if unit else "strapnav - onboard")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize="small")
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(title or "strapnav minus onboard estimate")
    _save(fig, path)
    return labels
