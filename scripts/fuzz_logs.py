#!/usr/bin/env python
"""Fuzz strapnav's readers and its live link with corrupted input (issue 10).

    python scripts/fuzz_logs.py logs  [--variants N] [--seed S] [--jobs J] [--timeout T]
    python scripts/fuzz_logs.py live  [--streams N]  [--seed S] [--jobs J] [--timeout T]
    python scripts/fuzz_logs.py all   ...

**Logs.** Base logs are small: cut-down slices of the shared real logs (DataFlash, tlog,
ULog; ``--logs DIR``, default ``../shared/data/logs``) plus a simulated flight written
as a tlog and as a DataFlash log. Each variant applies one or more corruptions of
:data:`KINDS` (generic byte-level ones to every format, format-aware ones to their
format) and runs ``strapnav replay`` and ``strapnav info`` on it.

**Live.** A simulated flight's packets are sent over UDP loopback to
``strapnav live`` (``udpin:`` and, with the vehicle listening, ``udpout:``), corrupted
by :data:`LIVE_KINDS`.

**Checks, per run.** Exit code 0 or 2 (never a crash by signal or 1), no traceback;
exit 2 prints exactly one line on stderr; no Python/numpy warning on stderr (each
worker sets ``warnings.simplefilter("always")`` so that repeats are not hidden); the
run ends within ``--timeout`` (a watchdog kills the worker otherwise: a "hang"); every
number of a written solution CSV is finite.

**How it runs.** ``--jobs`` worker processes (default 2) run ``strapnav.cli.main`` in
process with stdout/stderr captured; the parent keeps one task in flight per worker,
kills and replaces a worker that passes its deadline or dies (a negative exit code is
a crash). One run in ``--spawn-every`` (default 40) is instead a real ``strapnav``
subprocess, so that process-level behaviour (exit code, signals) is sampled too.

Everything is seeded (``--seed``): the same command makes the same variants. The
test-suite runs a small fixed sample (``tests/test_fuzz.py``); the figures in the
report of issue 10 come from a full run of this script.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import os
import re
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from multiprocessing import connection, get_context
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_LOGS = Path(os.environ.get("STRAPNAV_SHARED_LOGS", ROOT.parent / "shared" / "data" / "logs"))

#: corruption kinds: generic (any format) and format-aware
GENERIC = ("truncate", "bitflip", "overwrite", "insert", "delete", "duplicate", "zero", "byteswap", "concat")
DATAFLASH = ("df_fmt", "df_payload")
TLOG = ("tlog_ts", "tlog_len", "tlog_payload")
ULOG = ("ulog_header", "ulog_defs", "ulog_size", "ulog_payload")
KINDS = GENERIC + DATAFLASH + TLOG + ULOG
LIVE_KINDS = ("bad_crc", "wrong_len", "unknown_id", "dup_seq", "reorder", "time_jump", "reboot", "nonfinite",
              "flood")
WARNING_RE = re.compile(r"\b\w*Warning: ")


# ------------------------------------------------------------------------ base logs
def _slice_dataflash(data: bytes, nbytes: int) -> bytes:
    """The first ``nbytes`` of a DataFlash-framed log, cut at a record boundary."""
    from strapnav.io.dataflash import _scan

    offs = _scan(np.frombuffer(data, dtype=np.uint8))[0]
    cut = offs[np.searchsorted(offs, nbytes)] if offs[-1] > nbytes else len(data)
    return data[: int(cut)]


def _tlog_offsets(data: bytes) -> list[int]:
    from strapnav.io.tlog import _frame_len

    out, p, n = [], 0, len(data)
    while p + 9 <= n:
        ln = _frame_len(data, p + 8, n)
        if ln == 0 or p + 8 + ln > n or data[p + 8] not in (0xFE, 0xFD):
            break
        out.append(p)
        p += 8 + ln
    return out


def _slice_tlog(data: bytes, nbytes: int) -> bytes:
    offs = _tlog_offsets(data)
    cut = next((o for o in offs if o >= nbytes), len(data))
    return data[:cut]


def _ulog_messages(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, size, type) of every ULog message after the 16-byte header."""
    out, p, n = [], 16, len(data)
    while p + 3 <= n:
        size, typ = struct.unpack_from("<HB", data, p)
        if p + 3 + size > n:
            break
        out.append((p, size, typ))
        p += 3 + size
    return out


def _slice_ulog(data: bytes, nbytes: int) -> bytes:
    msgs = _ulog_messages(data)
    cut = next((o for o, _, _ in msgs if o >= nbytes), len(data))
    return data[:cut]


