"""The bench tool against the real emulator on python-can's virtual bus:
one-shot commands with and without an ECU, scenarios that pass and ones that
must fail, the dashboard and the interactive session headless."""

import threading
import time
import uuid
from pathlib import Path

import can
import cantools
import pytest

from bench_tool.cli import main
from bench_tool.client import BenchClient
from bench_tool.dashboard import DashboardModel, render_text, sparkline
from bench_tool.scenario import ScenarioError, ScenarioRunner, load_scenario, parse_scenario
from ecu_emulator.can_node import CanNode
from ecu_emulator.ecu import Ecu, EcuConfig, warm_up
from waiting import wait_until

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
DBC = SCENARIOS.parent / "dbc" / "cng_injector.dbc"


@pytest.fixture
def emulator(request):
    """A running emulator on a fresh virtual channel: as fast as possible, or at
    the speed of an indirect parameter (``1.0`` = real time)."""
    speed = getattr(request, "param", None)
    channel = f"bench-test-{uuid.uuid4().hex[:8]}"
    stop = threading.Event()
    warm_up()       # as the CLI does: no JIT in the node's first cycle
    with can.Bus(interface="virtual", channel=channel) as bus:
        node = CanNode(Ecu(EcuConfig(), seed=3), bus)
        thread = threading.Thread(target=node.run, args=(stop,), kwargs={"speed": speed}, daemon=True)
        thread.start()
        # running before a one-shot command (1.5 s to answer) is given it
        wait_until(lambda: node.stats.cycles > 0, 60, "the emulator's first cycle")
        yield channel
        stop.set()
        thread.join(timeout=5)


@pytest.fixture
def client(emulator):
    # generous: the emulator thread shares two loaded cores with the test run
    with can.Bus(interface="virtual", channel=emulator) as bus, \
            BenchClient(bus, response_timeout_s=10.0) as c:
        c.set_operating_point(n_engine_rpm=3000, t_inj_us=4500, u_supply_V=12.0, p_gas_bar=9.3,
                              T_coil_degC=58.7)
        yield c


def bus_args(channel):
    return ["--interface", "virtual", "--channel", channel]


@pytest.mark.parametrize("argv", [
    ["set", "--rpm", "3000", "--t-inj", "4500", "--supply", "13.5"], ["reinit", "--cylinder", "2"], ["mode", "table_only"],
    ["strategy", "spsa", "--cylinder", "2"],
    ["pattern", "--cylinder", "1", "--t-p-o", "1400", "--t-b-o", "300", "--t-p-c", "950",
     "--t-b-c", "600"],
])
def test_one_shot_commands_without_ecu_fail_clearly_and_fast(argv, capsys):
    t0 = time.monotonic()
    code = main(argv + bus_args(f"nobody-{uuid.uuid4().hex[:8]}"))
    assert code == 3
    assert time.monotonic() - t0 < 15.0     # generous (load): catches a command that hangs
    assert "no ECU answering" in capsys.readouterr().out


def test_one_shot_commands_with_ecu(emulator, capsys):
    assert main(["set", "--rpm", "3000", "--t-inj", "4500", "--supply", "12"] + bus_args(emulator)) == 0
    assert main(["mode", "closed_loop_1d"] + bus_args(emulator)) == 0
    assert main(["reinit", "--cylinder", "3", "--stop", "opening"] + bus_args(emulator)) == 0
    ok = ["pattern", "--cylinder", "1", "--t-p-o", "1400", "--t-b-o", "300", "--t-p-c", "950",
          "--t-b-c", "600"]
    assert main(ok + bus_args(emulator)) == 0
    # a brake overlapping the end of the main pulse is outside the safe limits
    unsafe = ["pattern", "--cylinder", "1", "--t-p-o", "4300", "--t-b-o", "400", "--t-p-c", "950",
              "--t-b-c", "600"]
    assert main(unsafe + bus_args(emulator)) == 1
    assert main(["pattern", "--clear"] + bus_args(emulator)) == 0
    out = capsys.readouterr().out
    assert "acknowledged" in out and "rejected by the ECU" in out


def test_strategy_command_switches_and_the_dashboard_shows_it(emulator, client, capsys):
    assert client.wait_for(lambda: client.status().strategy, 60) == "dfp"
    assert main(["strategy", "nelder_mead", "--cylinder", "2"] + bus_args(emulator)) == 0
    assert "strategy nelder_mead on cylinder 2, both stop(s) acknowledged" in capsys.readouterr().out
    client.wait_for(lambda: client.status().strategy == "mixed", 60)
    assert main(["strategy", "bayes"] + bus_args(emulator)) == 0
    client.wait_for(lambda: client.status().strategy == "bayes", 60)
    model = DashboardModel(client).start()
    try:
        wait_until(lambda: "strategy bayes" in render_text(model.snapshot()), 60,
                   "the dashboard showing the active strategy")
    finally:
        model.stop()
    with pytest.raises(SystemExit):            # argparse: not a strategy of the contract
        main(["strategy", "cmaes"] + bus_args(emulator))
    assert "invalid choice: 'cmaes'" in capsys.readouterr().err


