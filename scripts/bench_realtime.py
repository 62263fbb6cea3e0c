#!/usr/bin/env python3
"""Does the emulator process keep real time at 6000 rpm?

Starts ``ecu-emulator`` as its own process in real time (``--speed 1``, the
default), serving its virtual bus on 127.0.0.1, connects a bench client over
python-can-remote from this process, sets the operating point at ``--rpm``
and counts, for ``--seconds``, the complete engine cycles (all four
cylinders) that reach the bench, the gaps between them, and the overruns the
emulator logs (a cycle computed more than one cycle period late: it sets
``ST_F_Overrun`` and restarts its schedule; warm-up included).

    scripts/bench_realtime.py [--seconds 20] [--rpm 6000] [--out FILE.json]

Exit codes: 0 measured, 1 the emulator did not start or answer, 2 usage.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import can
from rich.console import Console
from rich.table import Table

from bench_tool.client import BenchClient, NoEcuResponse

REPO = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--rpm", type=float, default=6000.0)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    if not args.seconds > 0 or not 100 <= args.rpm <= 8000:
        print("bench_realtime: --seconds must be > 0 and --rpm within 100-8000", file=sys.stderr)
        return 2
    log = tempfile.TemporaryFile("w+")     # the emulator's log (a pipe could fill and block it)
    proc = subprocess.Popen([sys.executable, "-m", "ecu_emulator.cli", "--interface", "virtual",
                             "--channel", "realtime", "--serve-remote", "127.0.0.1:0",
                             "--log-level", "warning"],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=log, text=True)
    try:
        m = re.search(r"(ws://127\.0\.0\.1:\d+/)", proc.stdout.readline())
        if not m:
            log.seek(0)
            print(f"bench_realtime: the emulator did not start: {log.read()}", file=sys.stderr)
            return 1
        bus = can.Bus(interface="remote", channel=m.group(1))
        client = BenchClient(bus)
        try:
            res = _measure(client, args)
        except NoEcuResponse as exc:
            print(f"bench_realtime: {exc}", file=sys.stderr)
            return 1
        finally:
            client.close()
            bus.shutdown()
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    # the emulator logs every overrun ("overrun: cycle X ms late"), warm-up included
    log.seek(0)
    late = [float(m.group(1)) for m in re.finditer(r"overrun: cycle ([0-9.]+) ms late",
                                                    log.read())]
    res["overruns_logged"] = len(late)
    res["overrun_late_ms"] = late
    _print(res, args)
    return 0


def _print(res: dict, args) -> None:
    t = Table(title=f"emulator process in real time at {args.rpm:.0f} rpm, {res['seconds']:.0f} s")
    for col in ("cycles/s", "target", "real-time fraction", "gap median", "gap p99",
                "overruns (ms late)"):
        t.add_column(col, justify="right")
    late = ", ".join(f"{v:.0f}" for v in res["overrun_late_ms"][:5])
    t.add_row(f"{res['cycles_per_s']:.1f}", f"{res['target_cycles_per_s']:.1f}",
              f"{res['real_time_fraction']:.3f}", f"{res['gap_median_ms']:.1f} ms",
              f"{res['gap_p99_ms']:.1f} ms",
              f"{res['overruns_logged']} ({late})" if late else "0")
    Console().print(t)
    if args.out:
        args.out.write_text(json.dumps(res, indent=1))


def _measure(client: BenchClient, args) -> dict:
    client.set_operating_point(n_engine_rpm=args.rpm, t_inj_us=4500.0, u_supply_V=13.5,
                               p_gas_bar=8.0, T_coil_degC=20.0)
    period_s = 120.0 / args.rpm                     # four-stroke: one injection per 2 revs
    reports = client.cycle_reports()
    for _ in range(20):                             # warm-up: JIT, first schedule
        next(reports)
    client.clear_faults()
    n, gaps, t_prev = 0, [], None
    t0 = time.monotonic()
    for cycle in reports:
        now = time.monotonic()
        if len(cycle.cylinders) == 4:
            n += 1
            if t_prev is not None:
                gaps.append(now - t_prev)
            t_prev = now
        if now - t0 >= args.seconds:
            break
    wall = time.monotonic() - t0
    flags = client.status().active_flags
    gaps.sort()
    res = {"rpm": args.rpm, "seconds": wall, "cycles": n, "cycles_per_s": n / wall,
           "target_cycles_per_s": 1.0 / period_s, "real_time_fraction": n / wall * period_s,
           "gap_median_ms": 1e3 * gaps[len(gaps) // 2] if gaps else None,
           "gap_p99_ms": 1e3 * gaps[int(0.99 * (len(gaps) - 1))] if gaps else None,
           "overrun_flagged": "Overrun" in flags, "flags": sorted(flags)}
    return res


if __name__ == "__main__":
    sys.exit(main())
