"""Measurement CSV v1 (shared/formats/measurement-csv.md): reader, writer, summary.

Every rule of the format has a parametrised case below that checks the
exception *and* where it points (line, column), because "bad file" without a
location is of no use to the engineer holding a 100k-line recording.
"""

from __future__ import annotations

import gzip
import pickle
import re
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bench_tool.identify.measurement import (
    DRIVE_UNKNOWN,
    FORMAT_LINE,
    MeasuredEvent,
    Measurement,
    MeasurementFormatError,
    describe,
    read_measurement,
    write_measurement,
)

# --------------------------------------------------------------------------- a valid file to break

HEADER = "event,time_s,u_coil_V,i_coil_A,lift_m,u_supply_V,coil_temp_C,p_gas_bar,drive,cylinder,force_N"
BASE_LINES = [
    FORMAT_LINE,  # 1
    "# sample_rate_hz: 100000",  # 2
    "# source: unit test bench",  # 3
    HEADER,  # 4
    "0,0.00000,12.01,0.000,0.0,12.05,24.8,8.02,1,1,0.5",  # 5
    "0,0.00001,12.01,0.021,0.0,12.05,24.8,8.02,1,1,0.4",  # 6
    "0,0.00002,12.00,0.043,1e-6,12.04,24.8,8.02,1,1,0.3",  # 7
    "7,-0.00001,0.0,0.000,0.0,12.05,25.0,8.01,0,2,0.0",  # 8
    "7,0.00000,12.01,0.000,0.0,12.05,25.0,8.01,1,2,0.1",  # 9
    "7,0.00001,12.01,0.022,0.0,12.04,25.0,8.01,2,2,0.2",  # 10
]
COLUMNS = HEADER.split(",")


def base() -> list[str]:
    return list(BASE_LINES)


def with_cell(lines: list[str], line: int, column: str, value: str) -> list[str]:
    """Copy of ``lines`` with one cell (1-based line, column name) replaced."""
    out = list(lines)
    cells = out[line - 1].split(",")
    cells[COLUMNS.index(column)] = value
    out[line - 1] = ",".join(cells)
    return out


def without_column(lines: list[str], column: str) -> list[str]:
    j = COLUMNS.index(column)
    return lines[:3] + [",".join(c for k, c in enumerate(ln.split(",")) if k != j) for ln in lines[3:]]


def text(lines: list[str]) -> str:
    return "\n".join(lines) + "\n"


def write_text(tmp_path: Path, content: str | bytes, name: str = "m.csv") -> Path:
    path = tmp_path / name
    path.write_bytes(content.encode("utf-8") if isinstance(content, str) else content)
    return path


# --------------------------------------------------------------------------- the external reference file


def test_external_msl_pullin_file_reads_completely(shared_dir):
    m = read_measurement(shared_dir / "data" / "external" / "msl_fea_pullin_12V.csv")
    assert len(m.events) == 1
    ev = m.events[0]
    assert ev.event == 0 and ev.n_samples == 515
    assert ev.has_lift and ev.lift_m.shape == (515,)
    assert set(ev.extra) == {"force_N"} and ev.extra["force_N"].dtype == np.float64
    assert ev.extra["force_N"][-1] == pytest.approx(-88.9335)
    assert ev.time_s[0] == 0.0 and ev.time_s[-1] == pytest.approx(0.05)
    assert np.all(ev.u_coil_V == 12.0) and np.all(ev.drive == 1)
    assert ev.u_supply_median_V == 12.0 and ev.coil_temp_C is None and ev.p_gas_median_bar is None
    assert ev.cylinder is None
    assert 0.9 < float(np.max(ev.i_coil_A[ev.time_s < 0.012])) < 1.0  # rise to ~0.94 A before impact
    assert m.metadata["source"].startswith("Modelica Standard Library")
    assert {"origin", "actuator", "stroke", "drive", "sampling"} <= set(m.metadata)
    assert m.columns == ("event", "time_s", "u_coil_V", "i_coil_A", "lift_m", "u_supply_V", "drive", "force_N")
    summary = describe(m)
    assert "1 event" in summary and "515 samples" in summary and "force_N" in summary
    assert "non-uniform" in summary and "kHz" in summary


