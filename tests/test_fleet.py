"""``bench-tool fleet`` on real Dask clusters (no mocks): serial, a
2-worker LocalCluster and a scheduler and worker started here with
``dask scheduler`` / ``dask worker`` give the same injectors; a failing
injector is named and the exit code is non-zero. Small fleets (3
injectors, one operating point, 3 cycles, the --quick W_best search)."""

from __future__ import annotations

import functools
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bench_tool.cli import main as bench_main
from bench_tool.fleet_cli import scenario_steps
from ecu_emulator.studies.fleet import FleetSpec, FleetStep, InjectorTask, run_injector
from ecu_emulator.studies.metrics import QUICK_SEARCH
from procs import end_group, popen_group
from waiting import PipeReader

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
ONE_POINT = """name = "one_point"
[[steps]]
set = { n_engine_rpm = 3000, t_inj_us = 4500, u_supply_V = 12.0, p_gas_bar = 9.3, T_coil_degC = 58.7 }
[[steps]]
wait_cycles = 3
[[steps]]
expect = { metric = "w_open_true", cylinders = "all", below = 0.0, within_cycles = 1 }
"""
N = 3


def fleet(tmp: Path, name: str, *extra: str, scenario: str = ONE_POINT) -> tuple[int, dict]:
    sc = tmp / f"{name}.toml"
    sc.write_text(scenario)
    out = tmp / name
    rc = bench_main(["fleet", "--injectors", str(N), "--scenario", str(sc), "--quick",
                     "--seed", "4", "--no-progress", "--out", str(out), *extra])
    return rc, json.loads((out / "fleet.json").read_text())


@pytest.fixture(scope="module")
def serial(tmp_path_factory) -> dict:
    rc, doc = fleet(tmp_path_factory.mktemp("serial"), "serial", "--workers", "0")
    assert rc == 0
    return doc


def test_serial_fleet_json_has_every_injector_and_the_summary(serial, tmp_path_factory):
    assert serial["complete"] and serial["failures"] == []
    assert [inj["index"] for inj in serial["injectors"]] == list(range(N))
    for inj in serial["injectors"]:
        for stop in ("opening", "closing"):
            assert len(inj["cycles_to_converge"][stop]) == 1      # one operating point
            assert len(inj["trajectory"][stop]) == 4              # 3 + 1 cycles
            assert inj["mean_over_best"][stop][0] > 0
        assert isinstance(inj["cliff_hits"], int) and isinstance(inj["never_converged"], int)
    # injectors differ (each drawn from the scatter with its own seed)
    assert len({inj["injector"]["r20_ohm"] for inj in serial["injectors"]}) == N
    s = serial["summary"]
    assert s["injectors"] == N and s["failed_tasks"] == 0
    assert s["opening"]["episodes"] == N
    assert set(s["opening"]["mean_over_best"]) >= {"median", "p95", "max"}
    assert serial["w_best_search"]["locate_at_nominal_pressure"]["coarse_us"] == pytest.approx(80.0)


def test_local_cluster_of_two_workers_gives_the_serial_result(serial, tmp_path):
    rc, doc = fleet(tmp_path, "two", "--workers", "2")
    assert rc == 0
    assert doc["injectors"] == serial["injectors"]
    assert "2 workers" in doc["ran_on"]
    for png in ("cycles_to_converge.png", "energy_ratio.png", "worst_trajectories.png"):
        assert (tmp_path / "two" / png).stat().st_size > 1000


def test_failing_injectors_are_named_and_the_exit_code_is_1(tmp_path):
    bad = ONE_POINT.replace("u_supply_V = 12.0", "u_supply_V = 30.0")
    rc, doc = fleet(tmp_path, "bad", "--workers", "0", scenario=bad)
    assert rc == 1
    assert [f["index"] for f in doc["failures"]] == list(range(N))
    assert all(f["error"].startswith("ValueError: u_supply_V = 30.0 is outside") for f in
               doc["failures"])
    assert doc["summary"]["failed_tasks"] == N and doc["injectors"] == []


def test_scenario_file_becomes_the_fleet_schedule():
    steps = scenario_steps(REPO / "scenarios" / "fig11_supply_step.toml")
    assert [s.action for s in steps] == ["set", "mode", "cycles", "cycles", "set", "cycles",
                                         "cycles", "cycles"]
    assert steps[2] == FleetStep("cycles", 40) and steps[4].arg == {"u_supply_V": 10.0}


