"""``bench-tool identify``: JSON, report, list of effects, bad input -> one line and exit 2."""

from __future__ import annotations

import gzip
import json

import pytest

from bench_tool.identify.synth import SynthConfig, simulate_measurement
from bench_tool.identify_cli import main
from ecu_emulator.plant import EFFECTS

FAST = ["--free", "coil.r20_ohm,mechanics.mass_kg,mechanics.f_preload_N", "--candidates",
        "coil_resistance,eddy_current", "--max-effects", "1", "--no-progress"]


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    cfg = SynthConfig(effect="eddy_current", strength=1000.0, events=4, seed=1, spread=0.0,
                      t_inj_range_s=(3.0e-3, 3.5e-3), t_record_after_off_s=2.5e-3)
    path, _ = simulate_measurement(cfg, d / "rec.csv")
    return path


def test_drive_choices_are_the_models():
    from bench_tool.identify.model import DRIVES
    from bench_tool.identify_cli import DRIVE_CHOICES
    assert DRIVE_CHOICES == DRIVES


def test_list_effects(capsys):
    assert main(["identify", "--list-effects"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert [line.split()[0] for line in out] == list(EFFECTS)
    assert all(EFFECTS[line.split()[0]].summary in line for line in out)


def test_json_report_and_validate_files(recording, tmp_path, capsys):
    report = tmp_path / "report"
    rc = main(["identify", str(recording), "--json", "--report", str(report), *FAST])
    assert rc == 0
    d = json.loads(capsys.readouterr().out)
    for key in ("added_effects", "before", "after", "unexplained"):
        assert key in d
    for key in ("current_nrmse", "fit_pct", "lift_rms_m"):
        assert key in d["before"] and key in d["after"]
    assert d["added_effects"] == ["eddy_current"]
    assert d["after"]["current_nrmse"] < d["before"]["current_nrmse"] / 3
    assert d["effects"][0]["ci95"][0] <= d["effects"][0]["strength"] <= d["effects"][0]["ci95"][1]
    md = (report / "report.md").read_text()
    assert "Before and after" in md and "eddy_current" in md
    for png in ("residuals_before.png", "residuals_after.png", "traces.png", "autocorrelation.png"):
        assert (report / png).read_bytes()[:4] == b"\x89PNG"
    assert json.loads((report / "result.json").read_text())["added_effects"] == ["eddy_current"]
    # --validate: the held-out events come from another file
    other, _ = simulate_measurement(SynthConfig(effect="eddy_current", strength=1000.0, events=2,
                                                seed=8, spread=0.0, t_inj_range_s=(3e-3, 3.5e-3),
                                                t_record_after_off_s=2.5e-3), tmp_path / "val.csv")
    rc = main(["identify", str(recording), "--validate", str(other), "--json", *FAST])
    assert rc == 0
    d = json.loads(capsys.readouterr().out)
    assert d["validation"]["mode"] == "files" and len(d["validation"]["events"]) == 2


def _bad_files(tmp_path, good_text: str) -> dict[str, tuple[str, str]]:
    """name -> (file text or bytes marker, expected fragment of the message)."""
    lines = good_text.splitlines()
    header_at = next(i for i, l in enumerate(lines) if l.startswith("event,"))
    first = header_at + 1
    cols = lines[header_at].split(",")

    def with_cell(row: int, col: str, value: str) -> str:
        out = list(lines)
        cells = out[row].split(",")
        cells[cols.index(col)] = value
        out[row] = ",".join(cells)
        return "\n".join(out) + "\n"

    return {
        "not_a_number": (with_cell(first + 3, "i_coil_A", "abc"), f":{first + 4}: column i_coil_A:"),
        "nan": (with_cell(first + 5, "u_coil_V", "nan"), f":{first + 6}: column u_coil_V:"),
        "empty_required": (with_cell(first + 2, "time_s", ""), f":{first + 3}: column time_s:"),
        "time_back": (with_cell(first + 4, "time_s", "0"), f":{first + 5}: column time_s:"),
        "bad_drive": (with_cell(first + 1, "drive", "7"), f":{first + 2}: column drive:"),
        "no_format_line": ("\n".join(lines[1:]) + "\n", ":1:"),
        "missing_column": ("\n".join(lines[:header_at] + [lines[header_at].replace("i_coil_A", "i_A")]
                                     + lines[header_at + 1:]) + "\n", "i_coil_A"),
        "short_row": ("\n".join(lines[:first + 2] + [",".join(lines[first + 2].split(",")[:3])]
                                + lines[first + 3:]) + "\n", f":{first + 3}:"),
    }


def test_bad_files_exit_2_with_file_line_column(recording, tmp_path, capsys):
    good = recording.read_text()
    for name, (text, fragment) in _bad_files(tmp_path, good).items():
        path = tmp_path / f"{name}.csv"
        path.write_text(text)
        rc = main(["identify", str(path), "--no-progress"])
        err = capsys.readouterr().err.strip()
        assert rc == 2, name
        assert err.startswith("error: ") and str(path) in err and fragment in err, (name, err)
        assert len(err.splitlines()) == 1 and "Traceback" not in err, name


def test_broken_gzip_and_missing_file(recording, tmp_path, capsys):
    gz = tmp_path / "cut.csv.gz"
    gz.write_bytes(gzip.compress(recording.read_bytes())[:200])
    for path in (gz, tmp_path / "absent.csv"):
        rc = main(["identify", str(path), "--no-progress"])
        err = capsys.readouterr().err.strip()
        assert rc == 2 and str(path) in err and len(err.splitlines()) == 1


def test_events_the_plant_cannot_be_driven_with(tmp_path, capsys):
    lines = ["# cng-injector measurement v1", "event,time_s,u_coil_V,i_coil_A,drive"]
    lines += [f"0,{k * 1e-5:.5f},0.0,0.0,0" for k in range(50)]
    path = tmp_path / "never_on.csv"
    path.write_text("\n".join(lines) + "\n")
    assert main(["identify", str(path), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "event 0" in err and "never connected" in err


@pytest.mark.parametrize("extra, fragment", [
    (["--set", "mechanics.nonsense=1"], "unknown model parameter"),
    (["--set", "coil.n_turns"], "NAME=VALUE"),
    (["--candidates", "gremlins"], "unknown effect"),
    (["--free", "coil.turns"], "unknown model parameter"),
])
def test_bad_options(recording, capsys, extra, fragment):
    assert main(["identify", str(recording), "--no-progress", *extra]) == 2
    err = capsys.readouterr().err
    assert fragment in err and len(err.strip().splitlines()) == 1


def test_bad_prior_file(recording, tmp_path, capsys):
    prior = tmp_path / "prior.json"
    prior.write_text("{not json")
    assert main(["identify", str(recording), "--prior", str(prior), "--no-progress"]) == 2
    assert "not valid JSON" in capsys.readouterr().err


def test_no_files(capsys):
    assert main(["identify"]) == 2
    assert "at least one measurement FILE" in capsys.readouterr().err


def test_lut_from_the_corrected_model(recording, tmp_path, capsys):
    """--lut: the controller's base-value table calibrated on the corrected model
    (quick grid here; the closed-loop comparison is scripts/bench_identify.py --closed-loop)."""
    from ecu_emulator.controller.channel import BaseTable

    out = tmp_path / "lut.json"
    assert main(["identify", str(recording), "--json", "--lut", str(out), "--lut-quick", *FAST]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["lut"]["effects"] == [{"name": "eddy_current", "strength": d["effects"][0]["strength"]}]
    table = BaseTable.load(out)
    assert table.relative.values.shape == (2, 2, 2, 2, 2)
    assert (table.relative.values[..., 1] > 0).all()           # brake widths


def test_lut_bad_name(recording, tmp_path, capsys):
    assert main(["identify", str(recording), "--lut", str(tmp_path / "lut.txt"), *FAST]) == 2
    assert ".json or .npz" in capsys.readouterr().err


def test_watchdog_ends_a_stuck_simulation_with_one_message():
    """A batch simulation that does not return (the compiled plant cannot be
    interrupted) ends the process with exit 1 and one line naming the batch;
    time spent outside a batch is not watched."""
    import subprocess
    import sys
    script = (
        "import time\n"
        "from bench_tool.identify.evaluate import Watchdog, _watched\n"
        "with Watchdog(limit_s=1.0):\n"
        "    time.sleep(2.5)\n"
        "    print('idle ok', flush=True)\n"
        "    with _watched('12 events, effects none'):\n"
        "        time.sleep(60)\n"
        "print('not reached')\n")
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=45)
    assert proc.returncode == 1
    assert proc.stdout.split() == ["idle", "ok"]
    err = proc.stderr.strip().splitlines()
    assert len(err) == 1 and "did not return within 1 s (12 events, effects none)" in err[0]
