"""``bench-tool fleet``: the closed loop over a production spread of injectors.

Usage::

    bench-tool fleet --injectors N [--scenario FILE.toml] [--cycles K] [--seed S]
        [--scheduler ADDRESS] [--workers W] [--quick] [--no-progress] --out DIR

Draws N injectors from the manufacturing scatter (injector i seeded from
(S, i)), runs each as a one-cylinder ECU stepped directly (no CAN) through
the schedule, scores it against its own best achievable energy per
operating point and stop (:mod:`ecu_emulator.studies.fleet`), and writes
``DIR/fleet.json`` (``injectors``: one entry per injector, sorted by index;
``summary``: quantiles and failure counts; ``failures``: the injectors whose
task raised, with the error; ``complete``: false after Ctrl-C) and three
plots: ``cycles_to_converge.png``, ``energy_ratio.png``,
``worst_trajectories.png``.

The schedule: without ``--scenario``, 12 V -> 13.5 V -> 10 V at 9.3 bar
and 58.7 degC, K cycles each (default 30). With a scenario file (the
format of ``bench-tool scenario``): its ``set``, ``mode``, ``reinit`` and
``pattern`` steps apply to the injector, ``wait_cycles = N`` and an
``expect`` with ``within_cycles = N`` run N cycles (the fleet scores
convergence itself instead of the expectation), ``mark`` and
``expect_rejected`` are skipped; ``--cycles K`` then caps each operating
point at K cycles.

Where it runs: a LocalCluster of W worker processes on 127.0.0.1 (default:
one per core), ``--workers 0`` serially in this process, or a running
cluster with ``--scheduler tcp://host:8786``.

Exit codes: 0 every injector ran; 1 some injector's task failed (named in
the output and in fleet.json); 2 bad input; 3 no scheduler at the address;
130 interrupted (fleet.json written with what finished, ``complete: false``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .argtypes import int_at_least

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_NO_SCHEDULER, EXIT_INTERRUPTED = 0, 1, 2, 3, 130
WORST_SHOWN = 5
_positive_int = int_at_least(1)
_non_negative_int = int_at_least(0)


def add_fleet_subcommand(subparsers) -> None:
    """Add ``fleet`` to ``subparsers`` (from add_subparsers); its handler is
    ``(args, console) -> exit code``."""
    p = subparsers.add_parser("fleet", help="closed loop over N injectors drawn from the "
                                            "production spread (dask.distributed)")
    p.add_argument("--injectors", type=_positive_int, required=True, help="fleet size N")
    p.add_argument("--scenario", type=Path, help="TOML scenario (default: 12 -> 13.5 -> 10 V)")
    p.add_argument("--cycles", type=_positive_int, default=None,
                   help="cycles per operating point (default 30; with --scenario: a cap)")
    p.add_argument("--seed", type=_non_negative_int, default=0, help="study seed S")
    p.add_argument("--scheduler", help="address of a running Dask scheduler (tcp://host:8786)")
    p.add_argument("--workers", type=_non_negative_int, default=None,
                   help="LocalCluster worker processes (default: one per core; 0 = serial "
                        "in this process)")
    p.add_argument("--quick", action="store_true",
                   help="a coarse W_best search (80/20 us, polished at 10/5 us) for smoke tests, "
                        "not for numbers")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.set_defaults(handler=cmd_fleet)


def scenario_steps(path: Path):
    """The fleet schedule of a scenario file (see the module docstring);
    ``ScenarioError`` for a bad file."""
    from ecu_emulator.studies.fleet import FleetStep

    from .scenario import load_scenario
    steps = []
    for st in load_scenario(path).steps:
        if st.action in ("set", "mode", "reinit", "pattern"):
            steps.append(FleetStep(st.action, st.arg))
        elif st.action == "wait_cycles" and st.arg > 0:
            steps.append(FleetStep("cycles", st.arg))
        elif st.action == "expect" and st.arg.get("within_cycles", 0) > 0:
            steps.append(FleetStep("cycles", st.arg["within_cycles"]))
    return tuple(steps)


def cmd_fleet(args: argparse.Namespace, console) -> int:
    from ecu_emulator.studies.engine import EngineConfig, EngineError, engine_name, run_study
    from ecu_emulator.studies.fleet import (FleetSpec, InjectorTask, default_steps, run_injector,
                                            summarize)
    from ecu_emulator.studies.metrics import FLEET_SEARCH, QUICK_SEARCH

    from .scenario import ScenarioError

    if args.scheduler is not None and args.workers is not None:
        print("fleet: --workers applies to the LocalCluster; a --scheduler brings its own "
              "workers", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"fleet: cannot create {args.out}: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    space = QUICK_SEARCH if args.quick else FLEET_SEARCH
    if args.scenario is not None:
        try:
            steps = scenario_steps(args.scenario)
        except ScenarioError as exc:
            print(f"fleet: {exc}", file=sys.stderr)
            return EXIT_BAD_INPUT
        spec = FleetSpec(steps=steps, seed=args.seed, max_cycles_per_point=args.cycles,
                         space=space)
    else:
        spec = FleetSpec(steps=default_steps(args.cycles or 30), seed=args.seed, space=space)
    engine = EngineConfig(scheduler=args.scheduler, workers=args.workers,
                          progress=not args.no_progress)
    tasks = [InjectorTask(i, spec) for i in range(args.injectors)]
    try:
        res = run_study(run_injector, tasks, engine, name="injector")
    except EngineError as exc:
        print(f"fleet: {exc}", file=sys.stderr)
        return EXIT_NO_SCHEDULER
    injectors = res.values()
    failures = [{"index": o.index, "error": o.error} for o in res.failures]
    doc = {
        "engine": engine_name(), "ran_on": res.engine, "complete": res.complete,
        "wall_s": res.wall_s, "seed": args.seed, "n_injectors": args.injectors,
        "scenario": str(args.scenario) if args.scenario else "default: 12 -> 13.5 -> 10 V",
        "cycles_per_point": args.cycles if args.scenario else (args.cycles or 30),
        "w_best_search": _describe_search(space),
        "summary": summarize(injectors, len(failures)), "failures": failures,
        "injectors": injectors}
    path = args.out / "fleet.json"
    try:
        path.write_text(json.dumps(doc, indent=1))
        plots = write_plots(injectors, args.out) if injectors else []
    except OSError as exc:
        print(f"fleet: cannot write {args.out}: {exc}", file=sys.stderr)
        return EXIT_FAILED
    _print_summary(console, doc, path, plots)
    if not res.complete:
        console.print(f"[yellow]interrupted: {len(res.outcomes)} of {args.injectors} injectors "
                      f"done, written as incomplete[/yellow]")
        return EXIT_INTERRUPTED
    return EXIT_FAILED if failures else EXIT_OK


def _describe_search(space) -> dict:
    """The W_best search's grids [us] for fleet.json."""
    def grids(sp) -> dict:
        return {"coarse_us": sp.coarse_s * 1e6, "fine_us": sp.fine_s * 1e6,
                "fine_half_us": sp.fine_half_s * 1e6, "refine_us": sp.refine_s * 1e6,
                "refine_half_us": sp.refine_half_s * 1e6}
    return {"locate_at_nominal_pressure": grids(space.locate),
            "polish_with_ripple": {"half_us": space.polish_half_s * 1e6,
                                   "coarse_us": space.polish_coarse_s * 1e6,
                                   "fine_us": space.polish_fine_s * 1e6,
                                   "fine_half_us": space.polish_fine_half_s * 1e6,
                                   "refine_us": space.polish_refine_s * 1e6,
                                   "refine_half_us": space.polish_refine_half_s * 1e6},
            "ripple": "3-point Gauss-Hermite over the ECU's 0.5 % RMS"}


