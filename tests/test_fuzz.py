"""A bounded, fixed-seed sample of ``scripts/fuzz_logs.py`` (issue 10).

Every corruption kind of the fuzzer once per format (``.bin``, ``.tlog``, ``.ulg``) on
small base logs, ``replay`` and ``info`` on each, and every live-link corruption kind
once, sent over loopback to ``strapnav live``. Each run must exit 0 or 2 (one line),
without a traceback, a crash, a hang (watchdog), a warning on stderr or a non-finite
number in the CSV. The full campaign (thousands of variants) is the script's job.
"""

from __future__ import annotations

import importlib.util
import os
import sys

import pytest

from conftest import ROOT, SHARED_LOGS


def _fuzzer():  # noqa: ANN202
    spec = importlib.util.spec_from_file_location("fuzz_logs", ROOT / "scripts" / "fuzz_logs.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["fuzz_logs"] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)  # type: ignore[union-attr]
    return mod


@pytest.fixture(scope="module")
def fz():  # noqa: ANN201
    return _fuzzer()


def _run(fz, tasks, timeout: float = 60.0):  # noqa: ANN001, ANN202
    tallies = {"log": fz.Tally(), "live": fz.Tally()}
    pool = fz.Pool(2)
    try:
        pool.run(tasks, timeout, lambda t, r: tallies[t["type"]].add(t, r))
    finally:
        pool.close()
    return tallies


def test_fuzz_sample_every_kind_every_format(fz, tmp_path) -> None:  # noqa: ANN001
    if not SHARED_LOGS.is_dir() and os.environ.get("STRAPNAV_REQUIRE_SHARED_DATA") == "1":
        pytest.fail(f"shared logs {SHARED_LOGS} not found and STRAPNAV_REQUIRE_SHARED_DATA=1")
    cuts = {"DKLA_log171.bin": ("bin", 300_000), "PXRS_esc_status_log.ulg": ("ulg", 300_000),
            "PYULOG_sample_px4_events.ulg": ("ulg", 250_000)}
    bases = fz.make_bases(tmp_path / "bases", SHARED_LOGS if SHARED_LOGS.is_dir() else None, sim_seconds=12.0,
                          cuts=cuts)
    tasks = []
    i = 0
    for fmt in ("bin", "tlog", "ulg"):
        for k, kind in enumerate(fz.kinds_for(fmt)):
            if not bases[fmt]:
                continue
            base = bases[fmt][k % len(bases[fmt])]
            other = bases[fmt][(k + 1) % len(bases[fmt])]
            tasks.append({"type": "log", "i": i, "seed": 1000 + i, "base": str(base), "fmt": fmt,
                          "ext": "bin" if base.suffix.lower() == ".px4log" else base.suffix.lstrip("."),
                          "other": str(other), "dir": str(tmp_path), "kinds": [kind], "spawn": False,
                          "timeout": 60.0})
            i += 1
    if not bases["ulg"]:
        pytest.skip(f"no ULog base (shared logs {SHARED_LOGS} absent): .bin/.tlog only")
    t = _run(fz, tasks)["log"]
    assert t.variants == len(tasks) >= 36 and t.runs == 2 * len(tasks)
    assert not t.bad, "\n".join(t.bad)
    assert t.counts["with_rows"] >= len(tasks) // 3  # the sample is not all refusals


def test_fuzz_sample_live_every_kind(fz, tmp_path) -> None:  # noqa: ANN001
    kinds = list(fz.LIVE_KINDS)
    tasks = [{"type": "live", "i": i, "seed": 2000 + i, "dir": str(tmp_path), "seconds": 5.0,
              "kinds": kinds[i::2]} for i in range(2)]  # stream 0 over udpin:, stream 1 over udpout:
    t = _run(fz, tasks)["live"]
    assert t.variants == 2 and sorted(sum((tk["kinds"] for tk in tasks), [])) == sorted(kinds)
    assert not t.bad, "\n".join(t.bad)
    assert t.counts["with_rows"] >= 2  # the streams carried a flight the filter followed
