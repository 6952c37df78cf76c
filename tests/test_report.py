"""The HTML report (issue 11) renders its plots in a real browser with no network.

Debian's Chromium loads the report of a shared real log headless, from a file: URL,
with networking features off; ``--dump-dom`` returns the DOM after the page's scripts
ran, which must hold the SVG plots plotly.js built (one per figure, with drawn traces).
The file must be self-contained (no external script, stylesheet or font) and ≤ 10 MB.

Chromium is installed by ``.ci/run`` (apt) where it is absent; without it this test
skips locally and fails under CI (``CI`` set).
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from conftest import shared_log

LOG = "DKLA_log171.bin"
FIGURES = ("strapnav-track", "strapnav-states", "strapnav-innovations")


def chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        exe = shutil.which(name)
        if exe:
            return exe
    if os.environ.get("CI"):
        pytest.fail("chromium not found and CI is set (.ci/run installs it with apt)")
    pytest.skip("chromium not installed (apt-get install chromium)")


def headless(exe: str, profile: Path, *args: str, timeout: float = 90.0) -> subprocess.CompletedProcess:
    cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           "--disable-extensions", "--disable-dev-shm-usage", f"--user-data-dir={profile}", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def report(tmp_path_factory: pytest.TempPathFactory) -> Path:
    pytest.importorskip("plotly")
    from strapnav.cli import main

    out = tmp_path_factory.mktemp("report") / "dkla.html"
    # --no-mag-cal: the soft-iron fit before the run has its own tests (test_magcal.py)
    assert main(["report", str(shared_log(LOG)), "-o", str(out), "--rate", "2", "-q", "--no-mag-cal"]) == 0
    return out


def test_report_is_self_contained_and_small(report: Path) -> None:
    size = report.stat().st_size
    assert size <= 10 * 2**20, f"report is {size / 2**20:.1f} MiB"
    text = report.read_text()
    # nothing fetched from elsewhere: no src/href to another document, no CSS import
    assert not re.search(r"<script[^>]+src=", text)
    assert not re.search(r"<link[^>]+href=", text)
    assert "@import" not in text
    for fig in FIGURES:
        assert f'id="{fig}"' in text
    for section in ("Run summary", "strapnav − onboard", "Log notes", "Parameters used", "gps_pos", "[imu]"):
        assert section in text


def test_report_renders_in_headless_chromium(report: Path, tmp_path: Path) -> None:
    exe = chromium()
    res = headless(exe, tmp_path / "profile", "--dump-dom", report.as_uri())
    assert res.returncode == 0, res.stderr[-2000:]
    dom = res.stdout
    assert "</html>" in dom
    for fig in FIGURES:
        # the figure's div, as the page's script filled it: plotly adds its container
        # and an SVG with the traces drawn as paths
        start = dom.index(f'id="{fig}"')
        end = min([dom.index(f'id="{f}"') for f in FIGURES if dom.index(f'id="{f}"') > start] + [len(dom)])
        part = dom[start:end]
        assert "js-plotly-plot" in part, f"{fig}: plotly did not run"
        assert 'class="main-svg"' in part, f"{fig}: no SVG built"
        traces = re.findall(r'<g class="trace scatter[^"]*"', part)
        assert len(traces) >= 3, f"{fig}: {len(traces)} traces drawn"
        lines = re.findall(r'<path class="js-line" d="M[0-9.,-]+L', part)
        points = re.findall(r'<path class="point"', part)
        assert lines or points, f"{fig}: traces have no drawn data"


def test_report_compares_over_the_window_of_replay_compare(report: Path) -> None:
    """DKLA crashes at 239 s. The report's strapnav - onboard table must end 1 s before the
    first violent IMU sample (|gyro| > 10 rad/s or |accel| > 5 g, found here from the log's
    own IMU), as ``replay --compare`` and docs/compare.md do; it used to run to the end
    of the log, crash included."""
    import html

    from conftest import first_violent_imu_s
    from strapnav.io import open_log

    first = first_violent_imu_s(open_log(shared_log(LOG)).imu)
    assert 238.0 < first < 240.0  # the crash the manifest describes (239.1-239.9 s)
    text = html.unescape(report.read_text())
    section = text.split("strapnav − onboard</h2>", 1)[1].split("</pre>", 1)[0]
    m = re.search(r"t = ([\d.]+) \.\. ([\d.]+) s", section)
    assert m, section
    assert float(m.group(2)) <= first - 1.0 + 0.2, section  # onboard rows are 10 Hz
    assert float(m.group(2)) > first - 2.0, section
    assert "violent event" in section
