"""MDF4 measurement files: same result as the CSV path, or one clear error naming the channel.

Files are written with asammdf itself (through :func:`write_mdf` or directly
with other units, time bases and broken content) and read back through the
one reader interface, :func:`read_measurement`.
"""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
from asammdf import MDF, Signal

from bench_tool.identify.mdf import ChannelRef, parse_channel_map, write_mdf
from bench_tool.identify.measurement import (MeasuredEvent, Measurement, MeasurementFormatError,
                                             read_measurement, write_measurement)

FULL_MAP = ("event=event,time_s=time_s,u_coil_V=CH1,i_coil_A=CH2,lift_m=Lift,u_supply_V=u_supply_V,"
            "coil_temp_C=coil_temp_C,p_gas_bar=p_gas_bar,drive=drive")
RENAME = {"u_coil_V": "CH1", "i_coil_A": "CH2", "lift_m": "Lift"}
UNITS = {"i_coil_A": "mA", "lift_m": "µm", "u_coil_V": "mV", "time_s": "ms", "coil_temp_C": "K",
         "p_gas_bar": "kPa"}


def _event(k: int, rng: np.random.Generator, n: int = 400, uniform: bool = True) -> MeasuredEvent:
    step = np.full(n - 1, 1e-5) if uniform else rng.uniform(4e-6, 16e-6, n - 1)
    t = np.concatenate(([0.0], np.cumsum(step)))
    drive = np.where(t < 2e-3, 1, 2).astype(np.int64)
    i = np.where(drive == 1, 2.0 * (1 - np.exp(-t / 5e-4)), 0.05) + 5e-3 * rng.standard_normal(n)
    lift = np.clip((t - 1e-3) * 0.3, 0, 2.5e-4)
    return MeasuredEvent(event=k, time_s=t, u_coil_V=np.where(drive == 1, 12.0, -40.0), i_coil_A=i,
                         lift_m=lift, u_supply_V=np.full(n, 12.0 + 0.1 * k), coil_temp_C=np.full(n, 30.0 + k),
                         p_gas_bar=np.full(n, 8.0), drive=drive)


@pytest.fixture(scope="module")
def measurement() -> Measurement:
    rng = np.random.default_rng(3)
    return Measurement(metadata={"source": "bench 3"}, events=tuple(_event(k, rng) for k in range(3)))


def _assert_same(a: Measurement, b: Measurement, rtol: float = 0.0) -> None:
    assert a.event_numbers == b.event_numbers
    for ea, eb in zip(a.events, b.events):
        for name in ("time_s", "u_coil_V", "i_coil_A", "lift_m", "u_supply_V", "coil_temp_C", "p_gas_bar"):
            x, y = getattr(ea, name), getattr(eb, name)
            assert (x is None) == (y is None), name
            if x is not None:
                np.testing.assert_allclose(y, x, rtol=rtol, atol=1e-18 if rtol else 0.0, err_msg=name)
        np.testing.assert_array_equal(ea.drive, eb.drive)


def _error(path, channels=None) -> str:
    with pytest.raises(MeasurementFormatError) as info:
        read_measurement(path, channels)
    text = str(info.value)
    assert text.startswith(str(path)) and "\n" not in text
    return text


def test_same_result_as_the_csv_path(tmp_path, measurement):
    csv = write_measurement(tmp_path / "m.csv", measurement)
    mf4 = write_mdf(tmp_path / "m.mf4", read_measurement(csv))
    from_csv, from_mdf = read_measurement(csv), read_measurement(mf4)
    assert list(from_mdf.events) == list(from_csv.events)  # bit-identical arrays
    assert from_mdf.metadata["source"] == "bench 3" and from_mdf.metadata["format"] == "ASAM MDF 4.10"


