"""An independent truth injector for the measured-data loop's tests (issue 10, part 5).

It shares no code with ``ecu_emulator.plant`` (nothing is imported from
``ecu_emulator``; only the measurement *file format* writer of
``bench_tool.identify.measurement`` is used): its own right-hand side under
``scipy.integrate.solve_ivp`` with event location for the impacts, a
Froehlich-Kennelly B-H law, an iron + parasitic gap + working gap circuit, a
driver with supply / sense / off states and a Zener clamp, copper resistance
over temperature, spring with preload, gas force and damping. See
:mod:`.model` for the equations, :mod:`.family` for the ranges and how every
draw is made to open and close, :mod:`.files` for the file variants.

Usage (from a test, ``tests/`` is on ``sys.path``; from a script, put the
repository's ``tests`` folder on ``sys.path`` first)::

    from truth_injector import draw_injector, draw_events, write_case, read_truth

    draw = draw_injector(seed=3)                 # opens and closes at every corner
    inj = draw.injector                          # a frozen TruthInjector
    inj = inj.with_effect("eddy_current", 300.0) # optional: an effect at a knob value
    specs = draw_events(inj, n_events=12, seed=3)
    traces = simulate_events(inj, specs)         # noise-free, 100 kHz, ~0.1 s per event
    write_case("case.csv", inj, specs, seed=3, traces=traces)          # + case.truth.json
    write_case("case_i.csv", inj, specs, seed=3, traces=traces, with_lift=False)    # current only
    write_case("case_cmd.csv", inj, specs, seed=3, traces=traces, with_u_coil=False)
    inj2, record = read_truth("case.csv")        # the injector back, plus per-event truth

    # an effect at a strength of 10 noise levels (RMS of the change over all samples)
    value = knob_for_noise_levels(draw.injector, specs, "stop_adhesion", 10.0)

From a shell: ``cd tests && python -m truth_injector --out case.csv --seed 3
--effect eddy_current --levels 10 [--no-lift] [--commanded-u]``.

Drive edges fall on the 100 kHz sample grid (``draw_events(grid_hz=...)``;
None puts them anywhere). Files "without u_coil" carry the commanded voltage
in ``u_coil_V`` (the format requires the column) and the metadata
``u_coil_recorded: false``; ``lift_recorded`` says the same for the lift.

Effects (name -> knob of :class:`Effects`, see :data:`EFFECT_KNOBS`):
``eddy_current`` (shorted secondary, S), ``stop_adhesion`` (N at the pole),
``lift_dependent_gas_force`` (fraction lost at full lift), ``hysteresis``
(A/m, play operator on B), ``flux_leakage`` (leakage permeance / gap
permeance at full gap) and, outside the project's library,
``elastic_pole_stop`` (contact stiffness N/m; *smaller* is stronger).

The truth record (``*.truth.json``) holds the whole injector
(``record["injector"]``, loadable with :meth:`TruthInjector.from_dict`), the
active effects and their knobs, a summary (stroke, R20, turns, ...) and per
event the operating point, the pattern, ``R(T)``, opening / closing times and
first impact velocities.
"""

from .family import Draw, draw_events, draw_injector, on_grid, opens_and_closes
from .files import read_truth, simulate_events, to_measurement, truth_file, truth_record, write_case
from .model import Impact, TruthTrace, event_model, simulate
from .parameters import (EFFECT_KNOBS, LIBRARY_EFFECTS, Coil, Effects, EventSpec, Magnetics, Mechanics,
                         PowerStage, Steel, TruthInjector)
from .strength import effect_size, knob_for_noise_levels

__all__ = [
    "EFFECT_KNOBS", "LIBRARY_EFFECTS", "Coil", "Draw", "Effects", "EventSpec", "Impact", "Magnetics",
    "Mechanics", "PowerStage", "Steel", "TruthInjector", "TruthTrace", "draw_events", "draw_injector",
    "effect_size", "event_model", "knob_for_noise_levels", "on_grid", "opens_and_closes", "read_truth", "simulate",
    "simulate_events", "to_measurement", "truth_file", "truth_record", "write_case",
]