#: shared logs sliced into bases: name -> (format, bytes kept), ~20-40 s of each flight
CUTS = {
    "DKLA_log171.bin": ("bin", 500_000),
    "ALD_log_0036_mechanical_failure.bin": ("bin", 500_000),
    "PX4T_01_07_59.px4log": ("bin", 600_000),
    "UAVLV_vtol.tlog": ("tlog", 250_000),
    "PHX_2018-09-17_16-44-06.tlog": ("tlog", 300_000),
    "PYULOG_sample_px4_events.ulg": ("ulg", 600_000),
    "ASCEND_test.ulg": ("ulg", 500_000),
    "PXRS_esc_status_log.ulg": ("ulg", 400_000),
}


def make_bases(out: Path, logs: Path | None, sim_seconds: float = 25.0,
               cuts: dict[str, tuple[str, int]] | None = None) -> dict[str, list[Path]]:
    """Small base logs per format: slices of the shared logs (when there; ``cuts``,
    default :data:`CUTS`) + a simulated flight as tlog and DataFlash."""
    from strapnav.io.dataflash_writer import write_dataflash
    from strapnav.sim import simulate

    out.mkdir(parents=True, exist_ok=True)
    bases: dict[str, list[Path]] = {"bin": [], "tlog": [], "ulg": []}
    res = simulate("multirotor", seed=5, duration_s=sim_seconds, imu_rate_hz=100.0)
    p = out / "sim.tlog"
    res.write_tlog(p)
    bases["tlog"].append(p)
    p = out / "sim.bin"
    write_dataflash(p, res.log.imu, res.log.gps, res.log.mag, res.log.baro)
    bases["bin"].append(p)
    if logs is not None and logs.is_dir():
        cuts = CUTS if cuts is None else cuts
        for name, (fmt, nbytes) in cuts.items():
            src = logs / name
            if not src.is_file():
                continue
            data = src.read_bytes()
            cut = {"bin": _slice_dataflash, "tlog": _slice_tlog, "ulg": _slice_ulog}[fmt](data, nbytes)
            dst = out / f"cut_{name}"
            dst.write_bytes(cut)
            bases[fmt].append(dst)
    return bases


# ------------------------------------------------------------------------ corruption
def _rand_range(rng: np.random.Generator, n: int, max_len: int = 4096) -> tuple[int, int]:
    a = int(rng.integers(0, max(1, n)))
    return a, min(n, a + int(rng.integers(1, max_len + 1)))


def _special_float(rng: np.random.Generator) -> float:
    return float(rng.choice([np.nan, np.inf, -np.inf, 3.0e38, -3.0e38, 1.0e300, -1.0e300]))


def _f32_bytes(v: float) -> bytes:
    with np.errstate(over="ignore"):
        return np.array([v], dtype="<f4").tobytes()


def corrupt(data: bytes, kind: str, fmt: str, rng: np.random.Generator, other: bytes | None = None) -> bytes:
    """One corruption of kind ``kind`` applied to log bytes ``data`` of format ``fmt``."""
    b = bytearray(data)
    n = len(b)
    if kind == "truncate":
        return bytes(b[: int(rng.integers(0, n))])
    if kind == "bitflip":
        for _ in range(int(rng.integers(1, 64))):
            i = int(rng.integers(0, n))
            b[i] ^= 1 << int(rng.integers(0, 8))
        return bytes(b)
    if kind == "overwrite":
        a, e = _rand_range(rng, n)
        b[a:e] = rng.integers(0, 256, e - a, dtype=np.uint8).tobytes()
        return bytes(b)
    if kind == "insert":
        a = int(rng.integers(0, n))
        return bytes(b[:a]) + rng.integers(0, 256, int(rng.integers(1, 2048)), dtype=np.uint8).tobytes() + bytes(b[a:])
    if kind == "delete":
        a, e = _rand_range(rng, n)
        return bytes(b[:a] + b[e:])
    if kind == "duplicate":
        a, e = _rand_range(rng, n, 65536)
        return bytes(b[:e]) + bytes(b[a:e]) + bytes(b[e:])
    if kind == "zero":
        a, e = _rand_range(rng, n, 65536)
        b[a:e] = bytes(e - a)
        return bytes(b)
    if kind == "byteswap":
        a, e = _rand_range(rng, n, 65536)
        seg = np.frombuffer(bytes(b[a:e - ((e - a) % 4)]), dtype="<u4").byteswap().tobytes()
        b[a:a + len(seg)] = seg
        return bytes(b)
    if kind == "concat":
        tail = other if other is not None else data
        return bytes(b) + tail[: int(rng.integers(1, len(tail) + 1))]
    if fmt == "bin":
        return _corrupt_dataflash(b, kind, rng)
    if fmt == "tlog":
        return _corrupt_tlog(b, kind, rng)
    if fmt == "ulg":
        return _corrupt_ulog(b, kind, rng)
    raise ValueError(kind)


