#!/usr/bin/env python3
"""Is the live dashboard responsive at 6000 rpm?

Runs the emulator in this process at 6000 rpm in real time on a virtual bus,
a bench client and the dashboard model beside it, and measures for
``--seconds``: engine cycles and frames per second received by the bench,
the time to take a snapshot and render the dashboard (what each redraw
costs), and how stale the newest report is when a redraw happens.

    scripts/bench_dashboard.py [--seconds 10] [--rpm 6000] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import io
import json
import statistics
import sys
import threading
import time
import uuid

import can
from rich.console import Console
from rich.table import Table

from bench_tool.client import BenchClient
from bench_tool.dashboard import DashboardModel, render
from ecu_emulator.can_node import CanNode
from ecu_emulator.ecu import Ecu, EcuConfig


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--rpm", type=float, default=6000.0)
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    channel = f"bench-dash-{uuid.uuid4().hex[:8]}"
    stop = threading.Event()
    sink = Console(file=io.StringIO(), width=160)
    render_ms, stale_ms = [], []
    with can.Bus(interface="virtual", channel=channel) as ecu_bus, \
            can.Bus(interface="virtual", channel=channel) as bench_bus:
        node = CanNode(Ecu(EcuConfig(n_engine_rpm=args.rpm), seed=1), ecu_bus)
        thread = threading.Thread(target=node.run, args=(stop,), kwargs={"speed": 1.0}, daemon=True)
        thread.start()
        with BenchClient(bench_bus) as client:
            client.set_operating_point(n_engine_rpm=args.rpm, t_inj_us=4500, u_supply_V=12.0,
                                       p_gas_bar=9.3, T_coil_degC=58.7)
            model = DashboardModel(client).start()
            frames0, cycles0 = client.frames_rx, node.stats.cycles
            t0 = time.monotonic()
            while time.monotonic() - t0 < args.seconds:
                time.sleep(0.25)                      # the monitor's redraw period
                t = time.perf_counter()
                snap = model.snapshot()
                sink.print(render(snap))
                render_ms.append((time.perf_counter() - t) * 1e3)
                newest = max((r.rx_time for r in snap.latest.values() if r), default=None)
                if newest is not None:
                    stale_ms.append((time.monotonic() - newest) * 1e3)
            elapsed = time.monotonic() - t0
            frames = client.frames_rx - frames0
            cycles = node.stats.cycles - cycles0
            model.stop()
        stop.set()
        thread.join(timeout=5)
    expected = args.rpm / 120.0
    result = {
        "rpm": args.rpm, "seconds": elapsed, "cycles_per_s": cycles / elapsed,
        "cycles_per_s_expected": expected, "frames_per_s": frames / elapsed,
        "render_ms_median": statistics.median(render_ms), "render_ms_max": max(render_ms),
        "report_age_ms_median": statistics.median(stale_ms) if stale_ms else None,
        "report_age_ms_max": max(stale_ms) if stale_ms else None, "overruns": node.stats.overruns,
    }
    table = Table(title=f"Dashboard at {args.rpm:.0f} rpm, real time, {elapsed:.1f} s")
    table.add_column("measure")
    table.add_column("value", justify="right")
    table.add_row("engine cycles per s (expected)", f"{result['cycles_per_s']:.1f} ({expected:.1f})")
    table.add_row("frames per s received by the bench", f"{result['frames_per_s']:.0f}")
    table.add_row("snapshot + render per redraw, median / max (ms)",
                  f"{result['render_ms_median']:.1f} / {result['render_ms_max']:.1f}")
    table.add_row("age of the newest report at a redraw, median / max (ms)",
                  f"{result['report_age_ms_median']:.0f} / {result['report_age_ms_max']:.0f}")
    table.add_row("emulator overruns", str(result["overruns"]))
    Console(width=120).print(table)
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(result, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
