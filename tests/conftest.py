"""Shared test fixtures.

Real third-party logs live in ``../shared/data/logs`` (never copied into the project).
When that folder is absent the tests that need it skip with a reason, unless
``STRAPNAV_REQUIRE_SHARED_DATA=1`` (set by ``.ci/run``), where they fail instead.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED_LOGS = Path(os.environ.get("STRAPNAV_SHARED_LOGS", ROOT.parent / "shared" / "data" / "logs"))


def _share_bytecode(config: pytest.Config) -> None:
    """Let the suite's processes share compiled bytecode, in a folder of the session's own.

    Where ``PYTHONDONTWRITEBYTECODE`` is set (as on the CI machines), every process
    the suite starts (two workers, about 45 ``strapnav`` commands and tuning pools)
    would otherwise compile strapnav's sources again (0.2-0.5 s of CPU each) and each
    worker would rewrite every test module's assertions (about 2 s). The bytecode goes
    to a temporary ``PYTHONPYCACHEPREFIX`` (nothing is written into the checkout) that
    is removed when the session ends; the workers and the processes they start inherit
    the environment. Set ``STRAPNAV_KEEP_BYTECODE_ENV=1`` to leave the environment alone."""
    if os.environ.get("STRAPNAV_KEEP_BYTECODE_ENV") == "1" or os.environ.get("PYTHONPYCACHEPREFIX"):
        return
    import shutil
    import tempfile

    prefix = tempfile.mkdtemp(prefix="strapnav-pyc-")
    os.environ["PYTHONPYCACHEPREFIX"] = prefix
    os.environ.pop("PYTHONDONTWRITEBYTECODE", None)
    config.add_cleanup(lambda: shutil.rmtree(prefix, ignore_errors=True))


def pytest_configure(config: pytest.Config) -> None:
    """Fill the numba cache once, before the xdist workers start (see ``_warm.py``)."""
    if hasattr(config, "workerinput"):
        return  # a worker: the controller shared the bytecode and warmed up
    _share_bytecode(config)
    if os.environ.get("STRAPNAV_NO_NUMBA") or os.environ.get("STRAPNAV_NO_WARM"):
        return  # nothing to compile
    import tempfile

    t0 = time.monotonic()
    with tempfile.TemporaryDirectory() as tmp:
        mark = str(Path(tmp) / "fuse-compiled")  # the engine part's signal to the kernel part
        # the installed strapnav, as the tests import it
        procs = [subprocess.Popen([sys.executable, str(ROOT / "tests" / "_warm.py"), part, mark],
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
                 for part in ("engine", "kernel")]
        for p in procs:  # the engine part first: should it fail, the kernel part must not wait
            out, _ = p.communicate()
            if p.returncode != 0:  # the tests that compile will show the error where it matters
                print(f"strapnav warm-up {p.args[-2]} failed:\n{out}", file=sys.stderr)
                Path(mark).touch()
    dt = time.monotonic() - t0
    if dt > 20.0:
        print(f"\nstrapnav: compiled the numba kernels into the cache in {dt:.0f} s", file=sys.stderr)


#: Modules that hold the suite's longest tests (10-25 s each on a 2-core machine, most of
#: it CPU), run first so that no worker is left with one of them at the end while the
#: other has nothing to do. Order within a module, and of every other module, is kept.
#: (pyproject's ``--dist worksteal`` does the rest: an idle worker takes tests queued on
#: the other; with xdist's default ``load`` one worker finished 18 s before the other.)
RUN_FIRST = ("test_tune.py", "test_nees.py", "test_live.py", "test_batch.py", "test_tune_gps.py")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    rank = {name: i for i, name in enumerate(RUN_FIRST)}
    items.sort(key=lambda it: rank.get(it.path.name, len(RUN_FIRST)))  # stable


def run_cli_in_process(*args: str) -> subprocess.CompletedProcess:
    """``strapnav ARGS`` run by ``strapnav.cli.main`` in this process (no interpreter
    start-up: filterpy, scipy and the compiled kernels are already imported), with its
    stdout and stderr captured. An exception escaping ``main`` is what a user would see
    as a traceback, so it is reported as one (exit code 1, "Traceback" on stderr). In the
    main thread SIGINT/SIGTERM are handled as in the command."""
    import contextlib
    import io

    from strapnav.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(list(args))
        except SystemExit as exc:  # argparse
            code = exc.code if isinstance(exc.code, int) else 2
        except Exception as exc:  # noqa: BLE001 - reported as the traceback a user would see
            code = 1
            err.write(f"Traceback (in-process): {type(exc).__name__}: {exc}\n")
    return subprocess.CompletedProcess(["strapnav", *args], code, out.getvalue(), err.getvalue())


def shared_log(name: str) -> Path:
    """Path of a shared log, skipping (or failing under CI) when it is not there."""
    path = SHARED_LOGS / name
    if not path.is_file():
        msg = f"shared log {path} not found"
        if os.environ.get("STRAPNAV_REQUIRE_SHARED_DATA") == "1":
            pytest.fail(msg + " and STRAPNAV_REQUIRE_SHARED_DATA=1")
        pytest.skip(msg)
    return path


def first_violent_imu_s(imu, after_s: float = 60.0) -> float:  # noqa: ANN001
    """Boot time [s] of the first IMU sample with |gyro| > 10 rad/s or |accel| > 5 g
    more than ``after_s`` into the log, computed here from the samples (the tests'
    own reference for where the comparison window must end)."""
    import numpy as np

    t = imu.t_us * 1e-6
    violent = (np.linalg.norm(imu.gyro, axis=1) > 10.0) | (np.linalg.norm(imu.accel, axis=1) > 5 * 9.80665)
    return float(t[np.flatnonzero(violent & (t > t[0] + after_s))[0]])


@pytest.fixture
def shared_logs_dir() -> Path:
    if not SHARED_LOGS.is_dir():
        msg = f"shared logs folder {SHARED_LOGS} not found"
        if os.environ.get("STRAPNAV_REQUIRE_SHARED_DATA") == "1":
            pytest.fail(msg + " and STRAPNAV_REQUIRE_SHARED_DATA=1")
        pytest.skip(msg)
    return SHARED_LOGS