def _corrupt_dataflash(b: bytearray, kind: str, rng: np.random.Generator) -> bytes:
    from strapnav.io.dataflash import FMT_TYPE, _scan

    offs, lens = _scan(np.frombuffer(bytes(b), dtype=np.uint8))[:2]
    types = np.frombuffer(bytes(b), dtype=np.uint8)[offs + 2]
    fmts = offs[types == FMT_TYPE]
    if kind == "df_fmt" and fmts.size:
        for _ in range(int(rng.integers(1, 6))):
            o = int(rng.choice(fmts))
            what = int(rng.integers(0, 4))
            if what == 0:  # the length byte
                b[o + 4] = int(rng.integers(0, 256))
            elif what == 1:  # the format string: random chars, or PARM-like "QQ"
                new = rng.choice(list(b"abBhHiIfdnNZcCeELMqQg"), size=int(rng.integers(1, 16))).astype(np.uint8)
                s = new.tobytes() if rng.random() < 0.7 else b"QQ"
                b[o + 9:o + 25] = (s + bytes(16))[:16]
            elif what == 2:  # the type byte (redefine another type)
                b[o + 3] = int(rng.integers(0, 256))
            else:  # the column names
                b[o + 25:o + 89] = rng.integers(32, 127, 64, dtype=np.uint8).tobytes()
        return bytes(b)
    if kind == "df_payload":
        data_offs = offs[types != FMT_TYPE]
        if data_offs.size:
            # NaN/inf/huge float32 values into the bodies of many records
            k = int(rng.integers(1, 400))
            for o in rng.choice(data_offs, size=min(k, data_offs.size), replace=False):
                ln = int(lens[np.searchsorted(offs, o)])
                if ln > 8:
                    j = int(o) + 3 + 4 * int(rng.integers(0, (ln - 3) // 4))
                    b[j:j + 4] = _f32_bytes(_special_float(rng))
        return bytes(b)
    return bytes(b)


def _corrupt_tlog(b: bytearray, kind: str, rng: np.random.Generator) -> bytes:
    offs = _tlog_offsets(bytes(b))
    if not offs:
        return bytes(b)
    pick = rng.choice(offs, size=min(len(offs), int(rng.integers(1, 200))), replace=False)
    if kind == "tlog_ts":
        for o in pick:
            ts = struct.unpack_from(">Q", b, int(o))[0]
            mode = int(rng.integers(0, 4))
            new = [0, ts + int(rng.integers(-10**12, 10**12)), int(rng.integers(0, 2**63)), ts - 86_400_000_000][mode]
            struct.pack_into(">Q", b, int(o), max(0, min(new, 2**64 - 1)))
        return bytes(b)
    if kind == "tlog_len":
        for o in pick:
            b[int(o) + 9] = int(rng.integers(0, 256))
        return bytes(b)
    if kind == "tlog_payload":
        # NaN/inf/huge float fields, re-packed with a valid CRC (so they are decoded)
        from pymavlink.dialects.v20 import ardupilotmega as mav2

        mav = mav2.MAVLink(None)
        out = bytearray()
        chosen = set(int(o) for o in pick)
        for i, o in enumerate(offs):
            end = offs[i + 1] if i + 1 < len(offs) else len(b)
            rec = bytes(b[o:end])
            if o in chosen:
                try:
                    m = mav.decode(bytearray(rec[8:]))
                    floats = [f for f, t in zip(m.get_fieldnames(), m.fieldtypes, strict=False) if t == "float"]
                    if floats:
                        for f in rng.choice(floats, size=int(rng.integers(1, len(floats) + 1)), replace=False):
                            setattr(m, str(f), _special_float(rng))
                        mav.seq = m.get_seq()
                        mav.srcSystem, mav.srcComponent = m.get_srcSystem(), m.get_srcComponent()
                        with np.errstate(all="ignore"):
                            rec = rec[:8] + m.pack(mav, force_mavlink1=rec[8] == 0xFE)
                except Exception:  # noqa: BLE001 - an unpackable value: keep the record
                    pass
            out += rec
        return bytes(out)
    return bytes(b)


def _corrupt_ulog(b: bytearray, kind: str, rng: np.random.Generator) -> bytes:
    if kind == "ulog_header":
        i = int(rng.integers(0, 16))
        b[i] = int(rng.integers(0, 256))
        if rng.random() < 0.5:
            j = int(rng.integers(8, 16))
            b[j] = int(rng.integers(0, 256))
        return bytes(b)
    msgs = _ulog_messages(bytes(b))
    if not msgs:
        return bytes(b)
    defs = [m for m in msgs if chr(m[2]) in "FIMPBQ"]
    data = [m for m in msgs if chr(m[2]) == "D"]
    if kind == "ulog_defs" and defs:
        for o, size, _ in (defs[int(i)] for i in rng.integers(0, len(defs), int(rng.integers(1, 8)))):
            if size:
                j = o + 3 + int(rng.integers(0, size))
                b[j] = int(rng.choice([0, 0xFF, ord(";"), ord(":"), ord("["), int(rng.integers(0, 256))]))
        return bytes(b)
    if kind == "ulog_size":
        for o, _, _ in (msgs[int(i)] for i in rng.integers(0, len(msgs), int(rng.integers(1, 6)))):
            struct.pack_into("<H", b, o, int(rng.integers(0, 65536)))
        return bytes(b)
    if kind == "ulog_payload" and data:
        for o, size, _ in (data[int(i)] for i in rng.integers(0, len(data), int(rng.integers(1, 500)))):
            if size >= 14:  # msg_id (2) + timestamp (8) + a float somewhere after it
                j = o + 3 + 10 + 4 * int(rng.integers(0, (size - 10) // 4))
                b[j:j + 4] = _f32_bytes(_special_float(rng))
        return bytes(b)
    return bytes(b)


def kinds_for(fmt: str) -> tuple[str, ...]:
    return GENERIC + {"bin": DATAFLASH, "tlog": TLOG, "ulg": ULOG}[fmt]


def make_variant(base: bytes, fmt: str, rng: np.random.Generator, other: bytes | None,
                 kinds: list[str] | None = None) -> tuple[bytes, list[str]]:
    """One variant: ``kinds`` applied in turn (default: 1-3 random kinds of the format)."""
    ks = kinds_for(fmt)
    chosen = kinds or [str(rng.choice(ks)) for _ in range(1 if rng.random() < 0.7 else int(rng.integers(2, 4)))]
    data = base
    for k in chosen:
        data = corrupt(data, k, fmt, rng, other)
    return data, chosen


# ------------------------------------------------------------------------ one run
@dataclass
class RunResult:
    what: str
    code: int | None = None
    traceback: bool = False
    crash: bool = False
    hang: bool = False
    warnings: list[str] = field(default_factory=list)
    multi_line_error: bool = False
    nonfinite_csv: bool = False
    csv_rows: int = 0
    seconds: float = 0.0
    stderr_tail: str = ""

    @property
    def bad(self) -> bool:
        return (self.traceback or self.crash or self.hang or bool(self.warnings) or self.multi_line_error
                or self.nonfinite_csv or self.code not in (0, 2))


def _check_csv(path: Path) -> tuple[bool, int]:
    """(every number in the solution CSV is finite, data rows); (True, 0) without a CSV."""
    if not path.is_file():
        return True, 0
    rows = 0
    with path.open() as fh:
        next(fh, None)
        for line in fh:
            rows += 1
            for v in line.rstrip("\n").split(","):
                if v == "":  # a value not available yet (the EKF-GSF columns before its first fix)
                    continue
                try:
                    if not math.isfinite(float(v)):
                        return False, rows
                except ValueError:
                    return False, rows
    return True, rows


def _judge(res: RunResult, code: int, err: str, csv: Path | None) -> RunResult:
    res.code = code
    res.traceback = "Traceback" in err
    res.warnings = [ln for ln in err.splitlines() if WARNING_RE.search(ln)][:3]
    lines = [ln for ln in err.splitlines() if ln.strip()]
    res.multi_line_error = code == 2 and len(lines) != 1
    if csv is not None and code == 0:
        ok, res.csv_rows = _check_csv(csv)
        res.nonfinite_csv = not ok
    res.stderr_tail = err[-600:]
    return res


def run_in_process(argv: list[str], csv: Path | None) -> RunResult:
    """``strapnav.cli.main(argv)`` with stdout/stderr captured (warnings always shown)."""
    import warnings

    from strapnav.cli import main

    res = RunResult(" ".join(argv))
    out, err = io.StringIO(), io.StringIO()
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main(argv)
            except SystemExit as exc:
                code = exc.code if isinstance(exc.code, int) else 2
            except BaseException:  # noqa: BLE001 - what a user would see as a traceback
                import traceback

                traceback.print_exc(file=err)
                code = 1
    res.seconds = time.perf_counter() - t0
    return _judge(res, code, err.getvalue(), csv)


def run_subprocess(argv: list[str], csv: Path | None, timeout: float) -> RunResult:
    res = RunResult("spawn " + " ".join(argv))
    env = dict(os.environ, PYTHONPATH=str(ROOT / "src") + os.pathsep + os.environ.get("PYTHONPATH", ""))
    t0 = time.perf_counter()
    try:
        p = subprocess.run([sys.executable, "-m", "strapnav.cli", *argv], capture_output=True, text=True,
                           timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        res.hang = True
        res.seconds = time.perf_counter() - t0
        return res
    res.seconds = time.perf_counter() - t0
    res.crash = p.returncode < 0
    return _judge(res, p.returncode, p.stderr, csv)


def log_task(task: dict[str, Any]) -> list[RunResult]:
    """Write one variant, run ``replay`` and ``info`` on it, delete it."""
    d = Path(task["dir"])
    rng = np.random.default_rng(task["seed"])
    base = Path(task["base"]).read_bytes()
    other = Path(task["other"]).read_bytes() if task.get("other") else None
    data, chosen = make_variant(base, task["fmt"], rng, other, task.get("kinds"))
    p = d / f"v{task['i']}.{task['ext']}"
    p.write_bytes(data)
    csv = d / f"v{task['i']}.csv"
    tag = f"[{task['i']} {Path(task['base']).name} {'+'.join(chosen)}]"
    out = []
    for argv, c in ((["replay", str(p), "-o", str(csv), "--rate", "5", "-q"], csv), (["info", str(p)], None)):
        if task.get("spawn"):
            r = run_subprocess(argv, c, task["timeout"])
        else:
            r = run_in_process(argv, c)
        r.what = f"{tag} {r.what}"
        out.append(r)
    if not task.get("keep"):
        for f in (p, csv):
            with contextlib.suppress(OSError):
                f.unlink()
    return out


# ------------------------------------------------------------------------ live
_LIVE_BASE: list[Any] = []


def _live_base(seconds: float) -> list[Any]:
    """(t_us, msg) of a short simulated flight, as a vehicle would send them."""
    if not _LIVE_BASE:
        from strapnav.io.tlog import iter_tlog
        from strapnav.sim import simulate

        res = simulate("multirotor", seed=7, duration_s=seconds, imu_rate_hz=50.0)
        with tempfile.TemporaryDirectory() as td:
            p = Path(td) / "live.tlog"
            res.write_tlog(p)
            _LIVE_BASE.extend(iter_tlog(p.read_bytes()))
    return _LIVE_BASE


def live_packets(rng: np.random.Generator, kinds: list[str], seconds: float) -> list[tuple[float, bytes]]:
    """``(send time offset s, datagram)`` of one malformed stream."""
    from pymavlink.dialects.v20 import ardupilotmega as mav2

    base = _live_base(seconds)
    mav = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    t0 = base[0][0]
    speed = 10.0 * (10.0 if "flood" in kinds else 1.0)
    reboot_at = int(rng.integers(len(base) // 4, 3 * len(base) // 4)) if "reboot" in kinds else -1
    boot_shift_us = 0
    pkts: list[tuple[float, bytes]] = []
    for k, (t, m) in enumerate(base):
        if k == reboot_at:  # the vehicle restarts: boot clock and sequence from 0
            boot_shift_us = -int(getattr(m, "time_usec", 0) or getattr(m, "time_boot_ms", 0) * 1000)
            mav.seq = 0
        with contextlib.suppress(AttributeError):
            if boot_shift_us or ("time_jump" in kinds and rng.random() < 0.02):
                jump = boot_shift_us + (int(rng.integers(-5_000_000, 5_000_000)) if rng.random() < 0.5 else 0)
                if hasattr(m, "time_usec"):
                    m.time_usec = max(0, int(m.time_usec) + jump)
                if hasattr(m, "time_boot_ms"):
                    m.time_boot_ms = max(0, min(2**32 - 1, int(m.time_boot_ms) + jump // 1000))
        if "nonfinite" in kinds and rng.random() < 0.05:
            floats = [f for f, ft in zip(m.get_fieldnames(), m.fieldtypes, strict=False) if ft == "float"]
            for f in floats[: int(rng.integers(1, max(2, len(floats) + 1)))]:
                setattr(m, f, _special_float(rng))
        if "dup_seq" in kinds and rng.random() < 0.03:
            mav.seq = (mav.seq - 1) % 256
        try:
            with np.errstate(all="ignore"):
                buf = bytearray(m.pack(mav))
        except Exception:  # noqa: BLE001 - a value the packer refuses
            continue
        if "bad_crc" in kinds and rng.random() < 0.05:
            buf[-1] ^= 0xFF
        if "wrong_len" in kinds and rng.random() < 0.05:
            buf[1] = int(rng.integers(0, 256))
        ts = (t - t0) * 1e-6 / speed
        pkts.append((ts, bytes(buf)))
        if "unknown_id" in kinds and rng.random() < 0.05:
            ln = int(rng.integers(0, 40))
            unk = bytes([0xFD, ln, 0, 0, mav.seq, 1, 1]) + struct.pack("<I", int(rng.integers(40000, 2**24)))[:3]
            pkts.append((ts, unk + rng.integers(0, 256, ln + 2, dtype=np.uint8).tobytes()))
    if "reorder" in kinds:
        for _ in range(len(pkts) // 20):
            i = int(rng.integers(0, len(pkts) - 2))
            (ta, a), (tb, bb) = pkts[i], pkts[i + 1]
            pkts[i], pkts[i + 1] = (ta, bb), (tb, a)
    if "dup_seq" in kinds:
        for i in sorted(rng.integers(0, len(pkts), len(pkts) // 30), reverse=True):
            pkts.insert(int(i), pkts[int(i)])
    return pkts


def live_task(task: dict[str, Any]) -> list[RunResult]:
    """One malformed stream to ``strapnav live`` over loopback, in process."""
    from pymavlink.dialects.v20 import ardupilotmega as mav2

    rng = np.random.default_rng(task["seed"])
    kinds = task.get("kinds") or sorted({str(rng.choice(LIVE_KINDS)) for _ in range(int(rng.integers(1, 4)))})
    pkts = live_packets(rng, kinds, task["seconds"])
    d = Path(task["dir"])
    csv = d / f"live{task['i']}.csv"
    veh = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    veh.bind(("127.0.0.1", 0))
    veh.settimeout(0.05)
    out_mode = task["i"] % 2 == 1  # the vehicle listens; live sends first (udpout:)
    if out_mode:
        conn = f"udpout:127.0.0.1:{veh.getsockname()[1]}"
        target = None
    else:
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
        probe.close()
        conn = f"udpin:127.0.0.1:{port}"
        target = ("127.0.0.1", port)
    hb = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    hb_pkt = hb.heartbeat_encode(2, 3, 0, 0, 0).pack(hb)
    stop = threading.Event()

    def vehicle() -> None:
        nonlocal target
        t_end = time.monotonic() + 15.0
        while not stop.is_set() and time.monotonic() < t_end:  # until live is heard
            if target is not None:
                with contextlib.suppress(OSError):
                    veh.sendto(hb_pkt, target)
            try:
                _, addr = veh.recvfrom(4096)
                target = addr
                break
            except (TimeoutError, OSError):
                continue
        if target is None:
            return
        t_start = time.monotonic()
        for ts, pkt in pkts:
            if stop.is_set():
                return
            wait = t_start + ts - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            with contextlib.suppress(OSError):
                veh.sendto(pkt, target)

    th = threading.Thread(target=vehicle, daemon=True)
    th.start()
    argv = ["live", conn, "-o", str(csv), "--idle-exit", "1.0", "--heartbeat-timeout", "10", "--duration",
            str(task["seconds"] + 10.0), "-q"]
    try:
        r = run_in_process(argv, csv)
    finally:
        stop.set()
        th.join(5)
        veh.close()
    r.what = f"[live {task['i']} {'+'.join(kinds)}] {r.what}"
    with contextlib.suppress(OSError):
        csv.unlink()
    return [r]


# ------------------------------------------------------------------------ the pool
def _worker(conn: Any) -> None:
    os.environ.setdefault("MPLBACKEND", "Agg")
    while True:
        try:
            task = conn.recv()
        except EOFError:
            return
        if task is None:
            return
        fn = log_task if task["type"] == "log" else live_task
        try:
            res = fn(task)
        except BaseException as exc:  # noqa: BLE001 - a fuzzer bug, not strapnav's
            res = [RunResult(f"[{task['type']} {task['i']}] fuzzer error {type(exc).__name__}: {exc}", code=99)]
        conn.send([asdict(r) for r in res])


class Pool:
    """Worker processes with a per-task watchdog (kill + replace on timeout or death)."""

    def __init__(self, jobs: int) -> None:
        self.ctx = get_context("spawn" if sys.platform == "win32" else "fork")
        self.jobs = jobs
        self.workers: list[list[Any]] = [self._start() for _ in range(jobs)]

    def _start(self) -> list[Any]:
        a, b = self.ctx.Pipe()
        p = self.ctx.Process(target=_worker, args=(b,), daemon=True)
        p.start()
        return [p, a, None, 0.0]  # process, pipe, task, deadline

    def run(self, tasks: list[dict[str, Any]], timeout: float, on_result: Any) -> None:
        todo = list(reversed(tasks))
        while todo or any(w[2] is not None for w in self.workers):
            for w in self.workers:
                if w[2] is None and todo:
                    t = todo.pop()
                    w[2], w[3] = t, time.monotonic() + timeout * (2 if t["type"] == "log" else 1)
                    w[1].send(t)
            busy = [w for w in self.workers if w[2] is not None]
            first = min(w[3] for w in busy)
            ready = connection.wait([w[1] for w in busy] + [w[0].sentinel for w in busy],
                                    timeout=max(0.0, first - time.monotonic()))
            now = time.monotonic()
            for k, w in enumerate(self.workers):
                if w[2] is None:
                    continue
                task = w[2]
                if w[1] in ready:
                    try:
                        on_result(task, [RunResult(**r) for r in w[1].recv()])
                        w[2] = None
                        continue
                    except EOFError:
                        pass
                dead = not w[0].is_alive()
                if dead or now >= w[3]:
                    code = w[0].exitcode
                    if not dead:
                        w[0].kill()
                    w[0].join(5)
                    r = RunResult(f"[{task['type']} {task['i']}] worker {'died' if dead else 'timed out'}",
                                  code=code if dead else None, crash=dead and (code or 0) < 0, hang=not dead)
                    on_result(task, [r])
                    self.workers[k] = self._start()

    def close(self) -> None:
        for w in self.workers:
            with contextlib.suppress(OSError, BrokenPipeError):
                w[1].send(None)
            w[0].join(5)
            if w[0].is_alive():
                w[0].kill()


# ------------------------------------------------------------------------ campaign
@dataclass
class Tally:
    runs: int = 0
    variants: int = 0
    spawned: int = 0
    exit_codes: Counter = field(default_factory=Counter)
    bad: list[str] = field(default_factory=list)
    kinds: Counter = field(default_factory=Counter)
    seconds: float = 0.0
    counts: Counter = field(default_factory=Counter)

    def add(self, task: dict[str, Any], results: list[RunResult]) -> None:
        self.variants += 1
        self.spawned += bool(task.get("spawn"))
        for r in results:
            self.runs += 1
            self.exit_codes[r.code] += 1
            self.seconds += r.seconds
            for flag in ("traceback", "crash", "hang", "multi_line_error", "nonfinite_csv"):
                self.counts[flag] += bool(getattr(r, flag))
            self.counts["warnings"] += bool(r.warnings)
            self.counts["with_rows"] += r.csv_rows > 0
            if r.bad:
                self.bad.append(f"{r.what}: code {r.code} tb={r.traceback} crash={r.crash} hang={r.hang} "
                                f"warn={r.warnings[:1]} multi={r.multi_line_error} nonfinite={r.nonfinite_csv}"
                                f" | {r.stderr_tail[-300:]!r}")

    def lines(self, title: str) -> list[str]:
        c = self.counts
        return [
            f"{title}: {self.variants} variants, {self.runs} runs ({self.spawned} variants as subprocesses), "
            f"exit codes {dict(sorted(self.exit_codes.items(), key=lambda kv: str(kv[0])))}",
            f"  tracebacks {c['traceback']}, crashes (negative exit) {c['crash']}, hangs {c['hang']}, "
            f"non-finite CSVs {c['nonfinite_csv']}, runs with warnings on stderr {c['warnings']}, "
            f"exit-2 runs without exactly one stderr line {c['multi_line_error']}; "
            f"bad runs {len(self.bad)}; runs that wrote a solution CSV with rows {c['with_rows']}",
        ]


def log_tasks(bases: dict[str, list[Path]], n: int, seed: int, workdir: Path, spawn_every: int,
              timeout: float) -> list[dict[str, Any]]:
    rng = np.random.default_rng(seed)
    flat = [(fmt, p) for fmt in ("bin", "tlog", "ulg") for p in bases[fmt]]
    by_fmt = {fmt: [p for p in ps] for fmt, ps in bases.items()}
    tasks = []
    for i in range(n):
        fmt, p = flat[i % len(flat)]
        others = [q for q in by_fmt[fmt] if q != p] or [p]
        ext = p.suffix.lstrip(".") if p.suffix.lower() != ".px4log" else "bin"
        tasks.append({"type": "log", "i": i, "seed": int(rng.integers(0, 2**62)), "base": str(p), "fmt": fmt,
                      "ext": ext, "other": str(others[int(rng.integers(0, len(others)))]), "dir": str(workdir),
                      "spawn": spawn_every > 0 and i % spawn_every == spawn_every - 1, "timeout": timeout})
    return tasks


def live_tasks(n: int, seed: int, workdir: Path, seconds: float) -> list[dict[str, Any]]:
    rng = np.random.default_rng(seed + 1)
    return [{"type": "live", "i": i, "seed": int(rng.integers(0, 2**62)), "dir": str(workdir), "seconds": seconds}
            for i in range(n)]


def campaign(mode: str, variants: int, streams: int, seed: int, jobs: int, timeout: float, logs: Path | None,
             spawn_every: int, live_seconds: float = 6.0, quiet: bool = False) -> dict[str, Tally]:
    """Run the fuzzer; returns the tallies per part ("logs", "live")."""
    out: dict[str, Tally] = {}
    with tempfile.TemporaryDirectory(prefix="strapnav-fuzz-") as td:
        work = Path(td)
        tasks: list[dict[str, Any]] = []
        if mode in ("logs", "all"):
            bases = make_bases(work / "bases", logs)
            if not quiet:
                print("bases: " + "; ".join(f"{fmt}: {', '.join(p.name for p in ps)}" for fmt, ps in bases.items()),
                      file=sys.stderr, flush=True)
            missing = [fmt for fmt, ps in bases.items() if not ps]
            if missing:
                raise SystemExit(f"fuzz_logs: no base log for {', '.join(missing)} (shared logs in {logs}?)")
            tasks += log_tasks(bases, variants, seed, work, spawn_every, timeout)
            out["logs"] = Tally()
        if mode in ("live", "all"):
            tasks += live_tasks(streams, seed, work, live_seconds)
            out["live"] = Tally()
        pool = Pool(jobs)
        t0 = time.monotonic()
        done = [0]

        def on_result(task: dict[str, Any], res: list[RunResult]) -> None:
            out["logs" if task["type"] == "log" else "live"].add(task, res)
            done[0] += 1
            if not quiet and done[0] % 100 == 0:
                print(f"  {done[0]}/{len(tasks)} tasks, {time.monotonic() - t0:.0f} s", file=sys.stderr, flush=True)

        try:
            pool.run(tasks, timeout, on_result)
        finally:
            pool.close()
        for t in out.values():
            t.seconds = time.monotonic() - t0
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mode", choices=("logs", "live", "all"))
    ap.add_argument("--variants", type=int, default=5100, help="log variants (default 5100)")
    ap.add_argument("--streams", type=int, default=520, help="malformed live streams (default 520)")
    ap.add_argument("--seed", type=int, default=10)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--timeout", type=float, default=60.0, help="per-run timeout [s] (default 60)")
    ap.add_argument("--spawn-every", type=int, default=40, help="every Nth variant as a subprocess (0: none)")
    ap.add_argument("--logs", type=Path, default=DEFAULT_LOGS, help="shared logs folder for the base slices")
    ap.add_argument("--json", type=Path, help="also write the tallies and bad runs as JSON")
    a = ap.parse_args(argv)
    t0 = time.monotonic()
    res = campaign(a.mode, a.variants, a.streams, a.seed, a.jobs, a.timeout, a.logs, a.spawn_every)
    bad = 0
    for name, t in res.items():
        for line in t.lines(name):
            print(line)
        for b in t.bad[:20]:
            print("   BAD", b)
        bad += len(t.bad)
    print(f"wall {time.monotonic() - t0:.0f} s with {a.jobs} workers")
    if a.json:
        a.json.write_text(json.dumps({k: {"variants": t.variants, "runs": t.runs, "counts": dict(t.counts),
                                          "exit_codes": {str(c): v for c, v in t.exit_codes.items()},
                                          "bad": t.bad} for k, t in res.items()}, indent=1))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
