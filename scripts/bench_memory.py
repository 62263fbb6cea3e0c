#!/usr/bin/env python3
"""Memory benchmark: the emulator on a virtual bus for one simulated hour at 6000 rpm.

The ECU (``CanNode`` around the real ``Ecu``) runs as fast as possible on a
python-can ``virtual`` bus, with a ``BenchClient`` in the same process that
sends heartbeats and the operating point and consumes every cycle report, so
every frame is encoded, sent, received, checked and decoded.

Peak RSS (``getrusage`` ``ru_maxrss``) is taken at the start (after a warm-up,
so that imports, JIT compilation and first allocations are not counted as
growth) and at the end; the growth must stay under 10 %. Current RSS is
sampled along the way to show the curve.

Usage::

    scripts/bench_memory.py [--hours 1] [--rpm 6000] [--warmup-cycles 500] [--out FILE.json]

One hour at 6000 rpm is 180 000 engine cycles (about 10 min at ~3 ms per
cycle). Prints cycles/s, frames/s and the RSS figures; exits 1 if the growth
is 10 % or more, 2 on a usage error.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import threading
import time
import uuid
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

GROWTH_LIMIT = 0.10


def rss_now_mib() -> float:
    """Current resident set size [MiB] (Linux /proc)."""
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * resource.getpagesize() / 2**20


def rss_peak_mib() -> float:
    """Peak resident set size so far [MiB] (ru_maxrss is in KiB on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--hours", type=float, default=1.0, help="simulated hours (default 1)")
    parser.add_argument("--rpm", type=float, default=6000.0, help="engine speed (default 6000)")
    parser.add_argument("--t-inj-us", type=float, default=None,
                        help="injection duration (default: the Ecu's own)")
    parser.add_argument("--warmup-cycles", type=int, default=500)
    parser.add_argument("--samples", type=int, default=20, help="RSS samples along the run")
    parser.add_argument("--out", type=Path, help="write the results as JSON")
    args = parser.parse_args(argv)
    if not args.hours > 0 or not 0 < args.rpm <= 8000 or args.warmup_cycles < 1:
        print("bench_memory: --hours must be > 0, --rpm in (0, 8000], --warmup-cycles >= 1",
              file=sys.stderr)
        return 2

    import can
    from bench_tool.client import BenchClient
    from ecu_emulator.can_node import CanNode
    from ecu_emulator.ecu import Ecu

    cycles_total = int(round(args.hours * 3600.0 * args.rpm / 120.0))
    channel = f"bench-memory-{uuid.uuid4().hex}"
    node_bus = can.Bus(interface="virtual", channel=channel)
    bench_bus = can.Bus(interface="virtual", channel=channel)
    ecu = Ecu(seed=0)
    node = CanNode(ecu, node_bus)
    stop = threading.Event()
    node_thread = threading.Thread(target=node.run, args=(stop,), kwargs={"speed": None},
                                   name="ecu", daemon=True)
    node_thread.start()
    client = BenchClient(bench_bus)
    op = {"n_engine_rpm": args.rpm}
    if args.t_inj_us is not None:
        op["t_inj_us"] = args.t_inj_us
    else:
        op["t_inj_us"] = ecu.t_inj_us
    client.set_operating_point(**op)
    consumed = {"cycles": 0, "last": None}

    def consume():
        try:
            for cycle in client.cycle_reports(timeout_s=5.0):
                consumed["cycles"] += 1
                consumed["last"] = cycle.engine_cycle
                if stop.is_set():
                    return
        except Exception as exc:  # noqa: BLE001 - reported below
            consumed["error"] = repr(exc)

    consumer = threading.Thread(target=consume, name="consumer", daemon=True)
    consumer.start()

    # the node runs freely; wait for the warm-up, then measure to the end
    def cycles_done() -> int:
        return node.stats.cycles

    while cycles_done() < args.warmup_cycles:
        time.sleep(0.05)
    start_cycles = cycles_done()
    start_peak, start_rss = rss_peak_mib(), rss_now_mib()
    t0 = time.monotonic()
    frames0 = node.stats.frames_tx
    target = start_cycles + cycles_total
    samples = []
    every = max(1, cycles_total // max(1, args.samples))
    next_sample = start_cycles + every
    print(f"warm-up done after {start_cycles} cycles: peak RSS {start_peak:.1f} MiB, "
          f"RSS {start_rss:.1f} MiB; running {cycles_total} cycles "
          f"({args.hours:g} h at {args.rpm:g} rpm)", flush=True)
    while True:
        n = cycles_done()
        if n >= next_sample or n >= target:
            dt = time.monotonic() - t0
            samples.append({"cycles": n - start_cycles, "wall_s": round(dt, 2),
                            "rss_mib": round(rss_now_mib(), 2), "peak_rss_mib": round(rss_peak_mib(), 2)})
            print(f"  {n - start_cycles:>7d} cycles  {dt:7.1f} s  {(n - start_cycles) / dt:6.0f} cycles/s"
                  f"  RSS {samples[-1]['rss_mib']:.1f} MiB  peak {samples[-1]['peak_rss_mib']:.1f} MiB",
                  flush=True)
            next_sample += every
        if n >= target or not node_thread.is_alive():
            break
        time.sleep(0.2)
    wall = time.monotonic() - t0
    stop.set()
    node_thread.join(timeout=10)
    consumer.join(timeout=10)
    end_peak, end_rss = rss_peak_mib(), rss_now_mib()
    cycles = cycles_done() - start_cycles
    frames = node.stats.frames_tx - frames0
    growth = (end_peak - start_peak) / start_peak
    result = {
        "hours": args.hours, "rpm": args.rpm, "cycles": cycles, "wall_s": round(wall, 2),
        "cycles_per_s": round(cycles / wall, 1), "frames_tx_per_s": round(frames / wall, 1),
        "client_cycles_consumed": consumed["cycles"], "client_rx_errors": dict(client.rx_errors),
        "client_dropped_cycles": client.dropped_cycles, "node_rejected": node.stats.rejected_total,
        "node_tx_errors": node.stats.tx_errors,
        "node_safe_state_entries": node.stats.safe_state_entries, "node_overruns": node.stats.overruns,
        "peak_rss_start_mib": round(start_peak, 2), "peak_rss_end_mib": round(end_peak, 2),
        "rss_start_mib": round(start_rss, 2), "rss_end_mib": round(end_rss, 2),
        "peak_rss_growth": round(growth, 4), "ok": growth < GROWTH_LIMIT, "samples": samples,
        "consumer_error": consumed.get("error"),
    }
    client.close()
    node_bus.shutdown()
    bench_bus.shutdown()
    print(f"cycles {cycles} in {wall:.1f} s: {result['cycles_per_s']} cycles/s, "
          f"{result['frames_tx_per_s']} frames/s sent; client consumed {consumed['cycles']} cycles "
          f"(dropped {client.dropped_cycles}, rx errors {sum(client.rx_errors.values())}); "
          f"node rejected {sum(node.stats.rejected_total.values())} frames, "
          f"safe-state entries {node.stats.safe_state_entries}")
    print(f"peak RSS start {start_peak:.1f} MiB, end {end_peak:.1f} MiB: growth {growth * 100:+.1f} % "
          f"(limit {GROWTH_LIMIT * 100:.0f} %) -> {'OK' if result['ok'] else 'TOO MUCH'}")
    if args.out:
        args.out.write_text(json.dumps(result, indent=2))
    return 0 if result["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
