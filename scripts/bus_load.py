#!/usr/bin/env python3
"""Worst-case CAN bus load of the contract in ``dbc/cng_injector.dbc``.

Every message's frame rate comes from the DBC itself:

- ``GenMsgSendType`` Cyclic: ``1000 / GenMsgCycleTime`` frames/s;
- CyclicAndEvent: the cyclic rate plus ``1000 / GenMsgDelayTime`` (the event
  part at the fastest spacing the sender is allowed);
- Event with ``EventTrigger`` PerInjection (per-cylinder reports): one frame
  per injection, ``cylinders * rpm / 120`` frames/s (four-stroke: every
  cylinder injects once per two revolutions);
- any other Event: ``1000 / GenMsgDelayTime``, i.e. the sender at its minimum
  spacing. This is the stated, deliberately pessimistic rate assumed for bench
  requests; a frame sent faster is a flood the receiver may reject.

Frame length is the worst case with bit stuffing for classic CAN, including
the 3-bit interframe space: ``47 + 8n + floor((34 + 8n - 1) / 4)`` bits for an
11-bit identifier (``67 + 8n + floor((54 + 8n - 1) / 4)`` for 29-bit), with
``n`` data bytes.

Usage::

    scripts/bus_load.py [--rpm 6000] [--cylinders 4] [--bitrate 500000]
                        [--real-ecu] [--out FILE.json]

Prints a table per message and the total; exits 1 if the load is above 30 %,
2 on a usage or input error.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

DEFAULT_DBC = Path(__file__).resolve().parent.parent / "dbc" / "cng_injector.dbc"
LOAD_LIMIT = 0.30
"""Highest acceptable worst-case bus load (fraction of the bit rate)."""


class BusLoadError(Exception):
    """A user-caused problem (bad file, bad argument): one clear message."""


@dataclass(frozen=True)
class MessageLoad:
    """Worst-case load contribution of one DBC message."""

    name: str
    frame_id: int
    sender: str
    send_type: str
    basis: str
    """How the rate was obtained, in words."""
    rate_hz: float
    """Frames per second."""
    bits_per_frame: int
    """Worst-case frame length with stuff bits and interframe space, bits."""
    bits_per_s: float
    load: float
    """Fraction of the bit rate (0..1)."""


def frame_bits_worst_case(n_bytes: int, extended: bool = False) -> int:
    """Worst-case length in bits of one classic CAN data frame.

    Includes stuff bits (worst case) and the 3-bit interframe space.
    ``n_bytes``: data length 0..8.
    """
    if not 0 <= n_bytes <= 8:
        raise BusLoadError(f"classic CAN data length must be 0..8 bytes, got {n_bytes}")
    if extended:
        return 67 + 8 * n_bytes + (54 + 8 * n_bytes - 1) // 4
    return 47 + 8 * n_bytes + (34 + 8 * n_bytes - 1) // 4


def _attr(db, message, name: str):
    """Value of a message attribute (enum attributes as their label), else its default."""
    attrs = message.dbc.attributes if message.dbc is not None else {}
    definition = db.dbc.attribute_definitions.get(name) if db.dbc is not None else None
    if name in attrs:
        value = attrs[name].value
    elif definition is not None:
        value = definition.default_value
    else:
        return None
    if definition is not None and definition.type_name == "ENUM" and isinstance(value, int):
        value = definition.choices[value]
    return value


def _message_rate(db, message, rpm: float, cylinders: int) -> tuple[float, str]:
    """Frames/s of ``message`` and how it was obtained."""
    send_type = message.send_type or _attr(db, message, "GenMsgSendType")
    cycle_ms = message.cycle_time or 0
    delay_ms = _attr(db, message, "GenMsgDelayTime") or 0
    trigger = _attr(db, message, "EventTrigger") or "None"
    if send_type == "Cyclic":
        if cycle_ms <= 0:
            raise BusLoadError(f"{message.name}: cyclic but GenMsgCycleTime is not set")
        return 1000.0 / cycle_ms, f"cyclic {cycle_ms} ms"
    if send_type == "CyclicAndEvent":
        if cycle_ms <= 0 or delay_ms <= 0:
            raise BusLoadError(
                f"{message.name}: CyclicAndEvent needs GenMsgCycleTime and GenMsgDelayTime")
        return (1000.0 / cycle_ms + 1000.0 / delay_ms,
                f"{cycle_ms} ms + event/{delay_ms} ms")
    if send_type == "Event":
        if trigger == "PerInjection":
            return cylinders * rpm / 120.0, "per injection"
        if delay_ms <= 0:
            raise BusLoadError(f"{message.name}: event message without GenMsgDelayTime")
        return 1000.0 / delay_ms, f"event/{delay_ms} ms (assumed)"
    raise BusLoadError(f"{message.name}: unknown GenMsgSendType {send_type!r}")


def compute_bus_load(dbc_path: str | Path = DEFAULT_DBC, rpm: float = 6000.0,
                     cylinders: int = 4, bitrate: int = 500_000,
                     include_emulator_only: bool = True) -> dict:
    """Worst-case bus load of every message in the DBC and the total.

    ``rpm``: engine speed, rev/min; ``cylinders``: cylinders reporting per engine
    cycle; ``bitrate``: bit/s; ``include_emulator_only``: False leaves out
    messages a real ECU does not send (``EmulatorOnly`` = Yes).
    Returns a JSON-ready dict; ``total_load`` and each ``load`` are fractions.
    """
    import cantools  # imported here so --help works without the venv

    if rpm < 0 or not math.isfinite(rpm):
        raise BusLoadError(f"--rpm must be a finite number >= 0, got {rpm}")
    if cylinders < 1:
        raise BusLoadError(f"--cylinders must be >= 1, got {cylinders}")
    if bitrate <= 0:
        raise BusLoadError(f"--bitrate must be > 0 bit/s, got {bitrate}")
    path = Path(dbc_path)
    try:
        db = cantools.database.load_file(str(path), strict=True)
    except FileNotFoundError:
        raise BusLoadError(f"DBC file not found: {path}") from None
    except Exception as exc:  # any parse error of a user-given file
        raise BusLoadError(f"cannot load DBC {path}: {exc}") from None

    rows: list[MessageLoad] = []
    for message in sorted(db.messages, key=lambda m: m.frame_id):
        if not include_emulator_only and _attr(db, message, "EmulatorOnly") == "Yes":
            continue
        rate, basis = _message_rate(db, message, rpm, cylinders)
        bits = frame_bits_worst_case(message.length, message.is_extended_frame)
        rows.append(MessageLoad(
            name=message.name, frame_id=message.frame_id,
            sender=", ".join(message.senders), send_type=message.send_type or "",
            basis=basis, rate_hz=rate, bits_per_frame=bits,
            bits_per_s=rate * bits, load=rate * bits / bitrate))
    total_bits = sum(r.bits_per_s for r in rows)
    total_load = total_bits / bitrate
    return {
        "dbc": str(path),
        "rpm": rpm,
        "cylinders": cylinders,
        "bitrate": bitrate,
        "include_emulator_only": include_emulator_only,
        "limit": LOAD_LIMIT,
        "messages": [asdict(r) for r in rows],
        "total_frames_per_s": sum(r.rate_hz for r in rows),
        "total_bits_per_s": total_bits,
        "total_load": total_load,
        "ok": total_load <= LOAD_LIMIT,
    }


def print_report(result: dict) -> None:
    """Print the per-message table and the total (rich if available)."""
    title = (f"Worst-case bus load at {result['rpm']:g} rpm, {result['cylinders']} cylinders, "
             f"{result['bitrate'] / 1000:g} kbit/s")
    total = (f"total {result['total_frames_per_s']:.1f} frames/s, "
             f"{result['total_bits_per_s']:.0f} bit/s = {100 * result['total_load']:.2f} % "
             f"(limit {100 * result['limit']:.0f} %): {'OK' if result['ok'] else 'ABOVE LIMIT'}")
    try:
        from rich.console import Console
        from rich.table import Table
    except ImportError:  # plain fallback keeps the script usable anywhere
        print(title)
        for m in result["messages"]:
            print(f"0x{m['frame_id']:03X} {m['name']:<22} {m['rate_hz']:8.2f}/s "
                  f"{m['bits_per_frame']:4d} bit {100 * m['load']:6.2f} %  {m['basis']}")
        print(total)
        return
    table = Table(title=title, caption="per injection = cylinders x rpm / 120; "
                  "event/N ms = sender at its minimum spacing GenMsgDelayTime")
    for col, justify in (("ID", "right"), ("Message", "left"), ("Sender", "left"),
                         ("Rate basis", "left"), ("Frames/s", "right"),
                         ("Bits/frame", "right"), ("bit/s", "right"), ("Load %", "right")):
        table.add_column(col, justify=justify, no_wrap=True)
    for m in result["messages"]:
        table.add_row(f"0x{m['frame_id']:03X}", m["name"], m["sender"], m["basis"],
                      f"{m['rate_hz']:.2f}", str(m["bits_per_frame"]),
                      f"{m['bits_per_s']:.0f}", f"{100 * m['load']:.2f}")
    table.add_section()
    table.add_row("", "TOTAL", "", "", f"{result['total_frames_per_s']:.1f}", "",
                  f"{result['total_bits_per_s']:.0f}", f"{100 * result['total_load']:.2f}")
    console = Console(width=max(Console().width, 110))
    console.print(table)
    console.print(total, style="green" if result["ok"] else "bold red")


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point; returns the exit code (0 ok, 1 above limit, 2 error)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dbc", default=str(DEFAULT_DBC), help="DBC file (default: %(default)s)")
    parser.add_argument("--rpm", type=float, default=6000.0, help="engine speed, rev/min (default 6000)")
    parser.add_argument("--cylinders", type=int, default=4, help="number of cylinders (default 4)")
    parser.add_argument("--bitrate", type=int, default=500_000, help="bit/s (default 500000)")
    parser.add_argument("--real-ecu", action="store_true",
                        help="leave out emulator-only messages (EmulatorOnly = Yes)")
    parser.add_argument("--out", metavar="FILE.json", help="also write the result as JSON")
    args = parser.parse_args(argv)
    try:
        result = compute_bus_load(args.dbc, rpm=args.rpm, cylinders=args.cylinders,
                                  bitrate=args.bitrate, include_emulator_only=not args.real_ecu)
    except BusLoadError as exc:
        print(f"bus_load: error: {exc}", file=sys.stderr)
        return 2
    print_report(result)
    if args.out:
        try:
            Path(args.out).write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
        except OSError as exc:
            print(f"bus_load: error: cannot write {args.out}: {exc.strerror}", file=sys.stderr)
            return 2
    return 0 if result["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
