"""Command-line front of the measured-data loop: ``simulate-measurement`` and ``identify``.

``add_identify_subcommands(subparsers)`` adds both subcommands to an
argparse sub-parser set; each sets ``handler`` to a function
``(args, console) -> exit code``. Exit codes (as ``bench-tool``): 0 success,
2 bad input (file, argument) with one line on stderr, never a traceback.

Usage::

    bench-tool simulate-measurement --effect NAME|none --strength S --events N --seed K \\
        --out FILE.csv [--no-lift] [--noise-current-A 0.005] [--noise-lift-m 1e-6]
    bench-tool identify FILE... [--validate FILE...] [--report DIR] [--json]
        [--list-effects] [--lut OUT [--lut-quick]] [--model injector|msl-solenoid]
        [--prior FILE.json]
        [--set NAME=VALUE ...] [--free NAME,...] [--no-lift] [--no-progress]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from .argtypes import int_at_least

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_BAD_INPUT = 2


#: ``identify.model.DRIVES``, written out so that building the parser imports no
#: plant (tests/test_identify_cli.py checks that the two agree)
DRIVE_CHOICES = ("recorded", "sense-stage", "pattern")


def _finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


def _non_negative(text: str) -> float:
    value = _finite_float(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 0")
    return value


_positive_int = int_at_least(1)



def add_identify_subcommands(subparsers) -> None:
    """Add ``simulate-measurement`` and ``identify`` to ``subparsers`` (from add_subparsers)."""
    from ecu_emulator.plant import EFFECTS

    sim = subparsers.add_parser(
        "simulate-measurement",
        help="write an emulated bench recording (the plant with an undeclared effect + noise)",
        description="Emulated bench recording in measurement CSV v1. The effect is not named in "
                    "the file; the truth goes to FILE.truth.json next to it.")
    sim.add_argument("--effect", required=True, choices=("none",) + tuple(EFFECTS),
                     help="effect of the library in the truth plant, or none")
    sim.add_argument("--strength", type=_non_negative, default=0.0,
                     help="effect strength in the effect's unit (see identify --list-effects)")
    sim.add_argument("--events", type=_positive_int, default=12, help="number of events")
    sim.add_argument("--seed", type=int, default=0, help="random seed")
    sim.add_argument("--out", required=True, help="output file (.csv or .csv.gz)")
    sim.add_argument("--no-lift", action="store_true", help="no lift column (in-engine data)")
    sim.add_argument("--noise-current-A", type=_non_negative, default=0.005,
                     help="current noise RMS [A] (default 0.005)")
    sim.add_argument("--noise-lift-m", type=_non_negative, default=1e-6,
                     help="lift noise RMS [m] (default 1e-6)")
    sim.add_argument("--spread", type=_non_negative, default=0.03,
                     help="relative manufacturing spread of the truth injector's parameters "
                          "(default 0.03)")
    sim.set_defaults(handler=cmd_simulate_measurement)

    ide = subparsers.add_parser(
        "identify",
        help="fit the plant model to recordings, diagnose the residual, add missing effects",
        description="Fit the paper's model to measured events, diagnose the residual, test the "
                    "library of candidate effects on held-out data, add what pays, report before "
                    "and after.")
    ide.add_argument("files", nargs="*", metavar="FILE", help="measurement files (CSV v1, or MDF4 with --channels)")
    ide.add_argument("--validate", nargs="+", default=[], metavar="FILE",
                     help="held-out files (default: every third event of FILE...)")
    ide.add_argument("--report", metavar="DIR", help="write report.md, plots and result.json here")
    ide.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    ide.add_argument("--list-effects", action="store_true", help="list the candidate effects")
    ide.add_argument("--lut", metavar="OUT", help="write the controller's base-value table "
                                                   "computed from the corrected model")
    ide.add_argument("--lut-quick", action="store_true",
                     help="calibrate --lut on a 2 x 2 x 2 grid with a coarse search (a smoke "
                          "test; default: the shipped table's grid, some minutes)")
    ide.add_argument("--model", default="injector", choices=("injector", "msl-solenoid"),
                     help="parameter preset (priors and free set; default injector)")
    ide.add_argument("--prior", metavar="FILE.json", help="prior values {name: value}")
    ide.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                     help="set a prior value (repeatable)")
    ide.add_argument("--free", metavar="NAME,...", help="free parameters (comma separated)")
    ide.add_argument("--candidates", metavar="NAME,...", help="candidate effects to test "
                                                              "(default: all)")
    ide.add_argument("--max-effects", type=int, default=3, help="most effects to add (default 3)")
    ide.add_argument("--max-iter", type=_positive_int, default=40,
                     help="function evaluations per fit (default 40)")
    ide.add_argument("--no-lift", action="store_true", help="ignore recorded lift")
    ide.add_argument("--channels", metavar="COLUMN=CHANNEL,...",
                     help="channel map for MDF4 files, e.g. u_coil_V=CH1,i_coil_A=CH2[mA],lift_m=Lift "
                          "(units converted; default: channels named after the columns)")
    ide.add_argument("--no-progress", action="store_true", help="no progress bar")
    ide.add_argument("--drive", choices=DRIVE_CHOICES, default="recorded",
                     help="drive the model's coil with the recorded coil voltage (default); with "
                          "it while on and the sense stage read from the data while off "
                          "(sense-stage: where hysteresis makes the stage's feedback faster than "
                          "the sample rate); or its own power stage with the pattern read from "
                          "the record")
    ide.add_argument("--no-init", action="store_true",
                     help="start from the model preset's values, not from the data")
    ide.set_defaults(handler=cmd_identify)


def _error(console, message: str) -> int:
    text = " ".join(str(message).split())
    print(f"error: {text}", file=sys.stderr)
    return EXIT_BAD_INPUT


def cmd_simulate_measurement(args: argparse.Namespace, console=None) -> int:
    """Handler of ``simulate-measurement``; returns the exit code."""
    from .identify.synth import SynthConfig, simulate_measurement

    cfg = SynthConfig(effect=args.effect, strength=args.strength, events=args.events,
                      seed=args.seed, lift=not args.no_lift, noise_current_A=args.noise_current_A,
                      noise_lift_m=args.noise_lift_m, spread=args.spread)
    out = Path(args.out)
    if not out.parent.exists():
        return _error(console, f"{out}: the folder {out.parent} does not exist")
    try:
        path, side = simulate_measurement(cfg, out)
    except ValueError as exc:
        return _error(console, str(exc))
    except OSError as exc:
        return _error(console, f"{out}: {exc.strerror or exc}")
    msg = f"wrote {path} ({cfg.events} events) and the truth to {side}"
    if console is not None:
        console.print(msg)
    else:
        print(msg)
    return EXIT_OK


def _list_effects(console) -> int:
    from ecu_emulator.plant import EFFECTS

    lines = []
    for name, cls in EFFECTS.items():
        lo, hi = cls.typical
        lines.append(f"{name:26s} {cls.summary} [strength in {cls.unit}, typical {lo:g}–{hi:g}]")
    print("\n".join(lines))
    return EXIT_OK


def _parse_sets(items: list[str]) -> dict[str, float]:
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise ValueError(f"--set {item!r}: use NAME=VALUE")
        try:
            v = float(value)
        except ValueError:
            raise ValueError(f"--set {item!r}: {value!r} is not a number") from None
        if not math.isfinite(v):
            raise ValueError(f"--set {item!r}: the value must be finite")
        out[name.strip()] = v
    return out


def cmd_identify(args: argparse.Namespace, console=None) -> int:
    """Handler of ``identify``; returns the exit code."""
    if args.list_effects:
        return _list_effects(console)
    if not args.files:
        return _error(console, "identify: give at least one measurement FILE (or --list-effects)")
    from ecu_emulator.plant import EFFECTS

    from .identify.events import EventError
    from .identify.measurement import MeasurementFormatError
    from .identify.model import ModelError, load_prior
    from .identify.pipeline import IdentifyError, IdentifyOptions, identify

    for f in list(args.files) + list(args.validate):
        if not Path(f).is_file():
            return _error(console, f"{f}: no such file")
    if args.lut:
        lut = Path(args.lut)
        if lut.suffix not in (".json", ".npz"):
            return _error(console, f"--lut {lut}: use a .json or .npz file name")
        if not lut.parent.is_dir():
            return _error(console, f"--lut {lut}: the folder {lut.parent} does not exist")
    try:
        prior = load_prior(args.prior) if args.prior else {}
        prior.update(_parse_sets(args.set))
        free = tuple(n.strip() for n in args.free.split(",") if n.strip()) if args.free else None
        cands = tuple(EFFECTS)
        if args.candidates:
            cands = tuple(n.strip() for n in args.candidates.split(",") if n.strip())
            unknown = [n for n in cands if n not in EFFECTS]
            if unknown:
                raise ValueError(f"--candidates: unknown effect(s) {', '.join(unknown)}; "
                                 f"known: {', '.join(EFFECTS)}")
        if args.max_effects < 0:
            raise ValueError("--max-effects must be >= 0")
        channels = None
        if args.channels:
            from .identify.mdf import parse_channel_map
            channels = parse_channel_map(args.channels)
        opts = IdentifyOptions(preset=args.model, prior=prior, free=free, candidates=cands, channels=channels,
                               use_lift=not args.no_lift, max_iter=args.max_iter,
                               max_effects=args.max_effects, drive=args.drive,
                               from_data=not args.no_init,
                               progress=not args.no_progress and sys.stderr.isatty())
        from .identify.evaluate import Watchdog
        with Watchdog():
            result = identify(args.files, args.validate, opts)
    except (MeasurementFormatError, EventError, ModelError, IdentifyError, ValueError) as exc:
        return _error(console, str(exc))
    except OSError as exc:
        return _error(console, f"{getattr(exc, 'filename', '') or ''}: {exc.strerror or exc}")
    d = result.to_dict()
    if args.lut:
        try:
            from .identify.lut import write_lut
            d["lut"] = write_lut(result, args.lut, quick=args.lut_quick)
        except ImportError as exc:
            return _error(console, f"--lut: the controller's look-up table is not available ({exc})")
        except (ValueError, OSError) as exc:
            return _error(console, f"--lut {args.lut}: {exc}")
    if args.report:
        try:
            from .identify.report import write_report
            md = write_report(result, args.report, d)
        except OSError as exc:
            return _error(console, f"--report {args.report}: {exc.strerror or exc}")
        d["report"] = str(md)
    if args.json:
        print(json.dumps(d))
    else:
        _print_summary(d, console)
    return EXIT_OK


def _print_summary(d: dict, console) -> None:
    from rich.console import Console
    from rich.table import Table

    from .identify.report import metrics_rows

    console = console or Console()
    table = Table(title="held-out errors: paper's model (before) and with added effects (after)")
    table.add_column("metric")
    table.add_column("before", justify="right")
    table.add_column("after", justify="right")
    for row in metrics_rows(d):
        table.add_row(*row)
    console.print(table)
    w = d.get("where_it_showed")
    if w:
        from .identify.diagnose import PHASE_TITLES
        line = (f"where the paper's model missed most ({PHASE_TITLES[w['phase']]}): current RMS "
                f"{w['current_rms_before_A'] * 1e3:.3g} -> {w['current_rms_after_A'] * 1e3:.3g} mA"
                f" (noise {w['noise_current_A'] * 1e3:.2g} mA)")
        if w.get("lift_rms_before_m") is not None:
            line += (f", lift RMS {w['lift_rms_before_m'] * 1e6:.3g} -> "
                     f"{w['lift_rms_after_m'] * 1e6:.3g} um (noise {w['noise_lift_m'] * 1e6:.2g} um)")
        console.print(line)
    if d["effects"]:
        for e in d["effects"]:
            shape = "".join(f", {k} {v:.3g}" for k, v in (e.get("shape") or {}).items())
            console.print(f"added [bold]{e['name']}[/bold]: {e['strength']:.4g} {e['unit']} "
                          f"(95 % {e['ci95'][0]:.4g} … {e['ci95'][1]:.4g}){shape}")
    else:
        console.print("added no effect")
    console.print(f"stop: {d['stop_reason']}")
    if d["unexplained"]:
        console.print(f"[bold red]unexplained[/bold red]: {d['unexplained_reason']}")
    for name, why in d["not_identified"].items():
        console.print(f"not identifiable: {name}: {why}")
    for name, why in d["poorly_identified"].items():
        console.print(f"poorly identified: {name}: {why}")
    if "report" in d:
        console.print(f"report: {d['report']}")
    if "lut" in d:
        console.print(f"look-up table: {d['lut'].get('path')}")


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry (``python -m bench_tool.identify_cli``) until bench-tool wires it."""
    ap = argparse.ArgumentParser(prog="bench-tool")
    sub = ap.add_subparsers(dest="command", required=True)
    add_identify_subcommands(sub)
    args = ap.parse_args(argv)
    from rich.console import Console
    return int(args.handler(args, Console()) or 0)


if __name__ == "__main__":
    sys.exit(main())