def test_other_names_and_units_are_converted(tmp_path, measurement):
    mf4 = write_mdf(tmp_path / "u.mf4", measurement, names=RENAME, units=UNITS)
    got = read_measurement(mf4, FULL_MAP)
    _assert_same(measurement, got, rtol=1e-12)
    with MDF(mf4) as raw:  # the file really holds mA, µm and K
        assert raw.get("CH2").unit == "mA" and raw.get("Lift").unit == "µm"
        assert raw.get("CH2").samples.max() > 1000.0


def test_non_uniform_sampling_and_master_time(tmp_path):
    rng = np.random.default_rng(5)
    m = Measurement(events=tuple(_event(k, rng, uniform=False) for k in range(2)))
    mf4 = write_mdf(tmp_path / "j.mf4", m)
    _assert_same(m, read_measurement(mf4))
    # Without a time_s channel, each event's time is the master time from its first sample.
    no_time = "event=event,u_coil_V=u_coil_V,i_coil_A=i_coil_A,drive=drive"
    got = read_measurement(mf4, no_time)
    for a, b in zip(m.events, got.events):
        np.testing.assert_allclose(b.time_s, a.time_s, rtol=0, atol=1e-15)
        assert b.lift_m is None


def test_one_event_without_an_event_channel(tmp_path, measurement):
    one = Measurement(events=measurement.events[:1])
    mf4 = write_mdf(tmp_path / "one.mf4", one)
    got = read_measurement(mf4, "u_coil_V=u_coil_V,i_coil_A=i_coil_A")
    assert got.event_numbers == (0,)
    np.testing.assert_allclose(got.events[0].time_s, one.events[0].time_s, atol=1e-15)


def _write_raw(path, groups: list[list[Signal]]):
    mdf = MDF(version="4.10")
    for signals in groups:
        mdf.append(signals)
    mdf.save(path, overwrite=True)
    mdf.close()
    return path


def _fast(t, u=None, i=None, **extra):
    n = t.size
    sigs = [Signal(np.full(n, 12.0) if u is None else u, t, name="U", unit="V"),
            Signal(np.linspace(0, 2, n) if i is None else i, t, name="I", unit="A")]
    return sigs + [Signal(v, t, name=k, unit=unit) for k, (v, unit) in extra.items()]


def test_slow_channels_are_interpolated_fast_ones_must_share_the_time_base(tmp_path):
    t = np.arange(200) * 1e-5
    t_slow = np.linspace(0, t[-1], 5)
    path = _write_raw(tmp_path / "slow.mf4", [_fast(t), [Signal(np.linspace(20, 24, 5), t_slow, name="T",
                                                                unit="°C")]])
    got = read_measurement(path, "u_coil_V=U,i_coil_A=I,coil_temp_C=T")
    np.testing.assert_allclose(got.events[0].coil_temp_C, np.interp(t, t_slow, np.linspace(20, 24, 5)))
    path = _write_raw(tmp_path / "own.mf4", [_fast(t), [Signal(np.zeros(5), t_slow, name="X", unit="m")]])
    text = _error(path, "u_coil_V=U,i_coil_A=I,lift_m=X")
    assert "lift_m (channel X)" in text and "time base of i_coil_A (channel I)" in text


