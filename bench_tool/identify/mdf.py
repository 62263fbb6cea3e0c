"""ASAM MDF4 measurement files: the measurement format's rules on bench recordings.

Benches record into MDF (``.mf4``) with their own channel names and units.
:func:`read_mdf` turns such a file into the same :class:`Measurement` the CSV
reader gives, by a *channel map* from the format's columns to MDF channels::

    u_coil_V=CH1,i_coil_A=CH2[mA],lift_m=Lift@1,coil_temp_C=T_coil,event=Trigger

Each entry is ``COLUMN=CHANNEL[@GROUP][[UNIT]]``: ``@GROUP`` picks the data
group when a channel name occurs in several, ``[UNIT]`` gives the unit of a
channel whose unit string is empty (when the file has one too, both must
agree). Channel names cannot hold ``,`` or ``=``. Without a map, every format
column is looked up under its own name (what :func:`write_mdf` writes).

Rules (the CSV page's, with channels for columns and samples for lines):

- ``u_coil_V`` and ``i_coil_A`` are required; any format column may be mapped;
  a key that is not a format column is kept as an extra column, values as
  recorded. Unmapped channels of the file are ignored.
- Units are converted from the channel's unit string to the column's unit:
  V (mV, kV), A (mA, uA/µA), m (mm, um/µm, nm), s (ms, us/µs, ns), °C (degC,
  C, ℃, K), bar (mbar, Pa, hPa, kPa, MPa, psi); ``event``, ``drive`` and
  ``cylinder`` take no unit (empty, ``-`` or ``1``). Any other unit string is an
  error naming the channel.
- Time base: that of ``i_coil_A``. ``u_coil_V``, ``lift_m``, ``event``,
  ``drive``, ``time_s`` and extras must share it exactly; the slow channels
  ``u_supply_V``, ``coil_temp_C``, ``p_gas_bar`` may have their own and are
  interpolated linearly (held at the ends), ``cylinder`` is held.
- ``time_s``: the mapped channel, else the master time minus the first
  sample's time of each event (a bench record of an event starts at its
  switch-on trigger). Sampling need not be uniform.
- ``event``: the mapped channel (integers), else the whole file is event 0.
  Rows of an event are contiguous, time increases strictly within an event,
  ``drive`` is 0/1/2, ``cylinder`` >= 1 and constant per event: the same
  checks as for CSV (one implementation, in :mod:`.measurement`).
- ``inf`` anywhere and NaN (or an invalidated sample) in a required channel
  are errors; NaN in an optional channel is an empty cell.

Errors are :class:`MeasurementFormatError` with ``column`` = ``"COLUMN (channel
NAME)"`` and the sample index and time in the reason: ``FILE: column i_coil_A
(channel CH2): sample 17 (t = 0.00017 s): ...``. A file asammdf cannot open is
one error naming the file. asammdf (the ``mdf`` extra) is needed only here.
"""

from __future__ import annotations

import contextlib
import gc
import logging
import os
import re
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np

from .measurement import (DRIVE_UNKNOWN, KNOWN_COLUMNS, REQUIRED_COLUMNS, Measurement, MeasurementFormatError,
                          _build_events, _check_events, _value_problem)

__all__ = ["MDF_MAGICS", "ChannelRef", "is_mdf", "parse_channel_map", "read_mdf", "write_mdf"]

#: First bytes of an MDF file (finalised, and as written by a logger still running).
MDF_MAGICS = (b"MDF     ", b"UnFinMF ")
_INSTALL_HINT = "reading MDF files needs asammdf (a dependency of this package): pip install 'asammdf>=8,<9'"

_INTEGER_COLUMNS = ("event", "drive", "cylinder")
_SLOW_COLUMNS = ("u_supply_V", "coil_temp_C", "p_gas_bar")