# --------------------------------------------------------------------------- files that follow the format


def test_base_file_reads(tmp_path):
    m = read_measurement(write_text(tmp_path, text(base())))
    assert m.event_numbers == (0, 7)
    assert m.metadata == {"sample_rate_hz": "100000", "source": "unit test bench"}
    assert m.sample_rate_hz == 100000.0
    e0, e7 = m.events
    assert e0.cylinder == 1 and e7.cylinder == 2
    np.testing.assert_array_equal(e7.time_s, [-1e-5, 0.0, 1e-5])  # pre-trigger samples are allowed
    np.testing.assert_array_equal(e7.drive, [0, 1, 2])
    assert e0.extra["force_N"].tolist() == [0.5, 0.4, 0.3]
    assert e0.p_gas_median_bar == 8.02 and e7.coil_temp_median_C == 25.0
    assert e0.duration_s == pytest.approx(2e-5) and e0.sample_rate_hz == pytest.approx(1e5)
    assert m.event(7) is e7
    assert not e0.time_s.flags.writeable  # frozen means frozen


def test_columns_in_any_order(tmp_path):
    reference = read_measurement(write_text(tmp_path, text(base()), "a.csv"))
    order = [10, 3, 0, 8, 1, 9, 5, 2, 7, 4, 6]
    shuffled = base()[:3] + [",".join(ln.split(",")[k] for k in order) for ln in base()[3:]]
    m = read_measurement(write_text(tmp_path, text(shuffled), "b.csv"))
    assert m.events == reference.events


def test_empty_optional_cells_become_nan_and_absent_columns_none(tmp_path):
    lines = with_cell(base(), 6, "lift_m", "")
    lines = with_cell(lines, 6, "p_gas_bar", "  ")
    lines = with_cell(lines, 7, "drive", "")
    lines = with_cell(lines, 8, "cylinder", "")  # the other rows of event 7 still say 2
    lines = with_cell(lines, 9, "force_N", "")
    m = read_measurement(write_text(tmp_path, text(lines)))
    e0, e7 = m.events
    assert np.isnan(e0.lift_m[1]) and not np.isnan(e0.lift_m[[0, 2]]).any()
    assert np.isnan(e0.p_gas_bar[1]) and e0.p_gas_median_bar == 8.02
    assert e0.drive.tolist() == [1, 1, DRIVE_UNKNOWN]
    assert e7.cylinder == 2
    assert np.isnan(e7.extra["force_N"][1])

    minimal = [FORMAT_LINE, "event,time_s,u_coil_V,i_coil_A", "3,0,12,0", "3,1e-5,12,0.01"]
    ev = read_measurement(write_text(tmp_path, text(minimal), "min.csv")).events[0]
    assert ev.lift_m is None and ev.u_supply_V is None and ev.coil_temp_C is None
    assert ev.p_gas_bar is None and ev.drive is None and ev.cylinder is None and ev.extra == {}
    assert not ev.has_lift and ev.u_supply_median_V is None and ev.coil_temp_median_C is None


def test_column_of_only_empty_cells_is_all_nan(tmp_path):
    lines = base()
    for line in range(5, 11):
        lines = with_cell(lines, line, "lift_m", "")
    m = read_measurement(write_text(tmp_path, text(lines)))
    assert all(np.isnan(e.lift_m).all() and not e.has_lift for e in m.events)


def test_tolerated_spellings(tmp_path):
    """CRLF, BOM, blanks around cells, quotes, trailing blank lines: still the same file."""
    reference = read_measurement(write_text(tmp_path, text(base()), "ref.csv"))
    spaced = base()[:3] + [", ".join(ln.split(",")) for ln in base()[3:]]
    quoted = base()[:4] + [",".join(f'"{c}"' for c in ln.split(",")) for ln in base()[4:]]
    variants = {
        "crlf": ("\r\n".join(base()) + "\r\n").encode(),
        "bom": b"\xef\xbb\xbf" + text(base()).encode(),
        "no_final_newline": "\n".join(base()).encode(),
        "trailing_blank_lines": (text(base()) + "\n  \n\n").encode(),
        "spaced": text(spaced).encode(),
        "quoted": text(quoted).encode(),
    }
    for name, content in variants.items():
        m = read_measurement(write_text(tmp_path, content, f"{name}.csv"))
        assert m.events == reference.events, name
        assert m.metadata == reference.metadata, name


