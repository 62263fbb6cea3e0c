"""Measurement CSV, version 1: read, write and summarise bench recordings.

This module owns the exchange format described in
``shared/formats/measurement-csv.md``: one file holds one or more injector
events (switch-on to end of record), each a table of samples of coil voltage
and current plus optional lift, supply voltage, coil temperature, gas pressure,
power-stage state and cylinder number.

Units are those of the column names: seconds, volts, amperes, metres, °C, bar.

Reading is strict, because a model fitted to a silently mangled trace is worse
than no model: :func:`read_measurement` either returns the whole
:class:`Measurement` or raises one :class:`MeasurementFormatError` that names
the file, the 1-based line and the column of the *earliest* problem in the
file. What the reader accepts, precisely:

- UTF-8 text (a leading byte-order mark is tolerated), plain or gzip
  compressed; gzip is recognised by its magic bytes, not by the file name.
  Line ends may be ``\\n`` or ``\\r\\n``; any other carriage return is an error.
- Line 1 is ``# cng-injector measurement v1``. Further leading ``#`` lines are
  comments; ``# key: value`` (key of letters, digits, ``_ . -``; a blank after
  the colon) is metadata, a repeated key keeps its last value. Any other
  comment is kept verbatim in :attr:`Measurement.comments`.
- The next line is the header; names are trimmed of blanks, must be non-empty
  and unique, and must include ``event, time_s, u_coil_V, i_coil_A``.
- Every data row has as many cells as the header (CSV quoting is honoured).
  Blank lines are allowed only at the end of the file.
- Numbers are decimal (``[+-]digits[.digits][e[+-]digits]``, blanks around
  them allowed); ``nan``, ``inf``, hexadecimal, ``1_000`` or non-ASCII digits
  are not numbers here. ``event``, ``drive`` and ``cylinder`` are integers
  written without a decimal point.
- Cells may be empty only in optional columns: empty float cells become NaN,
  empty ``drive`` cells :data:`DRIVE_UNKNOWN`, empty ``cylinder`` cells are
  ignored. ``drive`` is 0, 1 or 2; ``cylinder`` is >= 1 and one value per event.
- Rows of an event are contiguous and ``time_s`` strictly increases within it.
- Other columns are kept in :attr:`MeasuredEvent.extra`: as float arrays when
  every non-empty cell is a number, otherwise as text arrays. ``nan``/``inf``
  are rejected there too.

:func:`read_measurement` also reads ASAM MDF4 files (recognised by their
first bytes) through a channel map; :mod:`.mdf` holds those rules, which are
this module's with channels and samples for columns and lines.

Writing (:func:`write_measurement`) uses Python's shortest round-trip ``repr``
for floats (at most 17 significant digits), so reading a written file gives
bit-identical arrays.
"""

from __future__ import annotations

import csv
import gzip
import io
import itertools
import math
import os
import re
import tempfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Mapping, Sequence

import numpy as np

__all__ = [
    "DRIVE_STATES",
    "DRIVE_UNKNOWN",
    "FORMAT_LINE",
    "KNOWN_COLUMNS",
    "OPTIONAL_COLUMNS",
    "REQUIRED_COLUMNS",
    "MeasuredEvent",
    "Measurement",
    "MeasurementFormatError",
    "describe",
    "read_measurement",
    "write_measurement",
]

FORMAT_LINE = "# cng-injector measurement v1"
REQUIRED_COLUMNS: tuple[str, ...] = ("event", "time_s", "u_coil_V", "i_coil_A")
_OPTIONAL_FLOAT_COLUMNS: tuple[str, ...] = ("lift_m", "u_supply_V", "coil_temp_C", "p_gas_bar")
OPTIONAL_COLUMNS: tuple[str, ...] = _OPTIONAL_FLOAT_COLUMNS + ("drive", "cylinder")
KNOWN_COLUMNS: tuple[str, ...] = REQUIRED_COLUMNS + OPTIONAL_COLUMNS
#: Power-stage states of the ``drive`` column: off, supply connected, low-current sense.
DRIVE_STATES: tuple[int, ...] = (0, 1, 2)
#: Value of :attr:`MeasuredEvent.drive` where the file's ``drive`` cell was empty
#: (an int array cannot hold NaN).
DRIVE_UNKNOWN = -1

_GZIP_MAGIC = b"\x1f\x8b"
_NUM = r"[ \t]*[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?[ \t]*"
_INT = r"[ \t]*[+-]?[0-9]+[ \t]*"
_NUM_RE = re.compile(_NUM)
_INT_RE = re.compile(_INT)
# What Python's float()/int() accept beyond the format's numbers within ASCII:
# "_" digit groups and whitespace other than blank and tab.
_ODD_CHARS_RE = re.compile(r"[_\r\x0b\x0c\x1c-\x1f]")
_VERSION_RE = re.compile(r"#[ \t]*cng-injector[ \t]+measurement[ \t]+(v\S*)[ \t]*")
_META_RE = re.compile(r"#[ \t]*([A-Za-z0-9_.\-]+):(?:[ \t]+(.*))?")
_INT64_MIN, _INT64_MAX = -(2**63), 2**63 - 1


# --------------------------------------------------------------------------- errors