def _fmt_q(q: dict | None, fmt: str = "{:.3g}") -> str:
    if q is None:
        return "-"
    return " / ".join(fmt.format(q[k]) for k in ("median", "p95", "max"))


def _print_summary(console, doc: dict, path: Path, plots: list[Path]) -> None:
    from rich.table import Table
    s = doc["summary"]
    t = Table(title=f"fleet of {s['injectors']} injectors ({doc['ran_on']}, "
                    f"{doc['wall_s']:.1f} s)")
    for col in ("stop", "cycles to 1.1 W_best (median / p95 / max)", "never converged",
                "mean W / W_best", "final W / W_best"):
        t.add_column(col, justify="right")
    for stop in ("opening", "closing"):
        st = s[stop]
        t.add_row(stop, _fmt_q(st["cycles_to_converge"], "{:.0f}"),
                  f"{st['never_converged']} of {st['episodes']}", _fmt_q(st["mean_over_best"]),
                  _fmt_q(st["final_over_best"]))
    console.print(t)
    console.print(f"cliff hits: {s['cliff_hits']} on {s['injectors_with_cliff_hits']} injectors")
    for f in doc["failures"]:
        console.print(f"[red]injector {f['index']} failed: {f['error']}[/red]")
    console.print(f"wrote {path}" + (f", {', '.join(str(p) for p in plots)}" if plots else ""))