def test_gzip_is_detected_by_magic_bytes_not_name(tmp_path):
    reference = read_measurement(write_text(tmp_path, text(base()), "ref.csv"))
    gz = gzip.compress(text(base()).encode())
    assert read_measurement(write_text(tmp_path, gz, "packed.csv")).events == reference.events
    assert read_measurement(write_text(tmp_path, gz, "packed.csv.gz")).events == reference.events
    assert read_measurement(write_text(tmp_path, text(base()), "plain.csv.gz")).events == reference.events


def test_comments_and_metadata(tmp_path):
    lines = [
        FORMAT_LINE,
        "# sample_rate_hz: 100000",
        "# see https://example.org/bench",  # a colon but not "key: value"
        "#   indented note",
        "# empty:",
        "# source: first",
        "# source: second, wins",
        "#",
    ] + base()[3:]
    m = read_measurement(write_text(tmp_path, text(lines)))
    assert m.metadata == {"sample_rate_hz": "100000", "empty": "", "source": "second, wins"}
    assert m.comments == ("see https://example.org/bench", "  indented note", "")


def test_text_extra_column_is_kept_as_text(tmp_path):
    lines = [FORMAT_LINE, "event,time_s,u_coil_V,i_coil_A,note", "0,0,12,0,start", '0,1e-5,12,0.01,"a, b"']
    ev = read_measurement(write_text(tmp_path, text(lines))).events[0]
    assert ev.extra["note"].tolist() == ["start", "a, b"]


def test_events_keep_file_order(tmp_path):
    lines = [FORMAT_LINE, "event,time_s,u_coil_V,i_coil_A", "5,0,1,0", "2,0,1,0", "9,0,1,0", "-1,0,1,0"]
    assert read_measurement(write_text(tmp_path, text(lines))).event_numbers == (5, 2, 9, -1)


# --------------------------------------------------------------------------- files that break the format