# Unit strings per quantity -> (scale, offset): value_in_column_unit = scale * value + offset.
_VOLT = {"V": (1.0, 0.0), "mV": (1e-3, 0.0), "kV": (1e3, 0.0)}
_QUANTITY_UNITS: dict[str, tuple[str, dict[str, tuple[float, float]]]] = {
    "voltage": ("V", _VOLT),
    "current": ("A", {"A": (1.0, 0.0), "mA": (1e-3, 0.0), "uA": (1e-6, 0.0)}),
    "length": ("m", {"m": (1.0, 0.0), "mm": (1e-3, 0.0), "um": (1e-6, 0.0), "nm": (1e-9, 0.0)}),
    "time": ("s", {"s": (1.0, 0.0), "ms": (1e-3, 0.0), "us": (1e-6, 0.0), "ns": (1e-9, 0.0)}),
    "temperature": ("°C", {"degC": (1.0, 0.0), "K": (1.0, -273.15)}),
    "pressure": ("bar", {"bar": (1.0, 0.0), "mbar": (1e-3, 0.0), "Pa": (1e-5, 0.0), "hPa": (1e-3, 0.0),
                         "kPa": (1e-2, 0.0), "MPa": (10.0, 0.0), "psi": (0.0689475729, 0.0)}),
    "count": ("no unit", {"": (1.0, 0.0)}),
}
_COLUMN_QUANTITY = {"u_coil_V": "voltage", "u_supply_V": "voltage", "i_coil_A": "current", "lift_m": "length",
                    "time_s": "time", "coil_temp_C": "temperature", "p_gas_bar": "pressure",
                    "event": "count", "drive": "count", "cylinder": "count"}
# Spellings of the same unit, folded before the look-up.
_UNIT_ALIASES = {"°C": "degC", "deg C": "degC", "℃": "degC", "C": "degC", "-": "", "1": ""}
#: The unit :func:`write_mdf` writes for each column.
COLUMN_UNITS = {"u_coil_V": "V", "u_supply_V": "V", "i_coil_A": "A", "lift_m": "m", "time_s": "s",
                "coil_temp_C": "°C", "p_gas_bar": "bar", "event": "", "drive": "", "cylinder": ""}

_ENTRY_RE = re.compile(r"(?P<name>[^@\[\]]+?)(?:@(?P<group>[0-9]+))?(?:\[(?P<unit>[^\]]*)\])?")
_KEY_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_.\-]*")


@dataclass(frozen=True)
class ChannelRef:
    """Where a column comes from: channel name, optional data group and declared unit."""

    name: str
    group: int | None = None
    unit: str | None = None

    def __str__(self) -> str:
        return self.name if self.group is None else f"{self.name}@{self.group}"


def parse_channel_map(text: str) -> dict[str, ChannelRef]:
    """``"u_coil_V=CH1,i_coil_A=CH2[mA],..."`` -> ``{column: ChannelRef}``.

    :raises ValueError: an entry without ``=``, an empty or repeated column, a
        column name that is not a name, or a malformed channel.
    """
    out: dict[str, ChannelRef] = {}
    for raw in text.split(","):
        entry = raw.strip()
        if not entry:
            continue
        key, sep, value = entry.partition("=")
        key, value = key.strip(), value.strip()
        if not sep or not key or not value:
            raise ValueError(f"channel map entry {entry!r}: write COLUMN=CHANNEL, e.g. i_coil_A=CH2")
        if not _KEY_RE.fullmatch(key):
            raise ValueError(f"channel map entry {entry!r}: {key!r} is not a column name")
        if key in out:
            raise ValueError(f"channel map: {key} is given twice")
        match = _ENTRY_RE.fullmatch(value)
        if match is None:
            raise ValueError(f"channel map entry {entry!r}: write CHANNEL, CHANNEL@GROUP or CHANNEL[UNIT]")
        group = match["group"]
        out[key] = ChannelRef(match["name"].strip(), None if group is None else int(group), match["unit"])
    if not out:
        raise ValueError("channel map is empty")
    return out


def is_mdf(path: str | os.PathLike) -> bool:
    """True when the file starts like an MDF file (by content, not by name)."""
    with open(path, "rb") as f:
        return f.read(8) in MDF_MAGICS


def _fold_unit(unit: str) -> str:
    text = unit.strip().replace("µ", "u").replace("μ", "u")
    return _UNIT_ALIASES.get(text, text)


class _Fail(Exception):
    def __init__(self, column: str | None, reason: str):
        super().__init__(reason)
        self.column, self.reason = column, reason


@contextlib.contextmanager
def _quiet_asammdf():
    # asammdf logs its own errors to stderr; here they become one clear message.
    logger = logging.getLogger("asammdf")
    level = logger.level
    logger.setLevel(logging.CRITICAL + 1)
    try:
        yield
    finally:
        logger.setLevel(level)