def test_shipped_scenario_passes(client):
    report = ScenarioRunner(client).run(load_scenario(SCENARIOS / "bench_request_and_limits.toml"))
    assert report.ok, [(r.step.label or r.step.action, r.detail) for r in report.results if not r.ok]
    assert report.n_expectations >= 4


def test_scenario_that_must_fail_fails(emulator, capsys):
    assert main(["scenario", str(SCENARIOS / "must_fail.toml")] + bus_args(emulator)) == 1
    assert "FAIL" in capsys.readouterr().out


def test_fig11_scenario_runs_and_reports_every_step(emulator, capsys):
    code = main(["scenario", str(SCENARIOS / "fig11_supply_step.toml")] + bus_args(emulator))
    out = capsys.readouterr().out
    assert "supply_voltage" in out          # the supervisor's reason, in the report table
    assert code == 0, out


@pytest.mark.parametrize("text, needle", [
    ("[[steps]]\nfly = 1\n", "exactly one action"),
    ("name = 1\n", r"no \[\[steps\]\]"),
    ("[[steps]]\nexpect = { metric = 'colour', below = 1 }\n", "metric 'colour'"),
    ("[[steps]]\nexpect = { metric = 'w_open' }\n", "exactly one of"),
    ("[[steps]]\nmode = 'warp'\n", "unknown mode"),
    ("[[steps]]\nset = { speed = 1 }\n", "set takes"),
    ("[[steps\n", "not valid TOML"),
])
def test_bad_scenario_files_name_the_step(text, needle):
    with pytest.raises(ScenarioError, match=needle):
        parse_scenario(text)


def test_bad_scenario_file_exits_2(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[[steps]]\nwait_cycles = -1\n")
    assert main(["scenario", str(bad), "--embedded"]) == 2
    assert "step 1" in capsys.readouterr().out


def test_sparkline_is_log_scaled():
    line = sparkline([1e-6, 1e-4, 1e-1, None])
    assert line[0] == "▁" and line[2] == "█" and line[3] == " "
    assert line[0] < line[1] < line[2]


def test_dashboard_shows_all_eight_optimisers(client):
    model = DashboardModel(client).start()

    def complete_view():        # the model fills as reports arrive: wait for it
        text = render_text(model.snapshot())
        rows = all(f"│ {cyl} " in text for cyl in "1234")
        stops = text.count("opening") >= 4 and text.count("closing") >= 4
        return text if rows and stops and "ECU running" in text and "frames/s" in text else ""
    try:
        wait_until(complete_view, 60, "a dashboard with four cylinders' two optimisers")
    finally:
        model.stop()


# In real time, as a bench runs it: an emulator thread running as fast as possible
# holds the GIL nearly all the time (its numba kernels do not release it), and every
# key the headless app handles then waits for it (1-2 s a key, 30 s for this test).
@pytest.mark.parametrize("emulator", [1.0], indirect=True, ids=["real_time"])
def test_interactive_keys_change_the_operating_point_on_the_bus(client, tmp_path):
    import asyncio

    from bench_tool.interactive import BenchApp

    async def scenario():
        app = BenchApp(client, record_path=str(tmp_path / "session.asc"))
        async with app.run_test() as pilot:
            await pilot.press("U", "U")                 # supply +1.0 V
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:
                await pilot.pause(0.2)
                st = client.status()
                if abs(st.u_supply_meas_V - 13.0) < 0.3:
                    break
            assert abs(client.status().u_supply_meas_V - 13.0) < 0.3
            assert app.model.operating_point["u_supply_V"] == pytest.approx(13.0)
            await pilot.press("s")                      # start recording
            recorded_from = client.frames_rx
            while client.frames_rx < recorded_from + 200 and time.monotonic() < deadline + 60:
                await pilot.pause(0.05)
            await pilot.press("s")                      # stop
            await pilot.press("colon")
            await pilot.press(*"set p 8", "enter")
            deadline = time.monotonic() + 60            # the ECU measures what was sent
            while abs(client.status().p_gas_meas_bar - 8.0) >= 0.3 and time.monotonic() < deadline:
                await pilot.pause(0.1)
            assert abs(client.status().p_gas_meas_bar - 8.0) < 0.3
            view = render_text(app.model.snapshot())     # what the view is showing
            assert "p_gas_bar 8" in view and "u_supply_V 13" in view
            await pilot.press("q")
    asyncio.run(scenario())
    # the recording holds what the ECU sent meanwhile: its frames, and its status
    # measuring the 13 V that the keys asked for
    status = cantools.database.load_file(str(DBC)).get_message_by_name("ECU_Status")
    frames = list(can.LogReader(str(tmp_path / "session.asc")))
    assert len(frames) >= 100
    assert {0x210, 0x211, 0x212, 0x213, status.frame_id} <= {f.arbitration_id for f in frames}
    supply = [status.decode(f.data)["U_supply_meas_V"] for f in frames
              if f.arbitration_id == status.frame_id]
    assert supply == pytest.approx([13.0] * len(supply), abs=0.3)