# (id, content built from BASE_LINES, line, column, fragment of the reason)
BAD_FILES = [
    ("empty_file", "", 1, None, "empty file"),
    ("only_blank_lines", "\n\n  \n", 1, None, "empty file"),
    ("no_format_line", text(base()[1:]), 1, None, "first line must be"),
    ("no_comments_at_all", text(base()[3:]), 1, None, "first line must be"),
    ("wrong_format_line", text(["# cng injector data"] + base()[1:]), 1, None, "first line must be"),
    ("format_line_not_first", text(base()[1:2] + base()[:1] + base()[2:]), 1, None, "first line must be"),
    ("wrong_version", text(["# cng-injector measurement v2"] + base()[1:]), 1, None, "unsupported format version"),
    ("header_missing_eof", text(base()[:3]), 4, None, "missing header"),
    ("header_missing_data_first", text(base()[:3] + base()[4:]), 4, None, "missing header"),
    ("header_missing_blank_line", text(base()[:3] + [""] + base()[3:]), 4, None, "missing header"),
    *[
        (f"missing_required_{c}", text(without_column(base(), c)), 4, c, "missing required column")
        for c in ("event", "time_s", "u_coil_V", "i_coil_A")
    ],
    ("duplicate_column", text(base()[:3] + [HEADER.replace("force_N", "lift_m")] + base()[4:]), 4, "lift_m", "duplicate column"),
    ("duplicate_after_trim", text(base()[:3] + [HEADER.replace("force_N", " drive ")] + base()[4:]), 4, "drive", "duplicate column"),
    ("empty_column_name", text(base()[:3] + [HEADER.replace("force_N", "")] + base()[4:]), 4, None, "header cell 11 is empty"),
    *[
        (f"empty_required_{c}", text(with_cell(base(), 6, c, "")), 6, c, "empty value in a required column")
        for c in ("event", "time_s", "u_coil_V", "i_coil_A")
    ],
    ("blank_required", text(with_cell(base(), 9, "i_coil_A", "   ")), 9, "i_coil_A", "empty value"),
    ("non_numeric_required", text(with_cell(base(), 6, "u_coil_V", "12.o1")), 6, "u_coil_V", "not a number"),
    ("decimal_comma_quoted", text(with_cell(base(), 7, "i_coil_A", '"0,043"')), 7, "i_coil_A", "not a number"),
    ("non_numeric_optional", text(with_cell(base(), 7, "lift_m", "n/a")), 7, "lift_m", "not a number"),
    ("non_numeric_optional_hex", text(with_cell(base(), 8, "p_gas_bar", "0x10")), 8, "p_gas_bar", "not a number"),
    ("digit_group_underscore", text(with_cell(base(), 5, "u_coil_V", "1_2")), 5, "u_coil_V", "not a number"),
    ("non_ascii_digit", text(with_cell(base(), 9, "time_s", "\u0661")), 9, "time_s", "not a number"),
    ("nan_required", text(with_cell(base(), 6, "i_coil_A", "nan")), 6, "i_coil_A", "nan/inf"),
    ("nan_optional", text(with_cell(base(), 7, "p_gas_bar", "NaN")), 7, "p_gas_bar", "nan/inf"),
    ("inf_optional", text(with_cell(base(), 8, "coil_temp_C", "inf")), 8, "coil_temp_C", "nan/inf"),
    ("minus_infinity", text(with_cell(base(), 10, "u_supply_V", "-Infinity")), 10, "u_supply_V", "nan/inf"),
    ("nan_extra_column", text(with_cell(base(), 9, "force_N", "nan")), 9, "force_N", "nan/inf"),
    ("nan_event", text(with_cell(base(), 5, "event", "nan")), 5, "event", "nan/inf"),
    ("nan_drive", text(with_cell(base(), 5, "drive", "nan")), 5, "drive", "nan/inf"),
    ("overflow_to_inf", text(with_cell(base(), 7, "u_coil_V", "1e999")), 7, "u_coil_V", "overflows"),
    ("time_equal", text(with_cell(base(), 7, "time_s", "0.00001")), 7, "time_s", "increase strictly"),
    ("time_decreasing", text(with_cell(base(), 6, "time_s", "-0.1")), 6, "time_s", "increase strictly"),
    ("time_decreasing_second_event", text(with_cell(base(), 10, "time_s", "-0.00002")), 10, "time_s", "increase strictly"),
    ("event_split_in_two_runs", text(with_cell(base(), 10, "event", "0")), 10, "event", "already appeared from line 5"),
    ("event_split_middle", text(with_cell(base(), 6, "event", "7")), 7, "event", "already appeared from line 5"),
    ("too_few_cells", text(base()[:7] + [base()[7].rsplit(",", 1)[0]] + base()[8:]), 8, None, "expected 11 cells"),
    ("too_many_cells", text(base()[:8] + [base()[8] + ",1"] + base()[9:]), 9, None, "found 12"),
    ("blank_line_inside_data", text(base()[:6] + [""] + base()[6:]), 7, None, "empty line inside the data"),
    ("comment_inside_data", text(base()[:6] + ["# pause"] + base()[6:]), 7, None, "expected 11 cells"),
    ("trailing_comma_in_header", text(base()[:3] + [HEADER + ","] + base()[4:]), 4, None, "header cell 12 is empty"),
    ("non_integer_event", text(with_cell(base(), 6, "event", "0.5")), 6, "event", "not an integer"),
    ("event_written_as_float", text(with_cell(base(), 5, "event", "0.0")), 5, "event", "not an integer"),
    ("event_out_of_range", text(with_cell(base(), 5, "event", "99999999999999999999")), 5, "event", "out of range"),
    ("non_integer_drive", text(with_cell(base(), 7, "drive", "1.5")), 7, "drive", "not an integer"),
    ("text_drive", text(with_cell(base(), 7, "drive", "on")), 7, "drive", "not an integer"),
    ("drive_3", text(with_cell(base(), 9, "drive", "3")), 9, "drive", "drive must be 0"),
    ("drive_negative", text(with_cell(base(), 6, "drive", "-1")), 6, "drive", "drive must be 0"),
    ("non_integer_cylinder", text(with_cell(base(), 8, "cylinder", "2.5")), 8, "cylinder", "not an integer"),
    ("cylinder_zero", text(with_cell(base(), 5, "cylinder", "0")), 5, "cylinder", "1-based"),
    ("cylinder_changes_within_event", text(with_cell(base(), 7, "cylinder", "3")), 7, "cylinder", "cylinder changes"),
    ("invalid_utf8", text(base()[:6]).encode() + b"0,0.00002,12.00,\xff\xfe,1e-6\n", 7, None, "invalid UTF-8"),
    ("invalid_utf8_in_comment", text(base()[:2]).encode() + b"# caf\xe9\n" + text(base()[3:]).encode(), 3, None, "invalid UTF-8"),
    ("broken_gzip_truncated", gzip.compress(text(base()).encode())[:-12], None, None, "broken gzip"),
    ("broken_gzip_garbage", b"\x1f\x8b" + b"this is not deflate data" * 3, None, None, "broken gzip"),
    ("unterminated_quote", text(with_cell(base(), 9, "force_N", '"0.1')), 9, None, "malformed CSV quoting"),
    ("text_after_closing_quote", text(with_cell(base(), 6, "lift_m", '"0"0')), 6, None, "malformed CSV quoting"),
    ("quote_error_in_header", text(base()[:3] + [HEADER.replace("force_N", '"force"_N')] + base()[4:]), 4, None, "malformed CSV quoting"),
    ("stray_carriage_return", text(with_cell(base(), 8, "force_N", "0.0\r1")), 8, None, "carriage return"),
    ("old_mac_line_ends", "\r".join(base()) + "\r", 1, None, "carriage return"),
    ("empty_data", text(base()[:4]), 5, None, "no data rows"),
    ("empty_data_trailing_blanks", text(base()[:4]) + "\n\n", 5, None, "no data rows"),
    # Several problems: the earliest in the file is the one reported.
    ("earliest_wins_value_before_value", text(with_cell(with_cell(base(), 9, "u_coil_V", "x"), 7, "lift_m", "y")), 7, "lift_m", "not a number"),
    ("earliest_wins_value_before_row", text(with_cell(base()[:7] + ["1,2"] + base()[8:], 6, "i_coil_A", "z")), 6, "i_coil_A", "not a number"),
    ("earliest_wins_row_before_time", text(base()[:5] + ["0,1"] + with_cell(base(), 9, "time_s", "9")[6:]), 6, None, "expected 11 cells"),
    ("earliest_wins_value_before_quoting", text(with_cell(with_cell(base(), 9, "force_N", '"0.1'), 7, "lift_m", "y")), 7, "lift_m", "not a number"),
    ("earliest_wins_leftmost_in_row", text(with_cell(with_cell(base(), 6, "force_N", "q"), 6, "u_coil_V", "q")), 6, "u_coil_V", "not a number"),
]