def _locate(mdf, column: str, ref: ChannelRef, label: str) -> tuple[int, int]:
    places = mdf.channels_db.get(ref.name)
    if not places:
        names = sorted(n for n in mdf.channels_db if n != "time")
        listed = ", ".join(names[:12]) + (", ..." if len(names) > 12 else "")
        raise _Fail(label, f"no channel {ref.name!r} in the file (channels: {listed})")
    if ref.group is not None:
        hits = [p for p in places if p[0] == ref.group]
        if not hits:
            raise _Fail(label, f"channel {ref.name!r} is not in data group {ref.group} "
                                f"(it is in {', '.join(str(g) for g, _ in places)})")
        return hits[0]
    groups = sorted({g for g, _ in places})
    if len(groups) > 1:
        raise _Fail(label, f"channel {ref.name!r} is in data groups {', '.join(map(str, groups))}: "
                           f"write {column}={ref.name}@GROUP")
    return places[0]


def _conversion(column: str, unit_file: str, ref: ChannelRef, label: str) -> tuple[float, float]:
    declared = ref.unit
    if declared is not None and unit_file.strip() and _fold_unit(declared) != _fold_unit(unit_file):
        raise _Fail(label, f"the map says unit {declared!r}, the file says {unit_file!r}")
    unit = unit_file if unit_file.strip() else (declared or "")
    quantity = _COLUMN_QUANTITY.get(column)
    if quantity is None:  # an extra column: kept as recorded
        return 1.0, 0.0
    target, table = _QUANTITY_UNITS[quantity]
    conv = table.get(_fold_unit(unit))
    if conv is None:
        known = ", ".join(repr(u) for u in table) if quantity != "count" else "none"
        hint = " (declare it in the map: COLUMN=CHANNEL[UNIT])" if not unit.strip() else ""
        raise _Fail(label, f"unit {unit!r} is not a {quantity} unit convertible to {target}; "
                           f"accepted: {known}{hint}")
    return conv


def _at(t: np.ndarray, row: int) -> str:
    return f"sample {row} (t = {float(t[row]):.9g} s)"


def _load(mdf, column: str, ref: ChannelRef) -> tuple[np.ndarray, np.ndarray, str]:
    """(timestamps, values in the column's unit, label) of one mapped channel."""
    label = f"{column} (channel {ref})"
    group, index = _locate(mdf, column, ref, label)
    sig = mdf.get(ref.name, group=group, index=index)
    values = np.asarray(sig.samples)
    if values.dtype.kind not in "iufb" or values.ndim != 1:
        raise _Fail(label, f"holds {values.dtype} samples of shape {values.shape}; a number per sample is needed")
    scale, offset = _conversion(column, str(sig.unit or ""), ref, label)
    values = values.astype(np.float64) * scale + offset
    if sig.invalidation_bits is not None:
        values[np.asarray(sig.invalidation_bits, dtype=bool)] = np.nan
    t = np.asarray(sig.timestamps, dtype=np.float64)
    return t, values, label


def _check_values(column: str, t: np.ndarray, values: np.ndarray, label: str) -> np.ndarray | None:
    """Finite-ness and integer rules; returns the empty mask (None when nothing is empty)."""
    inf = np.isinf(values)
    if inf.any():
        raise _Fail(label, f"{_at(t, int(np.argmax(inf)))}: inf is not a value")
    empty = np.isnan(values)
    if empty.any() and column in REQUIRED_COLUMNS:
        raise _Fail(label, f"{_at(t, int(np.argmax(empty)))}: no value (NaN or invalid) in a required column")
    if column in _INTEGER_COLUMNS:
        frac = ~empty & (values != np.round(values))
        if frac.any():
            row = int(np.argmax(frac))
            raise _Fail(label, f"{_at(t, row)}: {float(values[row])!r} is not an integer")
    return empty if empty.any() else None


def _resample(column: str, t_ref: np.ndarray, t: np.ndarray, values: np.ndarray, label: str,
              ref_label: str) -> np.ndarray:
    if t.size == t_ref.size and np.array_equal(t, t_ref):
        return values
    if column in _SLOW_COLUMNS or column == "cylinder":
        if t.size == 0 or np.any(t[1:] < t[:-1]):
            raise _Fail(label, "its own time base is empty or not increasing")
        if column == "cylinder":  # held: the last sample at or before each reference time
            return values[np.clip(np.searchsorted(t, t_ref, side="right") - 1, 0, t.size - 1)]
        return np.interp(t_ref, t, values)
    span = f"{t.size} samples" + (f" from {t[0]!r} s to {t[-1]!r} s" if t.size else "")
    raise _Fail(label, f"sampled on its own time base ({span}); it must share the time base of {ref_label}")


