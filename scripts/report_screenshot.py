"""Write the HTML report of a log and a screenshot of it in headless Chromium.

    python scripts/report_screenshot.py [LOG] [-o docs/report.png] [--rate HZ]

Default LOG: the shared ERLE copter log. The browser runs with networking features off
and a fresh profile, like the test in tests/test_report.py.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_LOG = ROOT.parent / "shared" / "data" / "logs" / "ERLE_pxf_copter_5-12-2014_218.BIN"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log", nargs="?", default=str(DEFAULT_LOG))
    ap.add_argument("-o", "--output", default=str(ROOT / "docs" / "report.png"))
    ap.add_argument("--rate", default="10")
    ap.add_argument("--size", default="1280,4100", help="window WIDTH,HEIGHT in pixels")
    a = ap.parse_args()
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        print("chromium not found (apt-get install chromium)", file=sys.stderr)
        return 2
    from strapnav.cli import main as cli

    with tempfile.TemporaryDirectory() as tmp:
        html = Path(tmp) / "report.html"
        rc = cli(["report", a.log, "-o", str(html), "--rate", a.rate, "-q"])
        if rc:
            return rc
        cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
               "--disable-background-networking", "--disable-component-update", "--disable-sync",
               f"--user-data-dir={Path(tmp) / 'profile'}", "--hide-scrollbars",
               f"--window-size={a.size}", f"--screenshot={Path(a.output).resolve()}", html.as_uri()]
        subprocess.run(cmd, check=True, capture_output=True, timeout=120)
    print(f"wrote {a.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