@pytest.mark.parametrize(("content", "line", "column", "reason"), [c[1:] for c in BAD_FILES], ids=[c[0] for c in BAD_FILES])
def test_bad_file_is_rejected_with_line_and_column(tmp_path, content, line, column, reason):
    path = write_text(tmp_path, content, "bad.csv")
    with pytest.raises(MeasurementFormatError) as info:
        read_measurement(path)
    err = info.value
    assert (err.line, err.column) == (line, column), str(err)
    assert reason in err.reason
    assert err.path == path
    where = f"{path}" if line is None else f"{path}:{line}"
    assert str(err) == (f"{where}: {err.reason}" if column is None else f"{where}: column {column}: {err.reason}")


def test_bad_file_inside_gzip_keeps_its_line_number(tmp_path):
    content = gzip.compress(text(with_cell(base(), 9, "time_s", "abc")).encode())
    with pytest.raises(MeasurementFormatError) as info:
        read_measurement(write_text(tmp_path, content, "bad.csv.gz"))
    assert (info.value.line, info.value.column) == (9, "time_s")


def test_quoted_line_break_keeps_physical_line_numbers(tmp_path):
    lines = [FORMAT_LINE, "event,time_s,u_coil_V,i_coil_A,note", '0,0,12,0,"two', 'lines"', "0,x,12,0,ok"]
    with pytest.raises(MeasurementFormatError) as info:
        read_measurement(write_text(tmp_path, text(lines)))
    assert (info.value.line, info.value.column) == (5, "time_s")


