"""Latency of ``strapnav live``: socket arrival of a packet -> its fused output row.

    python scripts/bench_live.py [--seconds 15] [--imu-rate 400] [--rate 50]

A simulated flight (IMU at --imu-rate) is played in real time by ``strapnav stream`` in
a separate process onto 127.0.0.1; this process receives it with the live link layer
(:class:`strapnav.io.live.Link`) and fuses it with :class:`strapnav.pipeline.live.LiveFusion`,
as ``strapnav live`` does. For every packet that produces or changes an output row, the
time from the socket read (``perf_counter_ns`` right after ``recvfrom``) to the row is
recorded. Baseline measured in the same run: arrival -> the packet parsed into a
pymavlink message (what any MAVLink ground station pays), printed as a ratio.
Also: arrival -> row *final* (the row is final when the next IMU sample arrives; this
is what the CSV and --forward get).

    python scripts/bench_live.py --throughput [--seconds 40] [--imu-rate 100] [--repeat 3]

``--throughput``: no network. The flight's packets (read back from its tlog) go through
``LiveFusion`` as fast as it takes them, and the same samples in the pipeline's order
through the streaming :class:`~strapnav.pipeline.stream.Navigator` alone (the baseline,
in the same run: the filter without the message mapping, ordering and re-run window).
Prints IMU samples per second of CPU (best of ``--repeat``), the ratio, and how many
times real time that is at ``--imu-rate``.
"""

from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from strapnav.io.live import Link, parse_connection
from strapnav.pipeline.live import LiveFusion, warm_up
from strapnav.sim import simulate


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _throughput(seconds: float, imu_rate: float, rate: float, repeat: int) -> int:
    from strapnav.io.tlog import iter_tlog, read_tlog
    from strapnav.pipeline.stream import Navigator, feed

    res = simulate("multirotor", seed=1, duration_s=seconds, imu_rate_hz=imu_rate)
    with tempfile.TemporaryDirectory() as d:
        tlog = Path(d) / "bench.tlog"
        res.write_tlog(tlog)
        msgs = list(iter_tlog(tlog.read_bytes()))
        log = read_tlog(tlog)
    warm_up()

    def live() -> None:
        fus = LiveFusion(rate_hz=rate, on_final=lambda row: None)
        for t_unix, msg in msgs:
            fus.add(msg, t_unix)
        fus.finish()

    def navigator() -> None:
        feed(Navigator(rate_hz=rate, use_mag=True), log)

    best: dict[str, float] = {}
    for _ in range(repeat):  # alternated, so that a drift of the machine hits both
        for name, fn in (("navigator", navigator), ("live", live)):
            t0 = time.process_time()
            fn()
            best[name] = min(best.get(name, float("inf")), time.process_time() - t0)
    n = len(log.imu)
    print(f"{len(msgs)} packets, {n} IMU samples ({seconds:g} s at {imu_rate:g} Hz), best of {repeat}, CPU time")
    for name, label in (("live", "LiveFusion (strapnav live)"), ("navigator", "baseline: Navigator alone")):
        sps = n / best[name]
        print(f"{label:30s} {best[name]:7.3f} s  {sps:9,.0f} IMU samples/s  {sps / imu_rate:6.1f}x real time")
    print(f"LiveFusion / Navigator time: {best['live'] / best['navigator']:.2f}x")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--imu-rate", type=float, default=400.0)
    ap.add_argument("--rate", type=float, default=50.0, help="output rate (Hz)")
    ap.add_argument("--throughput", action="store_true", help="CPU throughput without a network (see above)")
    ap.add_argument("--repeat", type=int, default=3, help="--throughput: runs of each; the best is reported")
    args = ap.parse_args()
    if args.throughput:
        return _throughput(args.seconds, args.imu_rate, args.rate, args.repeat)

    res = simulate("multirotor", seed=1, duration_s=args.seconds + 2.0, imu_rate_hz=args.imu_rate)
    with tempfile.TemporaryDirectory() as d:
        tlog = Path(d) / "bench.tlog"
        res.write_tlog(tlog)
        port = _free_port()
        link = Link(parse_connection(f"udpin:127.0.0.1:{port}"))
        warm_up()
        parse_ns: list[int] = []
        final_ns: list[int] = []
        cur_arrival = [0]

        def on_final(row) -> None:  # noqa: ANN001
            final_ns.append(time.perf_counter_ns() - cur_arrival[0])

        fus = LiveFusion(rate_hz=args.rate, on_final=on_final, record_latency=True)
        stream = subprocess.Popen(
            [sys.executable, "-m", "strapnav.cli", "stream", str(tlog), f"udpout:127.0.0.1:{port}", "-q"],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        t_last: float | None = None
        n_msgs = 0
        hb_sent = False
        t0 = time.monotonic()
        try:
            while time.monotonic() - t0 < args.seconds + 40:
                batch = link.recv(0.05)
                now = time.monotonic()
                if t_last is not None and now - t_last > 1.0:
                    break  # the stream has ended
                if fus.vehicle_sysid is not None and not hb_sent:
                    # a ground station speaks: the stand-in starts playback
                    link.send(link.dialect.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
                    hb_sent = True
                for t_ns, t_unix, msg in batch:
                    parse_ns.append(time.perf_counter_ns() - t_ns)
                    cur_arrival[0] = t_ns
                    fus.add(msg, t_unix, t_ns)
                    n_msgs += 1
                    t_last = now
        finally:
            stream.wait(timeout=60)
            link.close()
        fus.finish()
    lat = np.asarray(fus.stats.latency_ns, dtype=np.float64) * 1e-3
    base = np.asarray(parse_ns, dtype=np.float64) * 1e-3
    fin = np.asarray(final_ns[:-1], dtype=np.float64) * 1e-3
    imu = fus.stats.messages.get("HIGHRES_IMU", 0)
    span = (fus.stats.last_row.t_us - fus.stats.first_t_us) * 1e-6 if fus.stats.last_row else 0.0
    print(f"{n_msgs} packets, {imu} HIGHRES_IMU (sent at {args.imu_rate:g} Hz, real time), {span:.1f} s of rows, "
          f"{fus.stats.rows} rows at {args.rate:g} Hz, {fus.stats.seq_lost} lost, {fus.stats.reordered} re-run steps")
    for name, a in (("arrival -> row produced", lat), ("next IMU arrival -> previous row final", fin),
                    ("baseline: arrival -> packet parsed", base)):
        print(f"{name:40s} median {np.median(a):8.1f} us   p99 {np.percentile(a, 99):8.1f} us   n={a.size}")
    print(f"ratio to baseline (median): produced {np.median(lat) / np.median(base):.1f}x, "
          f"final {np.median(fin) / np.median(base):.1f}x")
    ok = float(np.median(lat)) < 1000.0
    print(f"target median < 1 ms: {'met' if ok else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