@pytest.mark.parametrize("channels,fragment", [
    ("u_coil_V=U,i_coil_A=Nope", "i_coil_A (channel Nope): no channel 'Nope' in the file (channels: CF, CY"),
    ("u_coil_V=U", "i_coil_A is required"),
    ("u_coil_V=U,i_coil_A=U", "i_coil_A (channel U): unit 'V' is not a current unit"),
    ("u_coil_V=U,i_coil_A=I,lift_m=Z", "lift_m (channel Z): unit '' is not a length unit"),
    ("u_coil_V=U,i_coil_A=I[mA]", "the map says unit 'mA', the file says 'A'"),
    ("u_coil_V=U,i_coil_A=I,drive=D", "drive (channel D): sample 3 (t = 3e-05 s): drive must be 0"),
    ("u_coil_V=U,i_coil_A=I,event=E", "event (channel E): sample 7 (t = 7e-05 s): event 0 already appeared "
                                      "from sample 0"),
    ("u_coil_V=U,i_coil_A=I,time_s=TB", "time_s (channel TB): sample 5 (t = 5e-05 s): time must increase"),
    ("u_coil_V=U,i_coil_A=I,p_gas_bar=P", "p_gas_bar (channel P): sample 2 (t = 2e-05 s): inf is not a value"),
    ("u_coil_V=UN,i_coil_A=I", "u_coil_V (channel UN): sample 4 (t = 4e-05 s): no value"),
    ("u_coil_V=U,i_coil_A=I,cylinder=CF", "cylinder (channel CF): sample 1 (t = 1e-05 s): 1.5 is not an integer"),
    ("u_coil_V=U,i_coil_A=I,event=E,cylinder=CY", "cylinder changes within event 1"),
    ("u_coil_V=U,i_coil_A=I,coil_temp_C=TT", "coil_temp_C (channel TT): unit 'furlong' is not a temperature"),
])
def test_one_clear_error_naming_the_channel(tmp_path, channels, fragment):
    t = np.arange(10) * 1e-5
    drive = np.array([1, 1, 1, 3, 1, 1, 1, 1, 1, 1])
    event = np.array([0, 0, 0, 1, 1, 1, 1, 0, 0, 0])
    back = t.copy()
    back[5] = back[4]
    p = np.full(10, 8.0)
    p[2] = np.inf
    un = np.full(10, 12.0)
    un[4] = np.nan
    cf = np.ones(10)
    cf[1] = 1.5
    cy = np.array([1, 1, 1, 2, 2, 3, 2, 2, 2, 2])
    path = _write_raw(tmp_path / "bad.mf4", [_fast(
        t, Z=(np.zeros(10), ""), D=(drive, ""), E=(event, ""), TB=(back, "s"), P=(p, "bar"), UN=(un, "V"),
        CF=(cf, ""), CY=(cy, ""), TT=(np.full(10, 20.0), "furlong"))])
    assert fragment in _error(path, channels)


def test_declared_unit_for_a_channel_without_one(tmp_path):
    t = np.arange(10) * 1e-5
    path = _write_raw(tmp_path / "nounit.mf4", [_fast(t, Z=(np.full(10, 120.0), ""))])
    got = read_measurement(path, "u_coil_V=U,i_coil_A=I,lift_m=Z[µm]")
    np.testing.assert_allclose(got.events[0].lift_m, 120e-6)


def test_nan_in_an_optional_channel_is_an_empty_cell(tmp_path, measurement):
    ev = measurement.events[0]
    lift = ev.lift_m.copy()
    lift[10:20] = np.nan
    m = Measurement(events=(MeasuredEvent(0, ev.time_s, ev.u_coil_V, ev.i_coil_A, lift_m=lift),))
    csv = write_measurement(tmp_path / "gap.csv", m)
    mf4 = write_mdf(tmp_path / "gap.mf4", m)
    assert list(read_measurement(mf4).events) == list(read_measurement(csv).events)


def test_a_channel_in_two_groups_needs_its_group(tmp_path):
    t = np.arange(10) * 1e-5
    path = _write_raw(tmp_path / "dup.mf4", [_fast(t), _fast(t, i=np.full(10, 7.0))])
    assert "write i_coil_A=I@GROUP" in _error(path, "u_coil_V=U@0,i_coil_A=I")
    got = read_measurement(path, "u_coil_V=U@0,i_coil_A=I@1")
    assert np.all(got.events[0].i_coil_A == 7.0)
    assert "not in data group 5" in _error(path, "u_coil_V=U@5,i_coil_A=I@1")