def test_error_is_a_value_error_and_pickles():
    err = MeasurementFormatError("f.csv", 12, "time_s", "time must increase")
    assert isinstance(err, ValueError)
    assert str(err) == "f.csv:12: column time_s: time must increase"
    assert str(MeasurementFormatError("f.csv", None, None, "broken gzip data")) == "f.csv: broken gzip data"
    assert str(MeasurementFormatError("f.csv", 3, None, "x")) == "f.csv:3: x"
    clone = pickle.loads(pickle.dumps(err))
    assert (clone.path, clone.line, clone.column, clone.reason, str(clone)) == (
        err.path, err.line, err.column, err.reason, str(err))


def test_missing_file_is_an_os_error(tmp_path):
    with pytest.raises(OSError):
        read_measurement(tmp_path / "nope.csv")


# --------------------------------------------------------------------------- writing and round trips

_META_LIKE = re.compile(r"#[ \t]*[A-Za-z0-9_.\-]+:(?:[ \t].*)?")
_line_text = st.text(st.characters(blacklist_categories=("Cs",), blacklist_characters="\r\n"), max_size=20)
_finite = st.floats(allow_nan=False, allow_infinity=False)
_finite_or_nan = st.one_of(_finite, st.just(float("nan")))


@st.composite
def measurements(draw):
    """Random but valid measurements; optional columns present for all events or none."""
    present = {name: draw(st.booleans()) for name in ("lift_m", "u_supply_V", "coil_temp_C", "p_gas_bar", "drive", "force_N")}
    with_cylinder = draw(st.booleans())
    numbers = draw(st.lists(st.integers(-(2**63), 2**63 - 1), min_size=1, max_size=4, unique=True))
    events = []
    for number in numbers:
        n = draw(st.integers(1, 25))
        time_s = np.array(sorted(draw(st.sets(_finite, min_size=n, max_size=n))))
        if np.any(time_s[1:] <= time_s[:-1]):  # -0.0 and 0.0 are one set element but equal times
            time_s = np.arange(n) * 1e-5
        col = lambda elems, n=n: np.array(draw(st.lists(elems, min_size=n, max_size=n)), dtype=float)
        events.append(MeasuredEvent(
            event=number,
            time_s=time_s,
            u_coil_V=col(_finite),
            i_coil_A=col(_finite),
            lift_m=col(_finite_or_nan) if present["lift_m"] else None,
            u_supply_V=col(_finite_or_nan) if present["u_supply_V"] else None,
            coil_temp_C=col(_finite_or_nan) if present["coil_temp_C"] else None,
            p_gas_bar=col(_finite_or_nan) if present["p_gas_bar"] else None,
            drive=np.array(draw(st.lists(st.sampled_from([DRIVE_UNKNOWN, 0, 1, 2]), min_size=n, max_size=n)))
            if present["drive"] else None,
            cylinder=draw(st.integers(1, 8)) if with_cylinder else None,
            extra={"force_N": col(_finite_or_nan)} if present["force_N"] else {},
        ))
    keys = st.from_regex(r"[A-Za-z0-9_.\-]{1,12}", fullmatch=True)
    values = _line_text.filter(lambda v: v == v.strip())
    metadata = draw(st.dictionaries(keys, values, max_size=4))
    comments = draw(st.lists(
        _line_text.filter(lambda c: c == c.rstrip() and not _META_LIKE.fullmatch("# " + c)), max_size=3))
    return Measurement(metadata=metadata, events=tuple(events), comments=tuple(comments))