def _worst(injectors: list[dict], n: int) -> list[dict]:
    """The injectors with the highest mean W / W_best at any point and stop."""
    def badness(inj: dict) -> float:
        return max((x for s in ("opening", "closing") for x in inj["mean_over_best"][s]),
                   default=0.0)
    return sorted(injectors, key=badness, reverse=True)[:n]


def write_plots(injectors: list[dict], out: Path) -> list[Path]:
    """The three PNGs (see the module docstring); returns their paths."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    stops = ("opening", "closing")
    paths = []
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, stop in zip(axes, stops):
        cyc = [c for inj in injectors for c in inj["cycles_to_converge"][stop]]
        ok = [c for c in cyc if c is not None]
        never = len(cyc) - len(ok)
        if ok:
            ax.hist(ok, bins=np.arange(0.5, max(ok) + 1.5), color="tab:blue")
        ax.set_title(f"{stop}: cycles to W <= 1.1 W_best ({never} never)")
        ax.set_xlabel("measurements after the operating-point change")
        ax.set_ylabel("episodes (injector x operating point)")
    fig.tight_layout()
    paths.append(out / "cycles_to_converge.png")
    fig.savefig(paths[-1], dpi=100)
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, stop in zip(axes, stops):
        for key, colour in (("mean_over_best", "tab:orange"), ("final_over_best", "tab:green")):
            x = np.array([v for inj in injectors for v in inj[key][stop]], float)
            x = x[np.isfinite(x) & (x > 0)]
            if x.size:
                bins = np.logspace(np.log10(x.min()) - 0.05, np.log10(x.max()) + 0.05, 30)
                ax.hist(x, bins=bins, alpha=0.6, color=colour, label=key.replace("_", " "))
        ax.set_xscale("log")
        ax.set_title(f"{stop}: energy over the injector's best")
        ax.set_xlabel("W / W_best")
        ax.legend()
    fig.tight_layout()
    paths.append(out / "energy_ratio.png")
    fig.savefig(paths[-1], dpi=100)
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharex=True)
    for ax, stop in zip(axes, stops):
        for inj in _worst(injectors, WORST_SHOWN):
            w = np.asarray(inj["trajectory"][stop], float)
            line, = ax.semilogy(np.arange(1, w.size + 1), np.maximum(w, 1e-9),
                                label=f"injector {inj['index']}")
            for pt in inj["points"]:
                a, n = pt["start_cycle"], pt["n_cycles"]
                ax.hlines(pt["stops"][stop]["w_best"], a + 1, a + n, colors=line.get_color(),
                          linestyles=":")
        ax.set_title(f"{stop}: worst injectors (dotted: W_best)")
        ax.set_xlabel("engine cycle")
        ax.set_ylabel("W (true, Eq. 15)")
        ax.legend(fontsize=7)
    fig.tight_layout()
    paths.append(out / "worst_trajectories.png")
    fig.savefig(paths[-1], dpi=100)
    plt.close(fig)
    return paths
