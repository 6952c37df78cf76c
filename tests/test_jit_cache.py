"""numba's on-disk cache of strapnav's compiled functions follows every module they
depend on, not only their own file (strapnav._jit.package_stamp).

numba stamps a cached function with its own source file alone. The replay kernel calls
the measurement step, which calls each aiding source's functions and reads constants from
state.py and packing.py: with numba's stamps, an edited ``aiding/baro.py`` left the
kernel and the filterpy engine running the old measurement from the cache (measured: the
demo's baro NIS unchanged after its R was multiplied by 100)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from strapnav._jit import HAVE_NUMBA, compiled_sources, package_stamp

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "strapnav"


def _names(root: Path) -> set[str]:
    return {f.relative_to(root).as_posix() for f in compiled_sources(root)}


def test_the_stamp_covers_what_compiled_code_reads_and_nothing_it_cannot() -> None:
    names = _names(PACKAGE)
    # the modules with compiled functions, and the constants they read at compile time
    for must in ("ekf/step.py", "ekf/kernel.py", "ekf/aiding/baro.py", "ekf/aiding/gps.py", "ekf/gsf.py",
                 "ekf/model.py", "ekf/smoother.py", "io/dataflash.py",
                 "ekf/state.py", "ekf/packing.py", "ekf/rest.py", "earth.py"):
        assert must in names, must
    # Python-side code only: an edit there must not recompile the kernels
    for never in ("cli.py", "commands/replay.py", "pipeline/live.py", "report/__init__.py", "plot.py"):
        assert never not in names, never


def test_the_stamp_changes_with_any_of_those_modules_only(tmp_path: Path) -> None:
    copy = tmp_path / "strapnav"
    shutil.copytree(PACKAGE, copy, ignore=shutil.ignore_patterns("__pycache__", "*.nb?"))
    stamp = package_stamp.__wrapped__  # uncached: the copy is edited below
    original = stamp(copy)
    assert original == stamp(PACKAGE)  # names and contents, not where the package lives
    state = copy / "ekf" / "state.py"
    text = state.read_text()
    state.write_text(text + "\n# an edit\n")
    assert stamp(copy) != original
    state.write_text(text)
    assert stamp(copy) == original  # content, not modification time
    cli = copy / "cli.py"
    cli.write_text(cli.read_text() + "\n# an edit\n")
    assert stamp(copy) == original


@pytest.mark.skipif(not HAVE_NUMBA, reason="numba not in use (STRAPNAV_NO_NUMBA)")
def test_strapnav_functions_are_cached_under_the_stamp_and_others_are_not() -> None:
    import numba

    from strapnav.ekf.gsf import gsf_predict
    from strapnav.ekf.kernel import run_kernel
    from strapnav.ekf.step import fuse

    for f in (run_kernel, fuse, gsf_predict):
        loc = f._cache._impl._locator
        assert type(loc).__name__.startswith("Strapnav"), type(loc)
        assert package_stamp() in loc.get_source_stamp()

    @numba.njit(cache=True)
    def not_ours(x: float) -> float:  # pragma: no cover - never called
        return x

    assert not type(not_ours._cache._impl._locator).__name__.startswith("Strapnav")
