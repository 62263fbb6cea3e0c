#!/usr/bin/env python3
"""Every search strategy on the same plants, noise and scenarios.

The paper's DFP and its peers (``controller.strategies.STRATEGIES``) each
drive one ECU through the scenarios of ``scripts/bench_control.py`` (its
machinery, used as a library: same phases, same offline references
``W_best``, same TABLE_ONLY twin, same scoring), on ``--injectors`` injectors
drawn from the manufacturing scatter (one ECU with that many cylinders,
seed ``--seed``; every strategy sees the same plants and the same noise
sequence of the acquisition).

Per strategy (JSON ``{"default": NAME, "strategies": {NAME: {...}}}``):

* ``median_cycles_to_converge``: median over every convergence episode of
  every scenario and channel of the measurements until ``W <= 1.1 W_best``
  (an episode that never gets there counts as the phase length + 1);
* ``mean_over_best``: mean over the scenarios and both stops of the
  scenario's ``mean_over_best`` (median over channels of the mean energy
  over the scenario / ``W_best``); ``worst_mean_over_best``: the largest of
  them; ``never_converged``: episodes that never reached 1.1 ``W_best``;
* ``fig11_within_1.1_by_6``: the paper's Fig. 11 claim (near optimal by
  the sixth measurement), the fraction of episodes within 1.1 ``W_best``
  by measurement 6;
* ``min_reduction_vs_table_only`` and the per-scenario numbers;
* ``below_best_fraction`` (``noise_free``, ``measured``) and
  ``median_settled_over_best``: bench_control's oracle check (the
  fraction of channels whose settled energy falls below ``W_best`` by
  more than the noise; should be 0).

``W_best`` is bench_control's oracle, polished from the settled pattern of
every strategy and of the table alone before any strategy is scored;
``oracle`` holds its resolution (``oracle_resolution_us``, the largest final
Nelder-Mead simplex), what the polish from the settled patterns changed
(``polish``) and the worst check over the strategies.

``lowest`` is the strategy with the lowest ``mean_over_best``, ``default``
the project's (``controller.strategies.DEFAULT_STRATEGY``), with
``default_within_10pct`` (the issue's criterion: the default is the
lowest or within 10 % of it) and ``fig11`` for the default. A table is
printed and a plot of the energy over ``W_best`` against the cycle, per
scenario and strategy (median over channels), written to ``--plot``
(default ``results/bench_optimisers.png``).

Usage: ``scripts/bench_optimisers.py [--out FILE.json] [--injectors N]
[--cycles N] [--settle N] [--no-warmup] [--strategies a,b] [--seed N]``.
CPU-heavy: references cost a dense search per injector and scenario, the
closed loop one plant event per injector and cycle per strategy.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_control as bc  # noqa: E402  (the scripts directory is not a package)

from ecu_emulator.controller.strategies import DEFAULT_STRATEGY, STRATEGIES  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def sequence(n: int | None, settle: int | None, warmup: bool) -> list[bc.Phase]:
    """bench_control's quick sequence, optionally without the warm-up ramp."""
    seq = bc.phases(True, n=n, settle=settle)
    if not warmup:
        seq = [ph for ph in seq if ph.name not in ("settle 20 C", "warmup_20_to_100C")]
    return seq


def summarise(scen: dict[str, dict]) -> dict:
    """The per-strategy numbers of the module docstring from bench_control's scores."""
    episodes, over, red = [], [], []
    within6 = 0
    for res in scen.values():
        n = res["n_cycles"]
        for c in res["cycles_to_converge_all"]:
            episodes.append(c if c is not None else n + 1)
            within6 += c is not None and c <= 6
        over += [res["mean_over_best"][s] for s in bc.STOPS]
        red += [res["energy_reduction_vs_table_only"][s] for s in bc.STOPS]
    return {
        "median_cycles_to_converge": float(np.median(episodes)),
        "mean_over_best": float(np.mean(over)),
        "worst_mean_over_best": float(np.max(over)),
        "never_converged": int(sum(res["n_never_converged"] for res in scen.values())),
        "fig11_within_1.1_by_6": within6 / len(episodes),
        "min_reduction_vs_table_only": float(np.min(red)),
        "scenarios": {name: {k: res[k] for k in (
            "median_cycles_to_converge", "n_never_converged", "mean_over_best",
            "energy_reduction_vs_table_only", "energy_reduction_vs_uncontrolled")}
            for name, res in scen.items()},
    }