class MeasurementFormatError(ValueError):
    """A measurement file that does not follow the format.

    Attributes:
        path: the file (``pathlib.Path``).
        line: 1-based line number of the problem, or None when it concerns the
            whole file (e.g. broken gzip data).
        column: header name of the offending column, or None.
        reason: what is wrong, in words.

    ``str()`` is ``"FILE:LINE: column COL: reason"``; the line or column part
    is left out when unknown.
    """

    def __init__(self, path: str | os.PathLike, line: int | None, column: str | None, reason: str):
        self.path = Path(path)
        self.line = line
        self.column = column
        self.reason = reason
        super().__init__(self._message())

    def _message(self) -> str:
        where = str(self.path) if self.line is None else f"{self.path}:{self.line}"
        col = "" if self.column is None else f" column {self.column}:"
        return f"{where}:{col} {self.reason}"

    def __str__(self) -> str:
        return self._message()

    def __reduce__(self):
        # The default reduce would call cls(message) and fail on unpickling
        # (multiprocessing, pytest-xdist, concurrent.futures).
        return (type(self), (self.path, self.line, self.column, self.reason))


# --------------------------------------------------------------------------- data


def _frozen_float(values, name: str) -> np.ndarray:
    """Return a read-only 1-D float64 copy (a copy, so the caller's array keeps its flags)."""
    arr = np.array(values, dtype=np.float64, copy=True)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be one-dimensional, got shape {arr.shape}")
    arr.flags.writeable = False
    return arr


