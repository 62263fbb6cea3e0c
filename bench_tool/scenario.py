"""Scripted bench sessions: a TOML file of steps, run through the bench client.

A scenario is a list of ``[[steps]]``, each with exactly one action (and an
optional ``label``)::

    name = "supply step"
    [[steps]]
    set = { n_engine_rpm = 3000, t_inj_us = 4500, u_supply_V = 13.5 }
    [[steps]]
    mode = "closed_loop_2d"            # closed_loop_1d, table_only, off
    [[steps]]
    wait_cycles = 30
    [[steps]]
    mark = "before"                    # remember the latest reports under a name
    [[steps]]
    reinit = { cylinder = 1, stop = "opening" }     # or reinit = "all"
    [[steps]]
    pattern = { cylinder = 1, t_p_o_us = 1400, t_b_o_us = 300, t_p_c_us = 950, t_b_c_us = 600 }
    [[steps]]
    pattern = "clear"
    [[steps]]
    expect = { metric = "w_close_true", cylinders = "all", below_fraction_of = "before",
               fraction = 0.1, within_cycles = 10 }
    [[steps]]
    expect_rejected = { pattern = { cylinder = 2, t_p_o_us = 0, t_b_o_us = 2000, t_p_c_us = 0, t_b_c_us = 0 } }

``expect`` checks a metric of the per-cylinder reports (``w_open``,
``w_close``, ``w_open_true``, ``w_close_true``, ``iter_open``, ``iter_close``,
``state_open``, ``state_close``, ``reinit_reason_open``,
``reinit_reason_close``, ``t_p_o_us``, ``t_b_o_us``, ``t_p_c_us``,
``t_b_c_us``) or of the status (``status.mode``, ``status.state``) against one
of ``below``, ``above``, ``equals``, ``one_of``, ``below_fraction_of`` (a mark
and a ``fraction``); ``cylinders`` is ``"all"``, ``"any"`` or a list; with
``within_cycles = N`` it may become true during the next N engine cycles,
otherwise it must hold on the latest reports. A failed expectation is
recorded and the scenario goes on; the exit code says whether all held.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

ACTIONS = ("set", "mode", "wait_cycles", "mark", "reinit", "pattern", "expect", "expect_rejected")
REPORT_METRICS = ("w_open", "w_close", "w_open_true", "w_close_true", "iter_open", "iter_close",
                  "state_open", "state_close", "reinit_reason_open", "reinit_reason_close",
                  "t_p_o_us", "t_b_o_us", "t_p_c_us", "t_b_c_us")
STATUS_METRICS = ("status.mode", "status.state")
COMPARATORS = ("below", "above", "equals", "one_of", "below_fraction_of")
SET_KEYS = ("n_engine_rpm", "t_inj_us", "u_supply_V", "p_gas_bar", "T_coil_degC")
PATTERN_KEYS = ("t_p_o_us", "t_b_o_us", "t_p_c_us", "t_b_c_us")


class ScenarioError(ValueError):
    """A scenario file that cannot be run; the message names the file and step."""


@dataclass(frozen=True)
class Step:
    """One validated step: its 1-based index, action, argument and label."""

    index: int
    action: str
    arg: Any
    label: str


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    steps: tuple[Step, ...]
    path: Path | None = None


@dataclass
class StepResult:
    step: Step
    ok: bool
    detail: str
    cycles: int = 0


@dataclass
class ScenarioReport:
    scenario: Scenario
    results: list[StepResult] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return all(r.ok for r in self.results)

    @property
    def n_expectations(self) -> int:
        return sum(r.step.action in ("expect", "expect_rejected") for r in self.results)


def _fail(where: str, msg: str) -> ScenarioError:
    return ScenarioError(f"{where}: {msg}")


def _check_pattern(where: str, arg: Any) -> dict:
    if not isinstance(arg, dict):
        raise _fail(where, 'pattern must be a table { cylinder, t_p_o_us, ... } or "clear"')
    unknown = set(arg) - set(PATTERN_KEYS) - {"cylinder"}
    if unknown:
        raise _fail(where, f"unknown pattern key(s) {sorted(unknown)}")
    missing = set(PATTERN_KEYS) - set(arg)
    if missing:
        raise _fail(where, f"pattern needs {sorted(missing)}")
    return arg


def _check_expect(where: str, arg: Any) -> dict:
    if not isinstance(arg, dict):
        raise _fail(where, "expect must be a table { metric = ..., below = ... }")
    metric = arg.get("metric")
    if metric not in REPORT_METRICS + STATUS_METRICS:
        raise _fail(where, f"metric {metric!r} is not one of {', '.join(REPORT_METRICS + STATUS_METRICS)}")
    comps = [c for c in COMPARATORS if c in arg]
    if len(comps) != 1:
        raise _fail(where, f"expect needs exactly one of {', '.join(COMPARATORS)}")
    if comps[0] == "below_fraction_of" and not isinstance(arg.get("fraction"), (int, float)):
        raise _fail(where, "below_fraction_of needs a numeric fraction")
    unknown = set(arg) - {"metric", "cylinders", "within_cycles", "fraction", *COMPARATORS}
    if unknown:
        raise _fail(where, f"unknown expect key(s) {sorted(unknown)}")
    cyl = arg.get("cylinders", "all")
    if not (cyl in ("all", "any") or (isinstance(cyl, list) and cyl
                                       and all(isinstance(c, int) and 1 <= c <= 8 for c in cyl))):
        raise _fail(where, 'cylinders must be "all", "any" or a list of cylinder numbers')
    within = arg.get("within_cycles", 0)
    if not isinstance(within, int) or within < 0:
        raise _fail(where, "within_cycles must be an integer >= 0")
    return arg


def parse_scenario(text: str, path: Path | None = None) -> Scenario:
    """Validate a scenario (ScenarioError naming the step and key on any problem)."""
    src = str(path) if path else "<scenario>"
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{src}: not valid TOML: {exc}") from None
    raw_steps = doc.get("steps")
    if not isinstance(raw_steps, list) or not raw_steps:
        raise ScenarioError(f"{src}: no [[steps]]")
    unknown_top = set(doc) - {"name", "description", "steps"}
    if unknown_top:
        raise ScenarioError(f"{src}: unknown top-level key(s) {sorted(unknown_top)}")
    steps = []
    for i, raw in enumerate(raw_steps, 1):
        where = f"{src}: step {i}"
        actions = [k for k in raw if k != "label"]
        if len(actions) != 1 or actions[0] not in ACTIONS:
            raise _fail(where, f"a step needs exactly one action of {', '.join(ACTIONS)} (got {actions})")
        action, arg = actions[0], raw[actions[0]]
        if action == "set":
            if not isinstance(arg, dict) or not arg or set(arg) - set(SET_KEYS):
                raise _fail(where, f"set takes a table of {', '.join(SET_KEYS)}")
        elif action == "mode":
            if arg not in ("closed_loop_2d", "closed_loop_1d", "table_only", "off"):
                raise _fail(where, f"unknown mode {arg!r}")
        elif action == "wait_cycles":
            if not isinstance(arg, int) or arg < 0:
                raise _fail(where, "wait_cycles must be an integer >= 0")
        elif action == "mark":
            if not isinstance(arg, str) or not arg:
                raise _fail(where, "mark needs a name")
        elif action == "reinit":
            if arg != "all" and not (isinstance(arg, dict) and set(arg) <= {"cylinder", "stop"}):
                raise _fail(where, 'reinit is "all" or { cylinder = N, stop = "opening"|"closing"|"both" }')
        elif action == "pattern":
            if arg != "clear":
                _check_pattern(where, arg)
        elif action == "expect":
            _check_expect(where, arg)
        elif action == "expect_rejected":
            if not isinstance(arg, dict) or set(arg) != {"pattern"}:
                raise _fail(where, "expect_rejected takes { pattern = { ... } }")
            _check_pattern(where, arg["pattern"])
        steps.append(Step(i, action, arg, str(raw.get("label", ""))))
    return Scenario(str(doc.get("name", path.stem if path else "scenario")),
                    str(doc.get("description", "")), tuple(steps), path)


def load_scenario(path: str | Path) -> Scenario:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{path}: cannot read: {exc}") from None
    return parse_scenario(text, path)


def _metric(report, metric: str):
    if metric.startswith("t_"):
        return None if report.pattern is None else getattr(report.pattern, metric)
    return getattr(report, metric)


def _compare(value, arg: dict, marks: dict, cylinder: int | None) -> bool:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return False
    if "below" in arg:
        return value < arg["below"]
    if "above" in arg:
        return value > arg["above"]
    if "equals" in arg:
        return value == arg["equals"]
    if "one_of" in arg:
        return value in arg["one_of"]
    ref = marks.get(arg["below_fraction_of"], {}).get((cylinder, arg["metric"]))
    return ref is not None and value < arg["fraction"] * ref


class ScenarioRunner:
    """Runs a scenario through a ``BenchClient`` (DBC and python-can only)."""

    def __init__(self, client, n_cylinders: int = 4,
                 on_progress: Callable[[int, str], None] | None = None,
                 cycle_timeout_s: float = 5.0):
        self.client = client
        self.n_cylinders = n_cylinders
        self.on_progress = on_progress or (lambda i, s: None)
        self.cycle_timeout_s = cycle_timeout_s
        self.marks: dict[str, dict] = {}

    def _fresh_cycles(self) -> Iterator:
        """Engine cycles reported from now on (never a backlog: a wait of N cycles
        is N cycles the ECU runs after the step began)."""
        return self.client.cycle_reports(timeout_s=self.cycle_timeout_s)

    def _latest(self) -> dict[int, Any]:
        return {c: self.client.latest(c) for c in range(1, self.n_cylinders + 1)}

    def _evaluate(self, arg: dict) -> tuple[bool, str]:
        metric = arg["metric"]
        if metric in STATUS_METRICS:
            value = getattr(self.client.status(), metric.split(".", 1)[1])
            return _compare(value, arg, self.marks, None), f"{metric} = {value}"
        latest = self._latest()
        sel = arg.get("cylinders", "all")
        cyls = list(latest) if sel in ("all", "any") else sel
        values = {c: (_metric(latest[c], metric) if latest.get(c) else None) for c in cyls}
        hits = {c: _compare(v, arg, self.marks, c) for c, v in values.items()}
        ok = any(hits.values()) if sel == "any" else all(hits.values())
        shown = ", ".join(f"cyl {c}: {v:.3g}" if isinstance(v, float) else f"cyl {c}: {v}"
                          for c, v in values.items())
        return ok, f"{metric}: {shown}"

    def run_step(self, step: Step) -> StepResult:
        c = self.client
        a, arg = step.action, step.arg
        if a == "set":
            c.set_operating_point(**arg)
            return StepResult(step, True, ", ".join(f"{k}={v}" for k, v in arg.items()))
        if a == "mode":
            c.set_mode(arg)
            return StepResult(step, True, f"mode {arg} acknowledged")
        if a == "wait_cycles":
            cycles = self._fresh_cycles()
            for _ in range(arg):
                next(cycles)
            cycles.close()
            return StepResult(step, True, f"{arg} cycles", cycles=arg)
        if a == "mark":
            latest = self._latest()
            self.marks[arg] = {(cyl, m): _metric(r, m) for cyl, r in latest.items() if r
                               for m in REPORT_METRICS}
            return StepResult(step, True, f"marked {arg!r}")
        if a == "reinit":
            if arg == "all":
                c.request_reinit()
            else:
                c.request_reinit(arg.get("cylinder"), arg.get("stop"))
            return StepResult(step, True, "reinitialisation acknowledged")
        if a == "pattern":
            if arg == "clear":
                c.clear_manual_pattern()
                return StepResult(step, True, "manual override cleared")
            values = {k: arg[k] for k in PATTERN_KEYS}
            c.set_manual_pattern(arg.get("cylinder"), **values)
            return StepResult(step, True, "manual pattern accepted")
        if a == "expect_rejected":
            from .client import CommandRejected
            p = arg["pattern"]
            try:
                c.set_manual_pattern(p.get("cylinder"), **{k: p[k] for k in PATTERN_KEYS})
            except CommandRejected as exc:
                return StepResult(step, True, f"rejected as expected: {exc}")
            except ValueError as exc:
                return StepResult(step, True, f"refused before sending: {exc}")
            c.clear_manual_pattern(p.get("cylinder"))
            return StepResult(step, False, "the ECU accepted a pattern that should be rejected")
        # expect
        within = arg.get("within_cycles", 0)
        cycles = self._fresh_cycles()
        ok, detail = self._evaluate(arg)
        n = 0
        while not ok and n < within:
            next(cycles)
            n += 1
            ok, detail = self._evaluate(arg)
        cycles.close()
        suffix = f" after {n} cycles" if within else ""
        return StepResult(step, ok, detail + suffix, cycles=n)

    def run(self, scenario: Scenario) -> ScenarioReport:
        report = ScenarioReport(scenario)
        for step in scenario.steps:
            self.on_progress(step.index, step.label or step.action)
            report.results.append(self.run_step(step))
        return report


def report_table(report: ScenarioReport):
    """A rich table of the results."""
    from rich.table import Table
    table = Table(title=f"scenario {report.scenario.name}: "
                        f"{'all expectations held' if report.ok else 'EXPECTATIONS FAILED'}")
    for col in ("#", "step", "result", "cycles", "detail"):
        table.add_column(col)
    for r in report.results:
        table.add_row(str(r.step.index), r.step.label or r.step.action,
                      "[green]ok[/green]" if r.ok else "[red]FAIL[/red]", str(r.cycles), r.detail)
    return table