def curves(scen: dict[str, dict]) -> dict[str, list[float]]:
    """Per scenario: the median over channels of W / W_best per cycle."""
    return {name: [float(v) for v in np.median(
        np.array([ch["w_over_best"] for ch in res["channels"]]), axis=0)]
        for name, res in scen.items()}


def plot(all_curves: dict[str, dict[str, list[float]]], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    names = list(next(iter(all_curves.values())))
    fig, axes = plt.subplots(1, len(names), figsize=(3.2 * len(names), 3.4), sharey=True)
    for ax, scen in zip(np.atleast_1d(axes), names):
        for strat, cv in all_curves.items():
            y = cv[scen]
            ax.semilogy(np.arange(1, len(y) + 1), y, label=strat, lw=1.2)
        ax.axhline(1.1, color="k", ls=":", lw=0.8)
        ax.set_title(scen, fontsize=8)
        ax.set_xlabel("measurement (cycle)")
    np.atleast_1d(axes)[0].set_ylabel("W / W_best (median over channels)")
    np.atleast_1d(axes)[0].legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def print_table(out: dict) -> None:
    from rich.console import Console
    from rich.table import Table
    p = out["parameters"]
    t = Table(title=f"search strategies on {p['injectors']} injectors (seed {p['seed']}, "
                    f"{p['cycles']} cycles per step): lowest {out['lowest']}, default "
                    f"{out['default']}{'' if out['default_within_10pct'] else ' NOT'} within 10 %")
    for col in ("strategy", "median cycles to 1.1 W_best", "mean/best (mean)", "mean/best (worst)",
                "never converged", "within 1.1 W_best by meas. 6", "min x below table",
                "settled/best", "below best (noise-free / measured)", "run [s]"):
        t.add_column(col, justify="right")
    for name, r in out["strategies"].items():
        t.add_row(name, f"{r['median_cycles_to_converge']:.1f}", f"{r['mean_over_best']:.2f}",
                  f"{r['worst_mean_over_best']:.2f}", str(r["never_converged"]),
                  f"{r['fig11_within_1.1_by_6']:.2f}", f"{r['min_reduction_vs_table_only']:.2f}",
                  f"{r['median_settled_over_best']:.2f}",
                  f"{r['below_best_fraction']['noise_free']:.0%} / "
                  f"{r['below_best_fraction']['measured']:.0%}",
                  f"{r['runtime_s']:.0f}")
    Console(width=160).print(t)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, help="write the results as JSON here")
    ap.add_argument("--plot", type=Path, default=ROOT / "results" / "bench_optimisers.png")
    ap.add_argument("--injectors", type=int, default=20, help="injectors from the scatter (20)")
    ap.add_argument("--cycles", type=int, default=None, help="cycles per scored step (25)")
    ap.add_argument("--settle", type=int, default=None, help="cycles per settling phase (40)")
    ap.add_argument("--no-warmup", action="store_true", help="leave out the 280-cycle warm-up ramp")
    ap.add_argument("--strategies", default=",".join(STRATEGIES),
                    help="comma-separated names (default: all)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--refs-cache", type=Path, default=None, metavar="FILE.json",
                    help="reuse / store the offline references (bench_control's cache)")
    ns = ap.parse_args(argv)
    names = [s for s in ns.strategies.split(",") if s]
    bad = [s for s in names if s not in STRATEGIES]
    if bad or not names:
        print(f"bench_optimisers: unknown strategy {', '.join(bad) or '(none)'}; choose from "
              f"{', '.join(STRATEGIES)}", file=sys.stderr)
        return 2
    if ns.injectors < 1 or (ns.cycles is not None and ns.cycles < 6):
        print("bench_optimisers: --injectors must be >= 1 and --cycles >= 6", file=sys.stderr)
        return 2
    for p in (ns.out, ns.plot):
        if p is not None and not p.parent.is_dir() and p is ns.out:
            print(f"bench_optimisers: cannot write {p}: no directory {p.parent}", file=sys.stderr)
            return 2
    t0 = time.perf_counter()
    seq = sequence(ns.cycles, ns.settle, not ns.no_warmup)
    ecu0, table_ecu = bc.make_ecus(ns.seed, names[0], ns.injectors)
    print(f"offline references for {ns.injectors} injectors ...", flush=True)
    refs = bc.references(ecu0, seq, cache=ns.refs_cache)
    print(f"  {time.perf_counter() - t0:.0f} s; table only ...", flush=True)
    trecs = bc.run_sequence(table_ecu, seq, log=False)
    out = {"parameters": {"injectors": ns.injectors, "seed": ns.seed,
                          "cycles": seq[0].n, "settle": seq[1].n, "warmup": not ns.no_warmup,
                          "scenarios": [ph.name for ph in seq if ph.counted]},
           "default": None, "strategies": {}}
    all_curves, runs, run_s = {}, {}, {}
    for name in names:
        t1 = time.perf_counter()
        ecu = ecu0 if name == names[0] else bc.make_ecus(ns.seed, name, ns.injectors)[0]
        print(f"strategy {name} ...", flush=True)
        runs[name] = bc.run_sequence(ecu, seq, log=False)
        run_s[name] = time.perf_counter() - t1
    # The oracle must be a lower bound of every strategy's settled pattern
    # (and the table's): polished from all of them before any is scored.
    t1 = time.perf_counter()
    polish = bc.polish_references(ecu0, seq, [trecs, *runs.values()], refs)
    print(f"  oracle polished from the settled patterns in {time.perf_counter() - t1:.0f} s",
          flush=True)
    checks = {}
    for name in names:
        scen = bc.score_all(seq, runs[name], trecs, refs, ecu0)
        checks[name] = bc.oracle_check(scen)
        out["strategies"][name] = summarise(scen) | {
            "runtime_s": run_s[name], "below_best_fraction": checks[name]["below_best_fraction"],
            "median_settled_over_best": checks[name]["median_settled_over_best"]}
        all_curves[name] = curves(scen)
    out["oracle"] = {"search": "polished", "polish": polish,
                     "oracle_resolution_us": max(c["oracle_resolution_us"] for c in checks.values()),
                     "below_best_fraction": {k: max(c["below_best_fraction"][k]
                                                    for c in checks.values())
                                             for k in ("noise_free", "measured")},
                     # W_best and its pattern do not depend on the strategy
                     "understated_fraction": checks[names[0]]["understated_fraction"],
                     "min_best_over_own_pattern": checks[names[0]]["min_best_over_own_pattern"]}
    strat = out["strategies"]
    out["lowest"] = min(strat, key=lambda k: strat[k]["mean_over_best"])
    out["default"] = DEFAULT_STRATEGY if DEFAULT_STRATEGY in strat else out["lowest"]
    out["default_within_10pct"] = (strat[out["default"]]["mean_over_best"] <=
                                   1.1 * strat[out["lowest"]]["mean_over_best"])
    d = strat[out["default"]]
    out["fig11"] = {"strategy": out["default"], "within_1.1_by_6": d["fig11_within_1.1_by_6"]}
    out["curves"] = all_curves
    out["runtime_s"] = time.perf_counter() - t0
    print_table(out)
    print(f"Fig. 11 for {out['default']}: {d['fig11_within_1.1_by_6']:.0%} of the episodes "
          f"within 1.1 W_best by measurement 6")
    bc.print_oracle_check(out["oracle"] | {"median_settled_over_best": float(np.median(
        [r["median_settled_over_best"] for r in strat.values()]))}, polish)
    plot(all_curves, ns.plot)
    print(f"plot {ns.plot}")
    if ns.out is not None:
        try:
            ns.out.write_text(json.dumps(out, indent=1))
        except OSError as exc:
            print(f"bench_optimisers: cannot write {ns.out}: {exc}", file=sys.stderr)
            return 1
        print(f"wrote {ns.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
