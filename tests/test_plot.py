"""Tests for ``strapnav.plot``: both plots write a PNG that reads back at the expected size."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from strapnav import earth
from strapnav.ekf.state import (
    E_ATT,
    E_BA,
    E_BG,
    E_POS,
    E_VEL,
)
from strapnav.errors import InputError
from strapnav.plot import _wrap_deg, plot_compare, plot_solution


def _flight(n: int = 1500) -> dict[str, np.ndarray]:
    """A 150 s circle of radius 80 m climbing to 30 m, with a yaw that wraps."""
    t = 1000.0 + np.arange(n) * 0.1
    w = 2 * np.pi / 60.0
    ang = w * (t - t[0])
    ned = np.stack(
        [80 * np.sin(ang), 80 * (1 - np.cos(ang)), -30 * (1 - np.exp(-(t - t[0]) / 20))], -1
    )
    vel = np.gradient(ned, t, axis=0)
    yaw = np.arctan2(vel[:, 1], vel[:, 0])
    euler = np.stack([np.full(n, 0.2), -0.05 + 0.02 * np.sin(ang), yaw], -1)
    origin = np.array([np.deg2rad(47.397742), np.deg2rad(8.545594), 488.0])
    llh = earth.ned_to_geodetic(ned, origin)
    sd = np.empty((n, 15))
    decay = 1.0 + 20.0 * np.exp(-(t - t[0]) / 10.0)
    sd[:, E_POS] = np.array([1.0, 1.0, 2.0]) * decay[:, None]
    sd[:, E_VEL] = np.array([0.1, 0.1, 0.2]) * decay[:, None]
    sd[:, E_ATT] = np.deg2rad([0.5, 0.5, 3.0]) * decay[:, None]
    sd[:, E_BA] = 0.05
    sd[:, E_BG] = 1e-3
    return {"t": t, "ned": ned, "llh": llh, "vel": vel, "euler": euler, "sd": sd}


def _read_png(path: Path) -> np.ndarray:
    import matplotlib.image as mpimg

    assert path.is_file() and path.stat().st_size > 10_000
    with path.open("rb") as fh:
        assert fh.read(8) == b"\x89PNG\r\n\x1a\n"
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[2] in (3, 4)
    # not a blank page: plenty of distinct pixel values
    rgb = img[..., :3] if img.dtype == np.uint8 else np.round(img[..., :3] * 255.0).astype(np.uint8)
    packed = (rgb[..., 0].astype(np.uint32) << 16) | (rgb[..., 1].astype(np.uint32) << 8) | rgb[..., 2]
    assert np.unique(packed).size > 50  # one integer per colour (np.unique on rows is slow)
    return img


def test_plot_solution_writes_png(tmp_path: Path) -> None:
    f = _flight()
    rng = np.random.default_rng(30)
    gps_t = f["t"][::10]
    gps = f["ned"][::10] + rng.normal(0, 1.5, (len(gps_t), 3))
    ref = {
        "EKF3": (f["t"][::4], f["ned"][::4] + 0.5, f["vel"][::4] * 1.02, f["euler"][::4] + 0.01),
        "AHRS": (f["t"][::4], None, None, f["euler"][::4] - 0.02),
    }
    out = tmp_path / "solution.png"
    plot_solution(
        out, f["t"], f["ned"], f["llh"], f["vel"], f["euler"], f["sd"],
        gps_ned=(gps_t, gps), reference=ref, title="test flight",
    )  # fmt: skip
    img = _read_png(out)
    assert img.shape[:2] == (1500, 1500)  # 15 x 15 in at 100 dpi


def test_plot_solution_minimal_and_shape_errors(tmp_path: Path) -> None:
    f = _flight(300)
    out = tmp_path / "minimal.png"
    plot_solution(out, f["t"], f["ned"], f["llh"], f["vel"], f["euler"], f["sd"])
    assert _read_png(out).shape[:2] == (1500, 1500)
    with pytest.raises(ValueError, match="euler"):
        plot_solution(out, f["t"], f["ned"], f["llh"], f["vel"], f["euler"][:-1], f["sd"])
    with pytest.raises(ValueError, match="sd"):
        plot_solution(out, f["t"], f["ned"], f["llh"], f["vel"], f["euler"], f["sd"][:, :5])


def test_plot_compare_writes_png(tmp_path: Path) -> None:
    rng = np.random.default_rng(31)
    t = np.arange(2000) * 0.05
    diffs = {
        "north_m": rng.normal(0, 0.5, t.size),
        "east_m": rng.normal(0, 0.5, t.size),
        "down_m": rng.normal(0, 1.0, t.size),
        "vn_mps": rng.normal(0, 0.1, t.size),
        "ve_mps": rng.normal(0, 0.1, t.size),
        "vd_mps": rng.normal(0, 0.1, t.size),
        "roll_deg": rng.normal(0, 0.5, t.size),
        "pitch_deg": rng.normal(0, 0.5, t.size),
        "yaw_deg": 359.0 + rng.normal(0, 2.0, t.size),  # must be wrapped to ~ -1 deg
    }
    diffs["down_m"][:100] = np.nan  # onboard estimate missing at the start
    out = tmp_path / "compare.png"
    plot_compare(out, t, diffs, title="strapnav - EKF3")
    img = _read_png(out)
    # 3 panels: 12 in wide, 3.2 * 3 + 0.8 in high, 100 dpi
    assert img.shape[:2] == (1040, 1200)
    with pytest.raises(ValueError):
        plot_compare(out, t, {"north_m": np.zeros(5)})


def test_unwritable_path_is_input_error(tmp_path: Path) -> None:
    t = np.arange(10.0)
    with pytest.raises(InputError, match="cannot write plot"):
        plot_compare(tmp_path / "no" / "such" / "dir.png", t, {"north_m": np.zeros(10)})


def test_degree_wrapping_used_for_angle_differences() -> None:
    w = _wrap_deg(np.array([359.0, -181.0, 180.0, -180.0, 540.0, 0.5, -720.25]))
    np.testing.assert_allclose(w, [-1.0, 179.0, 180.0, 180.0, 180.0, 0.5, -0.25])


def test_compare_axis_follows_the_window_when_a_crash_would_flatten_it() -> None:
    """A tumble after the window (yaw differences of 100 deg against 1-3 deg inside it,
    as ALD_0036's mechanical failure gives) must not set the attitude axis: the limits
    are the window's range and 0, padded by 8 %, and the largest value left off is
    reported. Modest excursions outside the window (within twice its range) keep the
    full range, and a window without data leaves the axis alone."""
    from strapnav.plot import _window_ylim

    t = np.arange(1000) * 0.1
    inside = (t >= 30.0) & (t <= 90.0)
    yaw = np.where(inside, 3.0 * np.sin(t), 0.0)
    yaw[t > 95.0] = -110.0 * np.sin(t[t > 95.0])
    roll = np.where(inside, 1.0, 0.0)
    lim, off = _window_ylim([yaw, roll], inside)
    lo, hi = float(yaw[inside].min()), float(yaw[inside].max())
    span = hi - lo
    assert lim == pytest.approx((lo - 0.08 * span, hi + 0.08 * span))
    assert abs(off) == pytest.approx(np.max(np.abs(yaw[t > 95.0])))
    modest = np.where(inside, yaw, 4.0)
    assert _window_ylim([modest], inside) == (None, pytest.approx(np.nan, nan_ok=True))
    assert _window_ylim([yaw], np.zeros(t.size, dtype=bool))[0] is None
    allnan = np.full(t.size, np.nan)
    assert _window_ylim([allnan], inside)[0] is None