def assert_bit_identical(a: Measurement, b: Measurement) -> None:
    assert a.metadata == b.metadata and a.comments == b.comments
    assert a.events == b.events
    for ea, eb in zip(a.events, b.events):
        for name in ("time_s", "u_coil_V", "i_coil_A", "lift_m", "u_supply_V", "coil_temp_C", "p_gas_bar"):
            x, y = getattr(ea, name), getattr(eb, name)
            if x is not None:
                assert np.array_equal(np.signbit(x), np.signbit(y)), name  # -0.0 stays -0.0


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(m=measurements(), suffix=st.sampled_from([".csv", ".csv.gz"]))
def test_round_trip_property(m, suffix):
    with tempfile.TemporaryDirectory() as tmp:
        path = write_measurement(Path(tmp) / f"m{suffix}", m)
        assert (path.read_bytes()[:2] == b"\x1f\x8b") == suffix.endswith(".gz")
        back = read_measurement(path)
    assert back.path == path
    assert_bit_identical(back, m)


_TOKENS = ["", " ", "nan", "1e999", "-0", "+.5", "5.", ".", "e5", '"1"', "#", "x", "\t3\t", "2", "-1", "0", "1.5"]


@settings(max_examples=100, deadline=None)
@given(edits=st.lists(st.tuples(st.integers(4, 10), st.sampled_from(COLUMNS), st.sampled_from(_TOKENS)), min_size=1, max_size=3))
def test_any_cell_edit_is_read_completely_or_rejected_cleanly(edits):
    """Accept or reject, never crash; whatever is accepted writes back identically."""
    lines = base()
    for line, column, token in edits:
        lines = with_cell(lines, line, column, token)
    with tempfile.TemporaryDirectory() as tmp:
        try:
            m = read_measurement(write_text(Path(tmp), text(lines)))
        except MeasurementFormatError as err:
            assert err.line is not None and 4 <= err.line <= 10
            return
        assert_bit_identical(read_measurement(write_measurement(Path(tmp) / "again.csv", m)), m)


def test_round_trip_of_external_file_and_events_list(tmp_path, shared_dir):
    m = read_measurement(shared_dir / "data" / "external" / "msl_fea_pullin_12V.csv")
    for name in ("copy.csv", "copy.csv.gz"):
        assert_bit_identical(read_measurement(write_measurement(tmp_path / name, m)), m)
    back = read_measurement(write_measurement(tmp_path / "ev.csv", list(m.events), {"source": "test"}))
    assert back.events == m.events and back.metadata == {"source": "test"}


def test_round_trip_of_text_extra_column(tmp_path):
    ev = MeasuredEvent(1, [0.0, 1e-5], [12.0, 12.0], [0.0, 0.1], extra={"note": np.array(["a, \"b\"", "two\nlines"])})
    back = read_measurement(write_measurement(tmp_path / "t.csv", [ev])).events[0]
    assert back == ev


def test_write_is_deterministic_for_gzip(tmp_path):
    m = read_measurement(write_text(tmp_path, text(base())))
    a = write_measurement(tmp_path / "a.csv.gz", m).read_bytes()
    b = write_measurement(tmp_path / "b.csv.gz", m).read_bytes()
    assert a == b


def _event(**changes):
    fields = dict(event=0, time_s=[0.0, 1e-5, 2e-5], u_coil_V=[12.0] * 3, i_coil_A=[0.0, 0.1, 0.2])
    fields.update(changes)
    return MeasuredEvent(**fields)