def _event_times(event: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Master time minus the first time of each run of equal event numbers."""
    starts = np.concatenate(([True], event[1:] != event[:-1]))
    first = np.maximum.accumulate(np.where(starts, np.arange(t.size), 0))
    return t - t[first]


def _read(mdf, path: Path, channels: Mapping[str, ChannelRef] | None) -> Measurement:
    if channels is None:
        channels = {c: ChannelRef(c) for c in KNOWN_COLUMNS if c in mdf.channels_db}
    for column in ("u_coil_V", "i_coil_A"):
        if column not in channels:
            hint = "" if channels else " (the file has no channels named after the format's columns)"
            raise _Fail(None, f"{column} is required: map it, e.g. --channels {column}=CHANNEL{hint}")
    t_ref, i_values, ref_label = _load(mdf, "i_coil_A", channels["i_coil_A"])
    if t_ref.size == 0:
        raise _Fail(ref_label, "no samples")
    columns: dict[str, np.ndarray] = {"i_coil_A": i_values}
    labels = {"i_coil_A": ref_label}
    for column, ref in channels.items():
        if column == "i_coil_A":
            continue
        t, values, label = _load(mdf, column, ref)
        columns[column] = _resample(column, t_ref, t, values, label, ref_label)
        labels[column] = label
    parsed: dict[str, np.ndarray] = {}
    empties: dict[str, np.ndarray | None] = {}
    for column, values in columns.items():
        empty = _check_values(column, t_ref, values, labels[column])
        if column in _INTEGER_COLUMNS:
            ints = np.where(np.isnan(values), 0, values).astype(np.int64)
            if column == "drive" and empty is not None:
                ints[empty] = DRIVE_UNKNOWN
            bad = _value_problem(column, ints, None if empty is None else ~empty)
            if bad is not None:
                raise _Fail(labels[column], f"{_at(t_ref, bad[0])}: {bad[1]}")
            values = ints
        parsed[column], empties[column] = values, empty
    if "event" not in parsed:
        parsed["event"], empties["event"], labels["event"] = np.zeros(t_ref.size, np.int64), None, "event"
    if "time_s" not in parsed:
        parsed["time_s"], empties["time_s"] = _event_times(parsed["event"], t_ref), None
        labels["time_s"] = f"time_s (master time of {channels['i_coil_A']})"
    names = ["event", "time_s"] + [c for c in columns if c not in ("event", "time_s")]
    problems = _check_events(parsed, empties, t_ref.size, {n: k for k, n in enumerate(names)},
                             lambda row: _at(t_ref, row))
    if problems:
        row, _, name, reason = min(problems)
        raise _Fail(labels[name], f"{_at(t_ref, row)}: {reason}")
    events = _build_events(parsed, empties, names)
    meta = {"format": f"ASAM MDF {mdf.version}",
            "channels": ",".join(f"{c}={r}" for c, r in channels.items())}
    comment = _header_text(mdf)
    if comment:
        meta["source"] = comment
    return Measurement(path=path, metadata=meta, events=tuple(events))


def _header_text(mdf) -> str:
    raw = str(getattr(mdf.header, "comment", "") or "")
    match = re.search(r"<TX>(.*?)</TX>", raw, flags=re.S)
    text = match.group(1) if match else re.sub(r"<[^>]*>", " ", raw)
    return " ".join(text.split())


def read_mdf(path: str | os.PathLike, channels: Mapping[str, ChannelRef] | str | None = None) -> Measurement:
    """Read an MDF4 file into a :class:`Measurement` by a channel map (see the module docstring).

    :param path: the ``.mf4`` file.
    :param channels: ``{column: ChannelRef}``, the map's text, or None for
        channels named after the columns.
    :raises MeasurementFormatError: the file or the map breaks the rules (one
        message naming the file, the column and channel, the sample).
    """
    path = Path(path)
    try:
        refs = parse_channel_map(channels) if isinstance(channels, str) else channels
    except ValueError as exc:
        raise MeasurementFormatError(path, None, None, str(exc)) from None
    try:
        from asammdf import MDF
    except ImportError:
        raise MeasurementFormatError(path, None, None, _INSTALL_HINT) from None
    with _quiet_asammdf(), open(path, "rb") as handle:
        mdf = _open(MDF, handle, path)
        try:
            return _read(mdf, path, refs)
        except _Fail as fail:
            raise MeasurementFormatError(path, None, fail.column, fail.reason) from None
        except (ValueError, KeyError, IndexError, OSError, EOFError) as exc:  # damaged data blocks
            raise MeasurementFormatError(path, None, None, f"cannot read the MDF data ({_one_line(exc)})") from None
        finally:
            mdf.close()


def _open(mdf_class, handle, path: Path):
    """``MDF(handle)``, or one MeasurementFormatError for a file asammdf cannot open.

    On a damaged file asammdf's constructor fails half-way, and the half-built
    object's ``__del__`` then fails too ("Exception ignored in MDF4.__del__",
    printed at some later collection). That second failure is expected here
    and swallowed while the object is freed; any other goes to the usual hook.
    """
    reason = None
    usual = sys.unraisablehook

    def hook(unraisable):
        where = getattr(unraisable.object, "__module__", "") or ""
        if not where.startswith("asammdf"):
            usual(unraisable)

    sys.unraisablehook = hook
    try:
        try:
            return mdf_class(handle)
        except Exception as exc:  # asammdf raises many kinds on a damaged file
            reason = _one_line(exc).replace(f'"{handle!r}"', "the file")
        gc.collect()
    finally:
        sys.unraisablehook = usual
    raise MeasurementFormatError(path, None, None, f"not a readable MDF file ({reason})")


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= 160 else text[:160] + "…"


def write_mdf(path: str | os.PathLike, measurement: Measurement, names: Mapping[str, str] | None = None,
              units: Mapping[str, str] | None = None, gap_s: float = 1e-3) -> Path:
    """Write a measurement as MDF 4.10: one data group, events end to end on the master time.

    Every column becomes a channel (``names`` renames, ``units`` picks another
    unit of the same quantity, values scaled to it); ``time_s`` is written as a
    channel too, and the master time runs on from event to event with
    ``gap_s`` between them. NaN (empty cells) is written as NaN.

    :returns: the path written.
    """
    from asammdf import MDF, Signal

    names, units = dict(names or {}), dict(units or {})
    columns = measurement.columns
    data: dict[str, list[np.ndarray]] = {c: [] for c in columns}
    master: list[np.ndarray] = []
    offset = 0.0
    for ev in measurement.events:
        master.append(offset + ev.time_s - ev.time_s[0])
        offset = float(master[-1][-1]) + gap_s
        for c in columns:
            try:
                values = np.asarray(ev.column(c))
            except KeyError:  # a column this event lacks: empty cells
                values = np.full(ev.n_samples, np.nan)
            if values.dtype.kind not in "iuf":
                raise ValueError(f"event {ev.event}: column {c!r} holds text; MDF channels hold numbers")
            data[c].append(values.astype(np.float64) if c == "cylinder" else values)
    t = np.concatenate(master)
    signals = []
    for c in columns:
        values = np.concatenate(data[c])
        unit = units.get(c, COLUMN_UNITS.get(c, ""))
        if c in _COLUMN_QUANTITY and unit != COLUMN_UNITS[c]:
            scale, off = _QUANTITY_UNITS[_COLUMN_QUANTITY[c]][1][_fold_unit(unit)]
            values = (values.astype(np.float64) - off) / scale
        signals.append(Signal(samples=values, timestamps=t, name=names.get(c, c), unit=unit))
    mdf = MDF(version="4.10")
    mdf.header.comment = measurement.metadata.get("source", "cng-injector measurement")
    mdf.append(signals)
    # asammdf gives any file name the suffix .mf4: write a temporary .mf4 beside
    # the target and rename it (also atomic, as the CSV writer).
    path = Path(path)
    fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".mf4")
    os.close(fd)
    try:
        mdf.save(tmp_name, overwrite=True)
        os.chmod(tmp_name, 0o644)
        os.replace(tmp_name, path)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise
    finally:
        mdf.close()
    return path