def _arrays_equal(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    if a is None or b is None:
        return a is None and b is None
    if a.shape != b.shape or a.dtype.kind != b.dtype.kind:
        return False
    if a.dtype.kind == "f":
        return bool(np.array_equal(a, b, equal_nan=True))
    return bool(np.array_equal(a, b))


def _median_or_none(arr: np.ndarray | None) -> float | None:
    if arr is None:
        return None
    finite = arr[np.isfinite(arr)]
    return float(np.median(finite)) if finite.size else None


@dataclass(frozen=True, eq=False)
class MeasuredEvent:
    """One injection event: samples from switch-on to the end of the record.

    All arrays are 1-D, of equal length (>= 1), read-only copies of what was
    passed in. Optional channels are None when the column is absent and NaN
    where a cell was empty.

    Attributes:
        event: event number from the file.
        time_s: sample times [s], 0 at the switch-on edge of the main pulse.
        u_coil_V: voltage across the coil terminals [V].
        i_coil_A: coil current [A].
        lift_m: needle lift [m], 0 seated, positive toward open.
        u_supply_V: supply voltage at the power-stage input [V].
        coil_temp_C: coil reference temperature [°C].
        p_gas_bar: rail gas pressure [bar].
        drive: power-stage state per sample (int64: 0 off, 1 supply, 2
            low-current sense, :data:`DRIVE_UNKNOWN` where empty).
        cylinder: cylinder / injector number (1-based), or None.
        extra: other columns by name (float arrays with NaN for empty cells,
            or text arrays).
    """

    event: int
    time_s: np.ndarray
    u_coil_V: np.ndarray
    i_coil_A: np.ndarray
    lift_m: np.ndarray | None = None
    u_supply_V: np.ndarray | None = None
    coil_temp_C: np.ndarray | None = None
    p_gas_bar: np.ndarray | None = None
    drive: np.ndarray | None = None
    cylinder: int | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        put = object.__setattr__  # frozen: normalise once, here
        put(self, "event", int(self.event))
        time_s = _frozen_float(self.time_s, "time_s")
        n = time_s.size
        if n < 1:
            raise ValueError(f"event {self.event}: an event needs at least one sample")
        put(self, "time_s", time_s)
        for name in ("u_coil_V", "i_coil_A") + _OPTIONAL_FLOAT_COLUMNS:
            value = getattr(self, name)
            if value is None:
                if name in REQUIRED_COLUMNS:
                    raise ValueError(f"event {self.event}: {name} is required")
                continue
            arr = _frozen_float(value, name)
            if arr.size != n:
                raise ValueError(f"event {self.event}: {name} has {arr.size} samples, time_s has {n}")
            put(self, name, arr)
        if self.drive is not None:
            drive = np.array(self.drive, copy=True)
            if drive.ndim != 1 or drive.size != n:
                raise ValueError(f"event {self.event}: drive must be 1-D with {n} samples")
            if drive.dtype.kind not in "iu":
                if drive.dtype.kind != "f" or not np.all(np.isfinite(drive) & (drive == np.round(drive))):
                    raise ValueError(f"event {self.event}: drive must hold integers")
            drive = drive.astype(np.int64)
            drive.flags.writeable = False
            put(self, "drive", drive)
        if self.cylinder is not None:
            put(self, "cylinder", int(self.cylinder))
        extra: dict[str, np.ndarray] = {}
        for name, value in dict(self.extra).items():
            if name in KNOWN_COLUMNS:
                raise ValueError(f"event {self.event}: extra column {name!r} is a standard column")
            arr = np.array(value, copy=True)
            if arr.dtype.kind in "iub":
                arr = arr.astype(np.float64)
            elif arr.dtype.kind not in "fU":
                arr = arr.astype(str)
            if arr.ndim != 1 or arr.size != n:
                raise ValueError(f"event {self.event}: extra column {name!r} must be 1-D with {n} samples")
            arr.flags.writeable = False
            extra[name] = arr
        put(self, "extra", extra)

    def __eq__(self, other: object) -> bool:
        """Equal when every field is equal; NaN equals NaN (empty cells)."""
        if not isinstance(other, MeasuredEvent):
            return NotImplemented
        if (self.event, self.cylinder) != (other.event, other.cylinder):
            return False
        names = ("time_s", "u_coil_V", "i_coil_A", "drive") + _OPTIONAL_FLOAT_COLUMNS
        if not all(_arrays_equal(getattr(self, n), getattr(other, n)) for n in names):
            return False
        if self.extra.keys() != other.extra.keys():
            return False
        return all(_arrays_equal(self.extra[k], other.extra[k]) for k in self.extra)

    # Arrays inside: not hashable (eq=False above keeps dataclass from adding one).
    __hash__ = None  # type: ignore[assignment]

    @property
    def n_samples(self) -> int:
        """Number of samples in the event."""
        return int(self.time_s.size)

    def __len__(self) -> int:
        return self.n_samples

    @property
    def columns(self) -> tuple[str, ...]:
        """File columns this event carries: standard ones in format order, then extras."""
        present = [c for c in OPTIONAL_COLUMNS if (self.cylinder if c == "cylinder" else getattr(self, c)) is not None]
        return REQUIRED_COLUMNS + tuple(present) + tuple(self.extra)

    def column(self, name: str) -> np.ndarray:
        """The samples of column ``name`` as one array per sample.

        ``event`` and ``cylinder`` are broadcast to an int64 array (cylinder
        None gives a KeyError, as does any absent column).
        """
        if name == "event":
            return np.full(self.n_samples, self.event, dtype=np.int64)
        if name == "cylinder":
            if self.cylinder is None:
                raise KeyError(name)
            return np.full(self.n_samples, self.cylinder, dtype=np.int64)
        if name in KNOWN_COLUMNS:
            value = getattr(self, name)
        else:
            value = self.extra.get(name)
        if value is None:
            raise KeyError(name)
        return value

    @property
    def has_lift(self) -> bool:
        """True when the event has at least one measured (non-NaN) lift sample."""
        return self.lift_m is not None and bool(np.isfinite(self.lift_m).any())

    @property
    def duration_s(self) -> float:
        """Time from the first to the last sample [s]."""
        return float(self.time_s[-1] - self.time_s[0])

    @property
    def sample_period_s(self) -> float | None:
        """Median time step [s] (robust to a non-uniform grid), None for one sample."""
        if self.n_samples < 2:
            return None
        return float(np.median(np.diff(self.time_s)))

    @property
    def sample_rate_hz(self) -> float | None:
        """Estimated sample rate [Hz] = 1 / median time step, None for one sample."""
        period = self.sample_period_s
        return None if period is None else 1.0 / period

    @property
    def u_supply_median_V(self) -> float | None:
        """Median supply voltage over the event [V], None when not recorded."""
        return _median_or_none(self.u_supply_V)

    @property
    def coil_temp_median_C(self) -> float | None:
        """Median coil temperature over the event [°C], None when not recorded."""
        return _median_or_none(self.coil_temp_C)

    @property
    def p_gas_median_bar(self) -> float | None:
        """Median rail gas pressure over the event [bar], None when not recorded."""
        return _median_or_none(self.p_gas_bar)

    @property
    def i_peak_A(self) -> float:
        """Largest coil current in the event [A]."""
        return float(np.max(self.i_coil_A))


@dataclass(frozen=True)
class Measurement:
    """A measurement file: metadata, free comments and the events in file order.

    Attributes:
        path: the file it was read from (or None for one built in memory).
        metadata: ``# key: value`` comments, e.g. ``sample_rate_hz``, ``source``.
        events: the events, in file order; event numbers are unique.
        comments: the other leading comments, without ``#`` and one blank.
    """

    path: Path | None = None
    metadata: dict[str, str] = field(default_factory=dict)
    events: tuple[MeasuredEvent, ...] = ()
    comments: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        put = object.__setattr__
        put(self, "path", None if self.path is None else Path(self.path))
        put(self, "metadata", {str(k): str(v) for k, v in dict(self.metadata).items()})
        events = tuple(self.events)
        if not all(isinstance(e, MeasuredEvent) for e in events):
            raise TypeError("events must be MeasuredEvent instances")
        numbers = [e.event for e in events]
        if len(set(numbers)) != len(numbers):
            raise ValueError(f"event numbers must be unique, got {numbers}")
        put(self, "events", events)
        put(self, "comments", tuple(str(c) for c in self.comments))

    # Holds a dict and arrays: not hashable.
    __hash__ = None  # type: ignore[assignment]

    def __len__(self) -> int:
        return len(self.events)

    def __iter__(self):
        return iter(self.events)

    def event(self, number: int) -> MeasuredEvent:
        """The event with event number ``number`` (KeyError if absent)."""
        for ev in self.events:
            if ev.event == number:
                return ev
        raise KeyError(number)

    @property
    def event_numbers(self) -> tuple[int, ...]:
        """Event numbers in file order."""
        return tuple(e.event for e in self.events)

    @property
    def n_samples(self) -> int:
        """Total number of samples (data rows) over all events."""
        return sum(e.n_samples for e in self.events)

    @property
    def columns(self) -> tuple[str, ...]:
        """Columns present in any event: standard ones in format order, then extras."""
        seen: dict[str, None] = {}
        for ev in self.events:
            seen.update(dict.fromkeys(ev.columns))
        standard = tuple(c for c in KNOWN_COLUMNS if c in seen)
        return standard + tuple(c for c in seen if c not in KNOWN_COLUMNS)

    @property
    def sample_rate_hz(self) -> float | None:
        """Sample rate [Hz]: ``sample_rate_hz`` metadata if numeric, else estimated.

        The estimate is 1 / median time step over all events (None when no
        event has two samples).
        """
        text = self.metadata.get("sample_rate_hz")
        if text is not None:
            try:
                value = float(text)
            except ValueError:
                value = math.nan
            if math.isfinite(value) and value > 0:
                return value
        steps = [np.diff(e.time_s) for e in self.events if e.n_samples > 1]
        if not steps:
            return None
        return 1.0 / float(np.median(np.concatenate(steps)))


# --------------------------------------------------------------------------- reading


class _Fail(Exception):
    """Internal: the earliest problem found, before it gets its file name."""

    def __init__(self, line: int | None, column: str | None, reason: str):
        super().__init__(reason)
        self.line, self.column, self.reason = line, column, reason


@dataclass(frozen=True)
class _Table:
    """Cells of the data rows, column by column, up to the first malformed row."""

    header: list[str]
    header_line: int
    columns: list[Sequence[str]]  # one sequence of cell texts per header cell
    n_rows: int  # rows before the first malformed one
    n_data_lines: int  # all data rows, malformed ones included
    line_of: Callable[[int], int]  # data row index -> 1-based line number
    structure: _Fail | None  # the first malformed row, if any


def _short(text: str, limit: int = 40) -> str:
    return repr(text if len(text) <= limit else text[:limit] + "…")


def _load_text(path: Path) -> str:
    """File content as text: gunzip by magic bytes, strict UTF-8, LF line ends."""
    data = path.read_bytes()
    if data[:2] == _GZIP_MAGIC:
        try:
            data = gzip.decompress(data)
        except (OSError, EOFError, zlib.error) as exc:
            raise _Fail(None, None, f"broken gzip data ({exc or type(exc).__name__})") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise _Fail(line, None, f"invalid UTF-8 (byte 0x{data[exc.start]:02x})") from None
    if text.startswith("\ufeff"):  # spreadsheet tools like to prepend a BOM
        text = text[1:]
    text = text.replace("\r\n", "\n")
    if text.endswith("\r"):  # a CR LF file cut after its last CR
        text = text[:-1]
    stray = text.find("\r")
    if stray >= 0:
        # A CR that ends no line is a broken line end, wherever it sits.
        raise _Fail(text.count("\n", 0, stray) + 1, None, "carriage return (CR) that is not part of a CR LF line end")
    return text


def _parse_preamble(lines: list[str]) -> tuple[dict[str, str], list[str], int]:
    """Check the version line, collect metadata and comments; return the header's index."""
    first = lines[0].rstrip()
    # Blanks around the words are tolerated ("#cng-injector measurement v1"):
    # the line is still unambiguous.
    version = _VERSION_RE.fullmatch(first)
    if version is None:
        raise _Fail(1, None, f"first line must be {FORMAT_LINE!r}, found {_short(first)}")
    if version.group(1) != "v1":
        raise _Fail(1, None, f"unsupported format version {version.group(1)!r}; this reader reads v1")
    metadata: dict[str, str] = {}
    comments: list[str] = []
    index = 1
    while index < len(lines) and lines[index].startswith("#"):
        text = lines[index].rstrip()
        meta = _META_RE.fullmatch(text)
        if meta:
            metadata[meta.group(1)] = (meta.group(2) or "").strip()
        else:
            body = text[1:]
            comments.append(body[1:] if body.startswith(" ") else body)
        index += 1
    return metadata, comments, index


def _malformed(cells: Sequence[str], ncol: int, line: int) -> _Fail:
    if len(cells) <= 1 and not "".join(cells).strip():
        return _Fail(line, None, "empty line inside the data")
    return _Fail(line, None, f"expected {ncol} cells as in the header, found {len(cells)}")


def _tabulate(body: list[str], header_line: int) -> _Table:
    """Split the header and data lines into cells, column by column.

    Without quotes a row is ``line.split(",")`` and all rows are sliced out
    of one flat list (fast, line numbers are consecutive); with quotes the csv
    module splits them and reports the physical line of each row.
    """
    if not any('"' in ln for ln in body):
        header = body[0].split(",")
        ncol = len(header)
        data = body[1:]
        counts = list(map(str.count, data, itertools.repeat(",")))
        n_rows, structure = len(data), None
        if set(counts) - {ncol - 1}:
            n_rows = next(i for i, c in enumerate(counts) if c != ncol - 1)
            structure = _malformed(data[n_rows].split(","), ncol, header_line + 1 + n_rows)
        flat = ",".join(data[:n_rows]).split(",") if n_rows else []
        columns = [flat[j::ncol] for j in range(ncol)]
        first = header_line + 1
        return _Table(header, header_line, columns, n_rows, len(data), lambda r: first + r, structure)

    rows: list[list[str]] = []
    row_lines: list[int] = []
    # Feed the line ends back so a quoted line break stays inside its cell.
    reader = csv.reader((ln + "\n" for ln in body), strict=True)
    consumed = 0
    broken = None  # bad quoting ends the rows; earlier rows are still checked
    try:
        for row in reader:
            row_lines.append(header_line + consumed)
            consumed = reader.line_num
            rows.append(row)
    except csv.Error as exc:
        # Name the line where the broken row starts: an unclosed quote is
        # only noticed at the end of the file.
        broken = _Fail(header_line + consumed, None, f"malformed CSV quoting in the row starting here ({exc})")
        if not rows:
            raise broken from None
    header, data, data_lines = rows[0], rows[1:], row_lines[1:]
    ncol = len(header)
    n_rows, structure = len(data), broken
    for r, row in enumerate(data):
        if len(row) != ncol:
            n_rows, structure = r, _malformed(row, ncol, data_lines[r])
            break
    columns = list(zip(*data[:n_rows], strict=False)) if n_rows else [() for _ in range(ncol)]
    n_data_lines = len(data) + (broken is not None)
    return _Table(header, row_lines[0], columns, n_rows, n_data_lines, data_lines.__getitem__, structure)


def _parse_header(cells: list[str], line: int) -> list[str]:
    names = [c.strip() for c in cells]
    if all(_NUM_RE.fullmatch(c) for c in names):
        raise _Fail(line, None, f"missing header row: this line looks like data ({_short(','.join(cells))})")
    seen: dict[str, int] = {}
    for pos, name in enumerate(names, start=1):
        if not name:
            raise _Fail(line, None, f"header cell {pos} is empty; every column needs a name")
        if name in seen:
            raise _Fail(line, name, f"duplicate column (header cells {seen[name]} and {pos})")
        seen[name] = pos
    missing = [c for c in REQUIRED_COLUMNS if c not in seen]
    if missing:
        raise _Fail(line, missing[0], f"missing required column(s): {', '.join(missing)}")
    return names


def _explain_cell(raw: str, integer: bool, allow_empty: bool) -> str | None:
    """Why one cell is invalid, or None if it is fine (the strict, slow definition)."""
    text = raw.strip(" \t")
    if not text:
        return None if allow_empty else "empty value in a required column"
    if integer and _INT_RE.fullmatch(text):
        return None if _INT64_MIN <= int(text) <= _INT64_MAX else f"integer out of range: {_short(text)}"
    if not integer and _NUM_RE.fullmatch(text):
        return None if math.isfinite(float(text)) else f"value overflows to infinity: {_short(text)}"
    try:
        special = not math.isfinite(float(text))
    except ValueError:
        special = False
    if special:
        return f"nan/inf is not allowed: {_short(text)}"
    return f"not an integer: {_short(raw)}" if integer else f"not a number: {_short(raw)}"


def _first_bad(cells: Sequence[str], integer: bool, allow_empty: bool) -> tuple[int, str] | None:
    for row, raw in enumerate(cells):
        reason = _explain_cell(raw, integer, allow_empty)
        if reason is not None:
            return row, reason
    return None


def _convert(cells: Sequence[str], integer: bool, allow_empty: bool):
    """Parse one column.

    Returns ``(values, empty, bad)``: int64/float64 values (NaN in empty float
    cells), the mask of empty cells (None if there are none), and
    ``(row, reason)`` of the first invalid cell (values None then).

    Fast path: Python's ``int``/``float`` over the whole column (C loops).
    They accept a superset of the format's numbers: non-ASCII digits, ``_``
    digit groups, exotic whitespace, nan/inf, overflow. Those are excluded by
    whole-column checks; whatever fails is explained by the strict per-cell
    definition in :func:`_explain_cell`, so both paths accept the same cells.
    """
    n = len(cells)
    if n == 0:
        return np.empty(0, dtype=np.int64 if integer else np.float64), None, None
    joined = "\n".join(cells)
    if joined.isascii() and joined.count("\n") == n - 1 and not _ODD_CHARS_RE.search(joined):
        parse = int if integer else float
        dtype = np.int64 if integer else np.float64
        empty = None
        try:
            values = np.array(list(map(parse, cells)), dtype=dtype)
        except (ValueError, OverflowError):
            values = None
        if values is None and allow_empty:
            empty = np.array([not c.strip(" \t") for c in cells], dtype=bool)
            if empty.any():
                try:
                    values = np.array([parse("0" if e else c) for c, e in zip(cells, empty.tolist(), strict=False)], dtype=dtype)
                except (ValueError, OverflowError):
                    values = None
            else:
                empty = None
        if values is not None and (integer or np.isfinite(values).all()):
            if empty is not None and not integer:
                values[empty] = np.nan
            return values, empty, None
    bad = _first_bad(cells, integer, allow_empty)
    if bad is None:  # pragma: no cover - the checks above and _explain_cell disagree
        raise AssertionError("column rejected but every cell is valid")
    return None, None, bad


def _convert_extra(cells: Sequence[str]):
    """An unknown column: float if all non-empty cells are numbers, else text."""
    values, _, bad = _convert(cells, integer=False, allow_empty=True)
    if bad is None:
        return values, None
    for row, raw in enumerate(cells):
        try:
            if not math.isfinite(float(raw)):
                return None, (row, f"nan/inf is not allowed: {_short(raw.strip())}")
        except ValueError:
            pass
    return np.array(cells, dtype=str), None


def _value_problem(name: str, values: np.ndarray, known: np.ndarray | None) -> tuple[int, str] | None:
    """The value rules of ``drive`` and ``cylinder``: (first bad row, reason), or None.

    ``known`` masks the rows that hold a value (None: all do). Shared by the
    CSV and the MDF readers.
    """
    if name == "drive":
        wrong, what = ~np.isin(values, DRIVE_STATES), "drive must be 0 (off), 1 (supply) or 2 (low-current sense)"
    elif name == "cylinder":
        wrong, what = values < 1, "cylinder numbers are 1-based"
    else:
        return None
    if known is not None:
        wrong &= known
    if not wrong.any():
        return None
    row = int(np.argmax(wrong))
    return row, f"{what}, got {values[row]}"


def _check_cells(table: _Table, names: list[str]):
    """Parse every column; return parsed values, empty masks and cell problems."""
    problems: list[tuple[int, int, str, str]] = []  # (row, header position, column, reason)
    parsed: dict[str, np.ndarray] = {}
    empties: dict[str, np.ndarray | None] = {}
    for pos, (name, cells) in enumerate(zip(names, table.columns, strict=False)):
        empty = None
        if name in KNOWN_COLUMNS:
            integer = name in ("event", "drive", "cylinder")
            values, empty, bad = _convert(cells, integer, allow_empty=name not in REQUIRED_COLUMNS)
            if bad is None:
                bad = _value_problem(name, values, None if empty is None else ~empty)
            if bad is None and name == "drive" and empty is not None:
                values[empty] = DRIVE_UNKNOWN
            if bad is not None:
                # The cells before the bad one are valid; the event rules still
                # need them to find an earlier problem.
                values, empty, _ = _convert(cells[: bad[0]], integer, allow_empty=name not in REQUIRED_COLUMNS)
        else:
            values, bad = _convert_extra(cells)
        if bad is not None:
            problems.append((bad[0], pos, name, bad[1]))
        if values is not None:
            parsed[name] = values
            empties[name] = empty
    return parsed, empties, problems


def _check_events(parsed, empties, good: int, pos_of: dict[str, int], where) -> list[tuple[int, int, str, str]]:
    """Event rules over the first ``good`` rows (all their cells are valid).

    ``where(row)`` names a row in a message ("line 7", "sample 12 (...)").
    """
    problems: list[tuple[int, int, str, str]] = []
    event = parsed["event"][:good]
    time_s = parsed["time_s"][:good]
    new_run = np.concatenate(([True], event[1:] != event[:-1]))
    run_first = np.flatnonzero(new_run)
    first_run_row: dict[int, int] = {}
    for row in run_first.tolist():  # one iteration per run of rows, not per row
        number = int(event[row])
        if number in first_run_row:
            problems.append(
                (row, pos_of["event"], "event",
                 f"event {number} already appeared from {where(first_run_row[number])}; "
                 "rows of an event must be contiguous")
            )
            break
        first_run_row[number] = row
    # Compare, not subtract: a difference of huge times could overflow.
    backwards = ~new_run[1:] & (time_s[1:] <= time_s[:-1])
    if backwards.any():
        row = int(np.argmax(backwards)) + 1
        problems.append(
            (row, pos_of["time_s"], "time_s",
             f"time must increase strictly within event {int(event[row])}: "
             f"{time_s[row]!r} s after {time_s[row - 1]!r} s")
        )
    if "cylinder" in parsed:
        # One cylinder per event: compare each known cell with the first known
        # cell of its run.
        cyl = parsed["cylinder"][:good]
        empty = empties["cylinder"]
        known = np.ones(good, dtype=bool) if empty is None else ~empty[:good]
        run_of_row = np.cumsum(new_run) - 1
        idx = np.flatnonzero(known)
        if idx.size:
            first_known = np.zeros(run_first.size, dtype=np.int64)
            runs, first_pos = np.unique(run_of_row[idx], return_index=True)
            first_known[runs] = idx[first_pos]
            ref = cyl[first_known[run_of_row]]
            changed = known & (cyl != ref)
            if changed.any():
                row = int(np.argmax(changed))
                problems.append(
                    (row, pos_of["cylinder"], "cylinder",
                     f"cylinder changes within event {int(event[row])}: {cyl[row]} after {ref[row]}")
                )
    return problems


def _build_events(parsed: dict[str, np.ndarray], empties: dict, names: list[str]) -> list[MeasuredEvent]:
    event = parsed["event"]
    bounds = np.concatenate(([0], np.flatnonzero(event[1:] != event[:-1]) + 1, [event.size])).tolist()
    extras = [n for n in names if n not in KNOWN_COLUMNS]
    channels = [n for n in _OPTIONAL_FLOAT_COLUMNS + ("drive",) if n in parsed]
    events = []
    for a, b in zip(bounds[:-1], bounds[1:], strict=False):
        cylinder = None
        if "cylinder" in parsed:
            values = parsed["cylinder"][a:b]
            if empties["cylinder"] is not None:
                values = values[~empties["cylinder"][a:b]]
            cylinder = int(values[0]) if values.size else None
        events.append(
            MeasuredEvent(
                event=int(event[a]),
                time_s=parsed["time_s"][a:b],
                u_coil_V=parsed["u_coil_V"][a:b],
                i_coil_A=parsed["i_coil_A"][a:b],
                **{n: parsed[n][a:b] for n in channels},
                cylinder=cylinder,
                extra={n: parsed[n][a:b] for n in extras},
            )
        )
    return events


def _read(path: Path) -> Measurement:
    text = _load_text(path)
    if not text.strip():
        raise _Fail(1, None, f"empty file; expected {FORMAT_LINE!r} on line 1")
    lines = text.split("\n")
    if lines[-1] == "":
        lines.pop()  # the final line end does not open another line
    metadata, comments, header_index = _parse_preamble(lines)
    header_line = header_index + 1
    if header_index >= len(lines):
        raise _Fail(header_line, None, "missing header row: the file ends after the comments")
    if not lines[header_index].strip():
        raise _Fail(header_line, None, "missing header row: expected it here, found an empty line")
    # Blank lines at the very end are editor residue, not rows.
    end = len(lines)
    while not lines[end - 1].strip():
        end -= 1
    table = _tabulate(lines[header_index:end], header_line)
    names = _parse_header(table.header, table.header_line)
    if table.n_data_lines == 0:
        raise _Fail(header_line + 1, None, "no data rows after the header")

    parsed, empties, problems = _check_cells(table, names)
    # The event rules only look at rows before the first bad cell or row,
    # where every value is known; the earliest problem of all is reported.
    good = min([p[0] for p in problems] + [table.n_rows])
    if good > 0:
        problems += _check_events(parsed, empties, good, {n: i for i, n in enumerate(names)},
                                  lambda row: f"line {table.line_of(row)}")
    if problems:
        row, _, name, reason = min(problems)
        raise _Fail(table.line_of(row), name, reason)
    if table.structure is not None:
        raise table.structure
    events = _build_events(parsed, empties, names)
    return Measurement(path=path, metadata=metadata, events=tuple(events), comments=tuple(comments))


def read_measurement(path: str | os.PathLike, channels=None) -> Measurement:
    """Read a measurement CSV (plain or gzip) or an MDF4 file into a :class:`Measurement`.

    Args:
        path: the file; gzip and MDF content are detected by their magic bytes.
        channels: for MDF files, the channel map (text ``"u_coil_V=CH1,..."`` or
            ``{column: ChannelRef}``, see :mod:`.mdf`); a CSV names its columns
            itself and ignores it.

    Returns:
        The whole measurement; events in file order.

    Raises:
        MeasurementFormatError: the file breaks the format (file, line,
            column and reason of the earliest problem). Nothing is returned
            in part.
        OSError: the file cannot be read at all.
    """
    path = Path(path)
    from . import mdf  # here: mdf builds on this module's rules

    if mdf.is_mdf(path):
        return mdf.read_mdf(path, channels)
    try:
        return _read(path)
    except _Fail as fail:
        raise MeasurementFormatError(path, fail.line, fail.column, fail.reason) from None


# --------------------------------------------------------------------------- writing


def _format_floats(arr: np.ndarray) -> list[str]:
    # repr is Python's shortest string that parses back to the same double.
    return ["" if v != v else repr(v) for v in arr.tolist()]


def _check_event_for_writing(ev: MeasuredEvent) -> None:
    where = f"event {ev.event}"
    for name in REQUIRED_COLUMNS[1:]:
        if not np.isfinite(getattr(ev, name)).all():
            raise ValueError(f"{where}: {name} must be finite everywhere (a required column)")
    if (ev.time_s[1:] <= ev.time_s[:-1]).any():
        raise ValueError(f"{where}: time_s must increase strictly")
    for name in _OPTIONAL_FLOAT_COLUMNS:
        arr = getattr(ev, name)
        if arr is not None and np.isinf(arr).any():
            raise ValueError(f"{where}: {name} holds inf (only NaN, written empty, is allowed)")
    if ev.drive is not None and not np.isin(ev.drive, DRIVE_STATES + (DRIVE_UNKNOWN,)).all():
        raise ValueError(f"{where}: drive must be 0, 1, 2 or DRIVE_UNKNOWN")
    if ev.cylinder is not None and ev.cylinder < 1:
        raise ValueError(f"{where}: cylinder numbers are 1-based, got {ev.cylinder}")
    for name, arr in ev.extra.items():
        # The reader trims header names and refuses CR; csv quoting handles the rest.
        if not name or name != name.strip() or "\r" in name:
            raise ValueError(f"{where}: column name {name!r} cannot be written (empty, blank edge or CR)")
        if arr.dtype.kind == "f" and np.isinf(arr).any():
            raise ValueError(f"{where}: extra column {name!r} holds inf")
        if arr.dtype.kind == "U":
            for cell in arr.tolist():
                if "\r" in cell:  # the reader takes CR for a broken line end
                    raise ValueError(f"{where}: extra column {name!r} holds a carriage return")
                try:
                    bad = not math.isfinite(float(cell))
                except ValueError:
                    bad = False
                if bad:
                    raise ValueError(f"{where}: extra column {name!r} holds the text {cell!r}, read as nan/inf")


def _event_cells(ev: MeasuredEvent, header: list[str]) -> list[list[str]]:
    n = ev.n_samples
    cells: list[list[str]] = []
    for name in header:
        if name == "event":
            cells.append([str(ev.event)] * n)
        elif name == "cylinder":
            cells.append([("" if ev.cylinder is None else str(ev.cylinder))] * n)
        elif name == "drive":
            cells.append(
                [""] * n if ev.drive is None else ["" if d == DRIVE_UNKNOWN else str(d) for d in ev.drive.tolist()]
            )
        elif name in KNOWN_COLUMNS:
            arr = getattr(ev, name)
            cells.append([""] * n if arr is None else _format_floats(arr))
        else:
            arr = ev.extra.get(name)
            if arr is None:
                cells.append([""] * n)
            elif arr.dtype.kind == "f":
                cells.append(_format_floats(arr))
            else:
                cells.append(arr.tolist())
    return cells


def write_measurement(
    path: str | os.PathLike,
    measurement_or_events: Measurement | Iterable[MeasuredEvent],
    metadata: Mapping[str, str] | None = None,
) -> Path:
    """Write events in measurement CSV v1; gzip when the name ends in ``.gz``.

    Args:
        path: target file; replaced atomically (an existing file is untouched
            if writing fails).
        measurement_or_events: a :class:`Measurement` (its metadata and
            comments are written too) or an iterable of :class:`MeasuredEvent`.
        metadata: ``key: value`` pairs; they update the Measurement's own.
            Keys are letters, digits, ``_ . -``; values one line, written
            stripped of surrounding blanks.

    Floats are written with ``repr`` (shortest round-trip form, at most 17
    significant digits), NaN as an empty cell, so :func:`read_measurement`
    gives back bit-identical arrays. Columns: the standard ones that any event
    has, in format order, then extra columns in first-seen order; an event
    lacking a column gets empty cells there (reads back as NaN). A text extra
    column whose cells all look like numbers (or are all empty) reads back as
    a float column.

    Returns:
        The path written.

    Raises:
        ValueError: the events cannot form a valid file (no events, duplicate
            event numbers, non-finite required values, time not increasing,
            invalid drive/cylinder, bad metadata or comment).
    """
    path = Path(path)
    if isinstance(measurement_or_events, Measurement):
        m = measurement_or_events
        events, meta, comments = m.events, dict(m.metadata), list(m.comments)
    else:
        events = tuple(measurement_or_events)
        meta, comments = {}, []
        Measurement(events=events)  # validates types and unique event numbers
    meta.update(metadata or {})
    if not events:
        raise ValueError("a measurement file needs at least one event")
    for key, value in meta.items():
        if not re.fullmatch(r"[A-Za-z0-9_.\-]+", str(key)):
            raise ValueError(f"metadata key {key!r}: use letters, digits, '_', '.', '-'")
        if "\n" in str(value) or "\r" in str(value):
            raise ValueError(f"metadata {key!r}: the value must be one line")
    for text in comments:
        if "\n" in text or "\r" in text:
            raise ValueError(f"comment {text!r} must be one line")
        if _META_RE.fullmatch("# " + text.rstrip()):
            raise ValueError(f"comment {text!r} would read back as metadata")
    for ev in events:
        _check_event_for_writing(ev)
    header = list(Measurement(events=events).columns)

    # Write next to the target, then rename: a failed write never clobbers an
    # existing recording, and readers never see half a file.
    fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with open(fd, "wb") as raw_file:
            # mtime=0: identical content gives identical bytes (diffable,
            # cacheable); level 6 as gzip(1): level 9 costs 3x the time for ~1 %.
            binary = (
                gzip.GzipFile(filename="", mode="wb", fileobj=raw_file, mtime=0, compresslevel=6)
                if path.name.endswith(".gz")
                else raw_file
            )
            with io.TextIOWrapper(binary, encoding="utf-8", newline="") as out:
                out.write(FORMAT_LINE + "\n")
                for key, value in meta.items():
                    out.write(f"# {key}: {str(value).strip()}\n")
                for text in comments:
                    out.write(f"# {text.rstrip()}\n")
                writer = csv.writer(out, lineterminator="\n")
                writer.writerow(header)
                for ev in events:
                    writer.writerows(zip(*_event_cells(ev, header), strict=False))
        # mkstemp makes the file private (0600); a recording should be as
        # readable as any file the user writes, or keep the mode it had.
        os.chmod(tmp_name, path.stat().st_mode & 0o777 if path.exists() else 0o644)
        os.replace(tmp_name, path)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise
    return path


# --------------------------------------------------------------------------- summary


def _range(values: list[float], unit: str) -> str:
    lo, hi = f"{min(values):.4g}", f"{max(values):.4g}"
    return f"{lo} {unit}" if lo == hi else f"{lo}–{hi} {unit}"


def describe(measurement: Measurement) -> str:
    """One-paragraph human summary: events, samples, columns, sampling, operating point.

    Durations in ms, steps in µs, rates in kHz; the operating point is the
    range over events of each event's median supply voltage [V], coil
    temperature [°C] and gas pressure [bar].
    """
    m = measurement
    name = m.path.name if m.path is not None else "measurement"
    events = m.events
    numbers = m.event_numbers
    n_ev = len(events)
    if not events:
        return f"{name}: no events."
    if n_ev <= 6:
        num_text = ", ".join(map(str, numbers))
    else:
        num_text = f"{numbers[0]}…{numbers[-1]}"
    counts = [e.n_samples for e in events]
    per_event = f"{counts[0]}" if min(counts) == max(counts) else f"{min(counts)}–{max(counts)}"
    parts = [
        f"{name}: {n_ev} event{'s' if n_ev != 1 else ''} ({num_text}), {m.n_samples} samples ({per_event} per event)",
        "duration " + _range([e.duration_s * 1e3 for e in events], "ms"),
        "columns " + ", ".join(m.columns),
    ]
    steps = [np.diff(e.time_s) for e in events if e.n_samples > 1]
    if steps:
        dt = np.concatenate(steps)
        # the step may differ per event; uniform means one step everywhere
        median = float(np.median(dt))
        uniform = float(np.max(np.abs(dt - median))) <= 1e-3 * median
        parts.append(
            f"sampling {'uniform' if uniform else 'non-uniform'}, median step {median * 1e6:.4g} µs "
            f"(≈ {1.0 / median / 1e3:.4g} kHz)"
        )
    if "sample_rate_hz" in m.metadata:
        parts.append(f"metadata sample_rate_hz {m.metadata['sample_rate_hz']}")
    point = []
    for label, attr, unit in (
        ("supply", "u_supply_median_V", "V"),
        ("coil temperature", "coil_temp_median_C", "°C"),
        ("gas pressure", "p_gas_median_bar", "bar"),
    ):
        values = [v for v in (getattr(e, attr) for e in events) if v is not None]
        point.append(f"{label} {_range(values, unit)}" if values else f"{label} not recorded")
    parts.append("operating point (event medians): " + ", ".join(point))
    parts.append("peak current " + _range([e.i_peak_A for e in events], "A"))
    n_lift = sum(e.has_lift for e in events)
    parts.append(f"lift measured in {n_lift} of {n_ev} events")
    cylinders = sorted({e.cylinder for e in events if e.cylinder is not None})
    if cylinders:
        parts.append("cylinders " + ", ".join(map(str, cylinders)))
    if "source" in m.metadata:
        parts.append(f"source: {m.metadata['source']}")
    return "; ".join(parts) + "."
