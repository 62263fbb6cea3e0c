"""Write one truth case from the command line: ``cd tests && python -m truth_injector --out case.csv``.

Options: ``--seed``, ``--events``, ``--sense/--no-sense`` (drawn when not
given), ``--effect NAME`` with ``--levels N`` (strength in noise levels) or
``--knob VALUE``, ``--no-lift``, ``--commanded-u`` (no coil-voltage probe).
Writes the measurement and ``<stem>.truth.json`` and prints a one-line summary.
"""

from __future__ import annotations

import argparse
import sys

from . import EFFECT_KNOBS, draw_events, draw_injector, knob_for_noise_levels, simulate_events, write_case


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m truth_injector", description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="measurement file (.csv or .csv.gz)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--events", type=int, default=12)
    p.add_argument("--sense", action=argparse.BooleanOptionalAction, default=None,
                   help="fit the sense stage (default: drawn)")
    p.add_argument("--effect", choices=tuple(EFFECT_KNOBS))
    strength = p.add_mutually_exclusive_group()
    strength.add_argument("--levels", type=float, help="effect strength in noise levels (RMS)")
    strength.add_argument("--knob", type=float, help="effect knob value (see EFFECT_KNOBS)")
    p.add_argument("--no-lift", action="store_true", help="current-only file")
    p.add_argument("--commanded-u", action="store_true", help="u_coil_V is the commanded voltage")
    args = p.parse_args(argv)
    if args.effect and args.levels is None and args.knob is None:
        p.error("--effect needs --levels or --knob")
    draw = draw_injector(args.seed, sense_stage=args.sense)
    inj = draw.injector
    specs = draw_events(inj, args.events, args.seed)
    if args.effect:
        knob = args.knob
        if knob is None:
            try:
                knob = knob_for_noise_levels(inj, specs[:3], args.effect, args.levels)
            except ValueError as exc:
                print(f"error: {exc}", file=sys.stderr)
                return 2
        inj = inj.with_effect(args.effect, knob)
    traces = simulate_events(inj, specs)
    path, truth = write_case(args.out, inj, specs, args.seed, traces=traces, with_lift=not args.no_lift,
                             with_u_coil=not args.commanded_u)
    effect = f"{args.effect}={knob:.4g}" if args.effect else "no effect"
    print(f"{path} ({truth.name}): {len(specs)} events, {effect}, stroke {inj.mechanics.stroke_m * 1e3:.3f} mm, "
          f"{inj.magnetics.n_turns:.0f} turns, R20 {inj.coil.r20_ohm:.2f} ohm, "
          f"sense stage {'on' if inj.power_stage.sense_stage else 'off'}, {draw.n_rejected} draws rejected")
    return 0


if __name__ == "__main__":
    sys.exit(main())