def test_broken_and_truncated_files(tmp_path, measurement):
    garbage = tmp_path / "garbage.mf4"
    garbage.write_bytes(b"MDF     " + bytes(range(256)) * 4)
    assert "not a readable MDF file" in _error(garbage)
    good = write_mdf(tmp_path / "good.mf4", measurement).read_bytes()
    cut = tmp_path / "cut.mf4"
    cut.write_bytes(good[: len(good) // 3])
    text = _error(cut)
    assert "MDF" in text


def test_dispatch_by_content_not_by_name(tmp_path, measurement):
    csv_named_mf4 = write_measurement(tmp_path / "really_csv.mf4", measurement)
    assert list(read_measurement(csv_named_mf4).events) == list(measurement.events)
    mdf_named_csv = write_mdf(tmp_path / "really_mdf.csv", measurement)
    assert read_measurement(mdf_named_csv).metadata["format"].startswith("ASAM MDF")
    # A CSV names its columns itself: a channel map does not change it.
    assert list(read_measurement(csv_named_mf4, FULL_MAP).events) == list(measurement.events)


def test_without_asammdf_one_message(tmp_path, measurement, monkeypatch):
    mf4 = write_mdf(tmp_path / "m.mf4", measurement)
    monkeypatch.setitem(sys.modules, "asammdf", None)  # import fails as if not installed
    assert "needs asammdf" in _error(mf4)


@pytest.mark.parametrize("text,fragment", [
    ("u_coil_V", "write COLUMN=CHANNEL"), ("=CH1", "write COLUMN=CHANNEL"), ("u_coil_V=CH1,u_coil_V=CH2", "twice"),
    ("", "empty"), ("1x=CH1", "not a column name"), ("u_coil_V=CH1[mA", "CHANNEL[UNIT]"),
])
def test_bad_channel_maps(text, fragment):
    with pytest.raises(ValueError, match=fragment.replace("[", r"\[")):
        parse_channel_map(text)


def test_channel_map_syntax():
    got = parse_channel_map(" u_coil_V = CH 1 , i_coil_A=CH2@3[mA],force_N=F ")
    assert got == {"u_coil_V": ChannelRef("CH 1"), "i_coil_A": ChannelRef("CH2", 3, "mA"),
                   "force_N": ChannelRef("F")}


# --------------------------------------------------------------------------- end to end


FAST = ["--free", "coil.r20_ohm,mechanics.mass_kg,mechanics.f_preload_N", "--candidates", "eddy_current",
        "--max-effects", "1", "--max-iter", "8", "--no-progress", "--json"]


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    from bench_tool.identify.synth import SynthConfig, simulate_measurement

    d = tmp_path_factory.mktemp("mdf_cli")
    cfg = SynthConfig(effect="none", events=3, seed=2, spread=0.0, t_inj_range_s=(3.0e-3, 3.5e-3),
                      t_record_after_off_s=2.5e-3)
    path, _ = simulate_measurement(cfg, d / "rec.csv")
    return path


def test_bench_tool_identify_mdf_end_to_end(recording, tmp_path, capsys):
    from bench_tool.cli import main

    mf4 = write_mdf(tmp_path / "rec.mf4", read_measurement(recording), names=RENAME, units=UNITS)
    assert main(["identify", str(recording), *FAST]) == 0
    from_csv = json.loads(capsys.readouterr().out)
    assert main(["identify", str(mf4), "--channels", FULL_MAP, *FAST]) == 0
    from_mdf = json.loads(capsys.readouterr().out)
    for key in ("current_nrmse", "lift_rms_m"):
        assert from_mdf["before"][key] == pytest.approx(from_csv["before"][key], rel=1e-6)
    assert from_mdf["added_effects"] == from_csv["added_effects"]


@pytest.mark.parametrize("channels,fragment", [
    ("u_coil_V=CH1,i_coil_A=Nope", "no channel 'Nope'"), ("u_coil_V", "write COLUMN=CHANNEL"),
])
def test_bench_tool_identify_mdf_bad_map_exit_2(recording, tmp_path, capsys, channels, fragment):
    from bench_tool.cli import main

    mf4 = write_mdf(tmp_path / "rec.mf4", read_measurement(recording), names=RENAME, units=UNITS)
    assert main(["identify", str(mf4), "--channels", channels, "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and fragment in err and len(err.splitlines()) == 1