def _wait_for(cond, timeout_s: float, what: str):
    t_end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > t_end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def test_fleet_on_a_scheduler_and_worker_started_here(serial, tmp_path):
    sched_file = tmp_path / "scheduler.json"
    env = dict(os.environ, NUMBA_NUM_THREADS="1")
    log = open(tmp_path / "dask.log", "w")
    procs = [popen_group([str(BIN / "dask"), "scheduler", "--host", "127.0.0.1",
                               "--port", "0", "--no-dashboard", "--scheduler-file",
                               str(sched_file)], stdout=log, stderr=subprocess.STDOUT, env=env)]
    try:
        _wait_for(lambda: sched_file.exists() and sched_file.stat().st_size > 0 and
                  "address" in sched_file.read_text(), 60, "the scheduler file")
        address = json.loads(sched_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        procs.append(popen_group([str(BIN / "dask"), "worker", "--scheduler-file",
                                  str(sched_file), "--host", "127.0.0.1", "--nthreads", "1",
                                  "--nworkers", "1", "--no-dashboard"],
                                 stdout=log, stderr=subprocess.STDOUT, env=env, cwd=tmp_path))
        from distributed import Client
        with Client(address, timeout=30) as c:
            c.wait_for_workers(1, timeout=120)
        rc, doc = fleet(tmp_path, "external", "--scheduler", address)
        assert rc == 0
        assert doc["injectors"] == serial["injectors"]
        assert address in doc["ran_on"]
    finally:
        # the worker first (its nanny ends its worker process), then the scheduler;
        # each whole group is killed after, so no worker process outlives the test
        for p in reversed(procs):
            end_group(p, signal.SIGTERM, timeout_s=30)
        log.close()


def test_unreachable_scheduler_exit_3(tmp_path, capsys, monkeypatch):
    # nothing listens on port 9: the connection is refused at once and dask
    # retries it until its time-out, which need not be the CLI's default 10 s
    from ecu_emulator.studies import engine
    monkeypatch.setattr(engine, "EngineConfig", functools.partial(engine.EngineConfig, connect_timeout_s=1.0))
    rc = bench_main(["fleet", "--injectors", "1", "--scheduler", "tcp://127.0.0.1:9", "--quick",
                     "--no-progress", "--out", str(tmp_path / "x")])
    assert rc == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot connect to the Dask scheduler" in err[0]




def test_ctrl_c_of_the_cli_writes_what_is_done_marked_incomplete(tmp_path):
    """``bench-tool fleet`` on its own LocalCluster, interrupted as a terminal's
    Ctrl-C does it (SIGINT to its whole process group: the CLI and its Dask
    workers) once its progress shows a finished injector: exit 130, "interrupted"
    in its output, fleet.json with the injectors done so far and ``complete: false``.

    Why an earlier version (the CLI run inside the pytest process, interrupted
    with ``_thread.interrupt_main()``) saw exit 0, the run having gone to its end:
    a test run started as a background job has SIGINT ignored, and then
    interrupt_main() does nothing; ``conftest.py`` now restores Python's handler,
    so this child starts with the default disposition. The run is far longer
    than the time from the first finished injector to the interrupt (400
    injectors), so it is still going when the SIGINT comes, and the output must
    say it was interrupted.
    """
    n = 400
    sc = tmp_path / "one.toml"
    sc.write_text(ONE_POINT)
    out = tmp_path / "int"
    env = dict(os.environ, NUMBA_NUM_THREADS="1")
    proc = popen_group([str(BIN / "bench-tool"), "fleet",
                        "--injectors", str(n), "--scenario", str(sc), "--quick", "--seed", "4",
                        "--workers", "2", "--out", str(out)],
                       cwd=tmp_path, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                       stderr=subprocess.PIPE, text=True)
    stdout, stderr = PipeReader(proc.stdout, "fleet stdout"), PipeReader(proc.stderr, "fleet stderr")
    try:
        # the plain progress lines (stderr is not a terminal): "injector: D of N done"
        stderr.wait_for(rf"^injector: [1-9]\d* of {n} done", 300)
        os.killpg(proc.pid, signal.SIGINT)
        proc.wait(timeout=120)
    finally:
        end_group(proc, signal.SIGKILL)
    text = stdout.text() + stderr.text()
    assert proc.returncode == 130, text
    assert re.search(rf"interrupted: \d+ of {n} injectors done", text), text
    assert "Traceback" not in text, text
    doc = json.loads((out / "fleet.json").read_text())
    assert doc["complete"] is False and doc["n_injectors"] == n
    done = [inj["index"] for inj in doc["injectors"]]
    assert 1 <= len(done) < n and done == sorted(set(done))
    # what was written is the injectors' real result (the serial path, in this process)
    spec = FleetSpec(steps=scenario_steps(sc), seed=4, space=QUICK_SEARCH)
    first = doc["injectors"][0]
    assert first == json.loads(json.dumps(run_injector(InjectorTask(first["index"], spec))))