@pytest.mark.parametrize(
    ("events", "metadata", "message"),
    [
        ([], None, "at least one event"),
        ([_event(i_coil_A=[0.0, np.nan, 0.2])], None, "i_coil_A must be finite"),
        ([_event(time_s=[0.0, 0.0, 1e-5])], None, "increase strictly"),
        ([_event(lift_m=[0.0, np.inf, 0.0])], None, "inf"),
        ([_event(drive=[0, 1, 5])], None, "drive"),
        ([_event(cylinder=0)], None, "1-based"),
        ([_event(), _event()], None, "unique"),
        ([_event(extra={"note": np.array(["a", "nan", "b"])})], None, "nan/inf"),
        ([_event(extra={" padded": [1.0, 2.0, 3.0]})], None, "cannot be written"),
        ([_event(extra={"note": np.array(["a", "b\r", "c"])})], None, "carriage return"),
        ([_event()], {"bad key": "x"}, "metadata key"),
        ([_event()], {"k": "two\nlines"}, "one line"),
    ],
)
def test_writer_refuses_what_the_reader_would_reject(tmp_path, events, metadata, message):
    target = tmp_path / "out.csv"
    target.write_text("precious recording")
    with pytest.raises(ValueError, match=message):
        write_measurement(target, events, metadata)
    assert target.read_text() == "precious recording"  # nothing already recorded is lost
    assert [p.name for p in tmp_path.iterdir()] == ["out.csv"]  # no temp files left behind


def test_writer_refuses_comment_that_reads_back_as_metadata(tmp_path):
    m = Measurement(events=(_event(),), comments=("key: value",))
    with pytest.raises(ValueError, match="metadata"):
        write_measurement(tmp_path / "c.csv", m)


def test_writer_uses_format_line_and_shortest_repr(tmp_path):
    path = write_measurement(tmp_path / "w.csv", [_event(time_s=[0.1, 0.2, 0.30000000000000004])], {"source": "x"})
    lines = path.read_text().splitlines()
    assert lines[:3] == [FORMAT_LINE, "# source: x", "event,time_s,u_coil_V,i_coil_A"]
    assert lines[-1] == "0,0.30000000000000004,12.0,0.2"


# --------------------------------------------------------------------------- the data classes


def test_measured_event_validates_and_copies():
    source = np.array([0.0, 1.0])
    ev = MeasuredEvent(0, source, [1.0, 2.0], [0.0, 0.5])
    assert source.flags.writeable  # the caller's array is untouched
    with pytest.raises(ValueError):
        ev.time_s[0] = 5.0
    with pytest.raises(ValueError, match="samples"):
        MeasuredEvent(0, [0.0, 1.0], [1.0], [0.0, 0.5])
    with pytest.raises(ValueError, match="at least one sample"):
        MeasuredEvent(0, [], [], [])
    with pytest.raises(ValueError, match="standard column"):
        MeasuredEvent(0, [0.0], [1.0], [0.0], extra={"lift_m": [0.0]})
    with pytest.raises(TypeError):
        hash(ev)


def test_event_summaries():
    ev = MeasuredEvent(
        3, [0.0, 1e-5, 2e-5, 4e-5], [12.0] * 4, [0.0, 1.0, 2.0, 1.5],
        u_supply_V=[11.0, 12.0, 13.0, np.nan], coil_temp_C=[np.nan] * 4, lift_m=[0.0, np.nan, 1e-5, 2e-5],
    )
    assert ev.u_supply_median_V == 12.0
    assert ev.coil_temp_median_C is None  # recorded column, but never a value
    assert ev.has_lift and ev.i_peak_A == 2.0
    assert ev.duration_s == pytest.approx(4e-5) and ev.sample_period_s == pytest.approx(1e-5)
    assert ev.columns == ("event", "time_s", "u_coil_V", "i_coil_A", "lift_m", "u_supply_V", "coil_temp_C")
    assert ev.column("event").tolist() == [3] * 4
    with pytest.raises(KeyError):
        ev.column("p_gas_bar")
    assert MeasuredEvent(0, [0.0], [1.0], [0.0]).sample_rate_hz is None


def test_describe_multi_event(tmp_path):
    summary = describe(read_measurement(write_text(tmp_path, text(base()))))
    assert "m.csv: 2 events (0, 7), 6 samples (3 per event)" in summary
    assert "sampling uniform" in summary and "100 kHz" in summary
    assert "gas pressure 8.01–8.02 bar" in summary and "cylinders 1, 2" in summary
