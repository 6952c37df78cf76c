"""KML and GPX exports (issue 11): they parse (ElementTree for both, gpxpy for GPX) and
hold the fused, GPS and onboard tracks.

References: the log's own GPS fixes and onboard EKF1 samples read back through
``open_log``, pymap3d for the distance of the fused track from GPS, and the dates of
the log's source folder (``5-12-2014``).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from conftest import shared_log

KML = "{http://www.opengis.net/kml/2.2}"
GPX = "{http://www.topografix.com/GPX/1/1}"
LOG = "ERLE_pxf_copter_5-12-2014_218.BIN"


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory):  # noqa: ANN201
    pytest.importorskip("gpxpy")
    from strapnav.cli import main

    log = shared_log(LOG)
    d = tmp_path_factory.mktemp("export")
    # --no-mag-cal: the soft-iron fit before the run has its own tests (test_magcal.py)
    rc = main(["export", str(log), "--kml", str(d / "t.kml"), "--gpx", str(d / "t.gpx"), "--rate", "2", "-q",
               "--no-mag-cal"])
    assert rc == 0
    import strapnav

    return d, strapnav.open_log(log)


def _coords(pm: ET.Element) -> np.ndarray:
    text = pm.find(f"{KML}LineString/{KML}coordinates").text  # type: ignore[union-attr]
    return np.array([[float(v) for v in c.split(",")] for c in text.split()])  # lon, lat, alt


def test_kml_parses_and_holds_three_tracks(exported) -> None:  # noqa: ANN001
    pymap3d = pytest.importorskip("pymap3d")
    d, log = exported
    root = ET.parse(d / "t.kml").getroot()
    assert root.tag == f"{KML}kml"
    pms = {pm.findtext(f"{KML}name"): pm for pm in root.iter(f"{KML}Placemark")}
    assert set(pms) == {"strapnav", "GPS", "onboard (EKF1)"}
    good = log.gps.good()
    gps = _coords(pms["GPS"])
    assert gps.shape[0] == int(good.sum())
    assert np.allclose(gps[:, 1], np.degrees(log.gps.lat[good]), atol=1e-8)
    assert np.allclose(gps[:, 0], np.degrees(log.gps.lon[good]), atol=1e-8)
    ekf = log.reference["EKF1"]
    onboard = _coords(pms["onboard (EKF1)"])
    assert onboard.shape[0] == int(np.isfinite(ekf.lat).sum())
    fused = _coords(pms["strapnav"])
    dur = (log.imu.t_us[-1] - log.imu.t_us[0]) * 1e-6
    assert 0.8 * 2 * (dur - 80) < fused.shape[0] <= 2 * dur + 1  # 2 Hz after alignment
    # the fused track stays near the GPS fixes (same place on earth, metres apart)
    n, e, _ = pymap3d.geodetic2ned(fused[:, 1], fused[:, 0], fused[:, 2], gps[0, 1], gps[0, 0], gps[0, 2])
    gn, ge, _ = pymap3d.geodetic2ned(gps[:, 1], gps[:, 0], gps[:, 2], gps[0, 1], gps[0, 0], gps[0, 2])
    dist = np.min(np.hypot(n[:, None] - gn[None, :], e[:, None] - ge[None, :]), axis=1)
    assert np.percentile(dist, 95) < 3.0
    ed = {x.get("name"): float(x.findtext(f"{KML}value")) for x in pms["strapnav"].iter(f"{KML}Data")}
    assert 0 < ed["horizontal_sd_median_m"] < ed["horizontal_sd_max_m"]
    begin = pms["strapnav"].findtext(f"{KML}TimeSpan/{KML}begin")
    assert begin.startswith("2014-12-05T")


def test_gpx_parses_with_gpxpy_and_etree(exported) -> None:  # noqa: ANN001
    import gpxpy

    d, log = exported
    with (d / "t.gpx").open() as fh:
        g = gpxpy.parse(fh)
    names = [t.name for t in g.tracks]
    assert names == ["strapnav", "GPS", "onboard (EKF1)"]
    counts = [sum(len(s.points) for s in t.segments) for t in g.tracks]
    assert counts[1] == int(log.gps.good().sum())
    assert counts[2] == int(np.isfinite(log.reference["EKF1"].lat).sum())
    pts = g.tracks[0].segments[0].points
    times = [p.time for p in pts]
    assert all(t is not None and t.utcoffset().total_seconds() == 0 for t in times)
    assert times[0].strftime("%Y-%m-%d") == "2014-12-05"
    assert all(b > a for a, b in zip(times, times[1:], strict=False))
    # the σ extension, read with a plain XML parser
    root = ET.parse(d / "t.gpx").getroot()
    trk = root.findall(f"{GPX}trk")[0]
    ns = "{https://strapnav.invalid/xmlns/gpx-ext/1}"
    sd = np.array([[float(p.find(f"{GPX}extensions/{ns}{k}").text) for k in ("north_sd_m", "east_sd_m", "down_sd_m")]
                   for p in trk.iter(f"{GPX}trkpt")])
    assert sd.shape == (counts[0], 3)
    assert np.all(sd > 0) and np.all(np.isfinite(sd))
    boot = np.array([float(p.find(f"{GPX}extensions/{ns}boot_time_s").text) for p in trk.iter(f"{GPX}trkpt")])
    span = (times[-1] - times[0]).total_seconds()
    assert abs(span - (boot[-1] - boot[0])) < 1e-3


def test_export_bad_arguments_one_line_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from strapnav.cli import main

    log = shared_log(LOG)
    size = log.stat().st_size
    for args, needle in (([], "nothing to write"), (["--kml", str(tmp_path / "x.txt")], "expected a .kml")):
        capsys.readouterr()
        assert main(["export", str(log), *args, "-q"]) == 2
        err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
        assert len(err) == 1 and needle in err[0]
    assert log.stat().st_size == size
