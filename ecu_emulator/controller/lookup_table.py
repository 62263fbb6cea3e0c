"""Base-value look-up table of the brake pulses (paper section 4.3, Eqs. 17-18).

``t_p = t_p,b + dt_p`` and ``t_b = t_b,b + dt_b``: the rough base values
``t_p,b``, ``t_b,b`` come from a table over the operating point and lead the
optimiser into the convex neighbourhood of the global minimum; the DFP
optimiser supplies the fine tuning. This table holds, for each stop (opening,
closing), the base pattern ``[t_p, t_b]`` [s] on a regular grid over

* supply voltage ``u_supply_V`` [V],
* gas pressure ``p_gas_bar`` [bar],
* coil temperature ``coil_temp_C`` [deg C] (the observer's estimate, Eq. 14),

read by trilinear interpolation, clamped at the grid edges (no
extrapolation). Beyond the paper the table LEARNS: :meth:`LookupTable.learn`
writes a converged pattern back into the 8 neighbouring nodes (normalised
LMS with the trilinear weights), so a return to that operating point starts
closer to its optimum; the original (calibrated) table is kept for
:meth:`LookupTable.reset`. Files: ``.json`` (readable) or ``.npz``, both with
the grid, units, source and plant parameter hash.

Single-point look-up and learning, which the controller does every cycle,
are compiled (``_table_kernel.py``); ``lookup_many`` stays vectorised numpy.

Everything lives in the object; no module-level mutable state.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import hashlib
import json
import math
import zipfile
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from types import MappingProxyType
from typing import Any, Callable, Sequence

import numpy as np

from . import _table_kernel as _k

__all__ = ("LUTGrid", "LookupTable", "Stop", "parameter_hash", "FORMAT_NAME", "FORMAT_VERSION")

FORMAT_NAME = "cng-injector-base-value-lut"
FORMAT_VERSION = 1
KELVIN_OFFSET = 273.15
_AXES = ("u_supply_V", "p_gas_bar", "coil_temp_C")
_UNITS = MappingProxyType({"u_supply_V": "V", "p_gas_bar": "bar", "coil_temp_C": "degC",
                          "t_p": "s", "t_b": "s"})


class Stop(str, Enum):
    """Which brake pulse: at the upper stop (opening) or lower stop (closing)."""

    OPENING = "opening"
    CLOSING = "closing"

    @property
    def index(self) -> int:  # type: ignore[override]  # shadows str.index on purpose: 0/1 per stop
        return 0 if self is Stop.OPENING else 1


@dataclass(frozen=True)
class LUTGrid:
    """Grid axes (each strictly increasing, >= 1 point; a single point makes
    the table constant along that axis).

    Default: an assumption spanning a vehicle net (9-16 V), the rail around
    its 8 bar set point (6-10 bar, paper section 2.2 and Fig. 5 at 9.3 bar)
    and a cold to hot coil (-20..120 deg C).
    """

    u_supply_V: tuple[float, ...] = (9.0, 11.0, 12.0, 13.5, 15.0, 16.0)
    p_gas_bar: tuple[float, ...] = (6.0, 7.0, 8.0, 9.0, 10.0)
    coil_temp_C: tuple[float, ...] = (-20.0, 20.0, 60.0, 90.0, 120.0)

    def __post_init__(self) -> None:
        for name in _AXES:
            ax = np.asarray(getattr(self, name), float)
            if ax.ndim != 1 or ax.size < 1 or not np.all(np.isfinite(ax)):
                raise ValueError(f"grid axis {name} must be a non-empty list of finite numbers")
            if ax.size > 1 and np.any(np.diff(ax) <= 0):
                raise ValueError(f"grid axis {name} must be strictly increasing: {tuple(ax)}")
            object.__setattr__(self, name, tuple(float(v) for v in ax))

    @property
    def axes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        u, p, t = (np.asarray(getattr(self, n), float) for n in _AXES)
        return u, p, t

    @property
    def shape(self) -> tuple[int, int, int]:
        u, p, t = (len(getattr(self, n)) for n in _AXES)
        return u, p, t

    def as_dict(self) -> dict:
        return {n: list(getattr(self, n)) for n in _AXES}


def parameter_hash(obj: Any) -> str:
    """Stable short hash (16 hex digits of SHA-256) of a parameter object
    (dataclasses, dicts, numpy arrays, numbers), to tie a table to the plant
    parameters it was calibrated on."""

    def plain(o: Any) -> Any:
        if dataclasses.is_dataclass(o) and not isinstance(o, type):
            return {"__type__": type(o).__name__,
                    **{f.name: plain(getattr(o, f.name)) for f in dataclasses.fields(o)}}
        if isinstance(o, dict):
            return {str(k): plain(v) for k, v in sorted(o.items(), key=lambda kv: str(kv[0]))}
        if isinstance(o, (list, tuple)):
            return [plain(v) for v in o]
        if isinstance(o, np.ndarray):
            return [plain(v) for v in o.tolist()]
        if isinstance(o, (np.floating, float)):
            return float.hex(float(o))          # exact, locale/format independent
        if isinstance(o, (np.integer, int, bool, str)) or o is None:
            return o.item() if isinstance(o, np.generic) else o
        if isinstance(o, Enum):
            return o.value
        return repr(o)

    blob = json.dumps(plain(obj), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


#: Stop or its value string -> index in the value array (a dict look-up
#: instead of the slower ``Stop(stop).index``).
_STOP_INDEX = {Stop.OPENING: 0, Stop.CLOSING: 1, "opening": 0, "closing": 1}


def _stop_index(stop: Stop | str) -> int:
    try:
        return _STOP_INDEX[stop]
    except (KeyError, TypeError):
        raise ValueError(f"{stop!r} is not a valid Stop") from None


def _finite_point(u: float, p: float, T: float) -> tuple[float, float, float]:
    u, p, T = float(u), float(p), float(T)
    if not (math.isfinite(u) and math.isfinite(p) and math.isfinite(T)):
        raise ValueError("points must be finite (N, 3): u_supply_V, p_gas_bar, coil_temp_C")
    return u, p, T


def _op_values(op: Any) -> tuple[float, float, float]:
    """(u [V], p [bar], T [deg C]) from an object with u_supply_V, p_gas_bar
    and coil_temp_C or coil_temp_K."""
    if hasattr(op, "coil_temp_C"):
        T = float(op.coil_temp_C)
    elif hasattr(op, "coil_temp_K"):
        T = float(op.coil_temp_K) - KELVIN_OFFSET
    else:
        raise TypeError(f"{type(op).__name__} has no coil_temp_C or coil_temp_K")
    return float(op.u_supply_V), float(op.p_gas_bar), T


class LookupTable:
    """Base values ``[t_p, t_b]`` [s] per stop over (U [V], p [bar], T [deg C]).

    Parameters
    ----------
    grid : :class:`LUTGrid`.
    values : array of shape ``grid.shape + (2, 2)``: ``[..., stop, (t_p, t_b)]``
        with stop 0 = opening, 1 = closing, in s.
    source : where the values come from (e.g. "offline search on plant
        default_injector", "bench calibration 2024-05").
    plant_hash : :func:`parameter_hash` of the plant parameters used.
    learning_rate : fraction of the error at an operating point removed by one
        :meth:`learn` with weight 1 (normalised LMS), in (0, 1].
    max_deviation_s : learning never moves a node further than this from the
        original table (None: unbounded). Default 200 us: learning corrects,
        it does not re-calibrate.
    """

    def __init__(self, grid: LUTGrid, values: np.ndarray, source: str = "",
                 plant_hash: str = "", learning_rate: float = 0.5,
                 max_deviation_s: float | None = 200e-6,
                 original_values: np.ndarray | None = None,
                 n_learned: int = 0, created: str | None = None) -> None:
        self._grid = grid
        v = np.array(values, dtype=float)
        expected = grid.shape + (2, 2)
        if v.shape != expected:
            raise ValueError(f"values have shape {v.shape}, the grid needs {expected}")
        if not np.all(np.isfinite(v)) or np.any(v < 0):
            raise ValueError("table values must be finite and >= 0 s")
        if not 0.0 < learning_rate <= 1.0:
            raise ValueError("learning_rate must be in (0, 1]")
        if max_deviation_s is not None and not max_deviation_s > 0:
            raise ValueError("max_deviation_s must be > 0 or None")
        self._values = v
        self._axes = grid.axes          # contiguous float arrays for the kernels
        if original_values is None:
            self._original = v.copy()
        else:
            o = np.array(original_values, dtype=float)
            if o.shape != expected or not np.all(np.isfinite(o)):
                raise ValueError("original values do not match the grid")
            self._original = o
        self._original.setflags(write=False)
        self.source = str(source)
        self.plant_hash = str(plant_hash)
        self.learning_rate = float(learning_rate)
        self.max_deviation_s = max_deviation_s
        self.n_learned = int(n_learned)
        self.created = created or _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")

    # ---------------------------------------------------------- construction

    @classmethod
    def from_function(cls, grid: LUTGrid,
                      f: Callable[[float, float, float], Sequence[float]],
                      source: str = "", plant_hash: str = "", **kwargs: Any) -> "LookupTable":
        """Fill the table by calling ``f(u_supply_V, p_gas_bar, coil_temp_C)
        -> (t_p_o, t_b_o, t_p_c, t_b_c)`` [s] at every node (e.g. an offline
        search on the plant model)."""
        values = np.empty(grid.shape + (2, 2))
        U, P, T = grid.axes
        for i, u in enumerate(U):
            for j, p in enumerate(P):
                for k, t in enumerate(T):
                    r = np.asarray(f(float(u), float(p), float(t)), float).reshape(-1)
                    if r.size != 4:
                        raise ValueError(f"f({u}, {p}, {t}) returned {r.size} values, "
                                         "expected (t_p_o, t_b_o, t_p_c, t_b_c)")
                    values[i, j, k] = r.reshape(2, 2)
        return cls(grid, values, source=source, plant_hash=plant_hash, **kwargs)

    @classmethod
    def constant(cls, t_p_o: float, t_b_o: float, t_p_c: float, t_b_c: float,
                 grid: LUTGrid | None = None, **kwargs: Any) -> "LookupTable":
        """Table with the same values everywhere (a first guess)."""
        return cls.from_function(grid or LUTGrid(), lambda u, p, T: (t_p_o, t_b_o, t_p_c, t_b_c),
                                 **kwargs)

    # -------------------------------------------------------------- reading

    @property
    def grid(self) -> LUTGrid:
        return self._grid

    @property
    def values(self) -> np.ndarray:
        """Current (learnt) values, read-only view ``[iu, ip, iT, stop, (t_p, t_b)]`` [s]."""
        v = self._values.view()
        v.setflags(write=False)
        return v

    @property
    def original_values(self) -> np.ndarray:
        """The calibrated values before any learning (read-only)."""
        return self._original

    def _weights(self, pts: np.ndarray) -> tuple[list[tuple[np.ndarray, ...]], np.ndarray]:
        """Corner indices (8 tuples of index arrays) and trilinear weights
        (N, 8) for points (N, 3), clamped to the grid."""
        idx_lo, idx_hi, frac = [], [], []
        for a, ax in enumerate(self._grid.axes):
            x = np.clip(pts[:, a], ax[0], ax[-1])
            if ax.size == 1:
                i = np.zeros(x.shape, int)
                idx_lo.append(i)
                idx_hi.append(i)
                frac.append(np.zeros(x.shape))
                continue
            i = np.clip(np.searchsorted(ax, x, side="right") - 1, 0, ax.size - 2)
            idx_lo.append(i)
            idx_hi.append(i + 1)
            frac.append((x - ax[i]) / (ax[i + 1] - ax[i]))
        corners, weights = [], []
        for cu in (0, 1):
            for cp in (0, 1):
                for ct in (0, 1):
                    sel = [(idx_hi if c else idx_lo)[a] for a, c in enumerate((cu, cp, ct))]
                    w = np.ones(pts.shape[0])
                    for a, c in enumerate((cu, cp, ct)):
                        w = w * (frac[a] if c else 1.0 - frac[a])
                    corners.append(tuple(sel))
                    weights.append(w)
        return corners, np.stack(weights, axis=1)

    def _lookup_point(self, u: float, p: float, T: float, stop_index: int,
                      values: np.ndarray | None = None) -> np.ndarray:
        """One point of ``values`` (default: the current ones), compiled:
        the controller looks up single points every cycle, where numpy's
        per-call overhead on tiny arrays would cost more than the sums."""
        return _k.lookup_point(self._values if values is None else values, *self._axes,
                               u, p, T, stop_index)

    def lookup_many(self, points: np.ndarray) -> np.ndarray:
        """Vectorised interpolation: points (N, 3) of (U [V], p [bar],
        T [deg C]) -> (N, 2, 2) ``[stop, (t_p, t_b)]`` [s]."""
        pts = np.atleast_2d(np.asarray(points, float))
        if pts.shape[1] != 3 or not np.all(np.isfinite(pts)):
            raise ValueError("points must be finite (N, 3): u_supply_V, p_gas_bar, coil_temp_C")
        corners, w = self._weights(pts)
        out = np.zeros((pts.shape[0], 2, 2))
        for c, sel in enumerate(corners):
            out += w[:, c, None, None] * self._values[sel]
        return out

    def lookup(self, u_supply_V: float, p_gas_bar: float, coil_temp_C: float,
               stop: Stop | str) -> np.ndarray:
        """Base pattern ``[t_p, t_b]`` [s] (Eqs. 17-18) of one stop at an
        operating point; clamped to the grid outside it."""
        return self._lookup_point(*_finite_point(u_supply_V, p_gas_bar, coil_temp_C),
                                  _stop_index(stop))

    def lookup_original(self, u_supply_V: float, p_gas_bar: float, coil_temp_C: float,
                        stop: Stop | str) -> np.ndarray:
        """:meth:`lookup` in the original (calibrated) values, before any learning."""
        return self._lookup_point(*_finite_point(u_supply_V, p_gas_bar, coil_temp_C),
                                  _stop_index(stop), self._original)

    def base_values(self, op: Any, stop: Stop | str) -> np.ndarray:
        """:meth:`lookup` for an operating-point object (``u_supply_V``,
        ``p_gas_bar``, ``coil_temp_C`` or ``coil_temp_K``)."""
        return self.lookup(*_op_values(op), stop)

    # ------------------------------------------------------------- learning

    def learn(self, op: Any, stop: Stop | str, y_converged: Sequence[float],
              weight: float = 1.0) -> np.ndarray:
        """Write a converged pattern ``y_converged = [t_p, t_b]`` [s] of one
        stop, found at operating point ``op`` (object or (U, p, T) tuple),
        back into the 8 neighbouring nodes.

        Normalised LMS with the trilinear weights w_i: with the error
        ``e = y - table(op)``, ``node_i += eta * w_i * e / sum(w_j^2)``,
        ``eta = learning_rate * weight`` (clipped to [0, 1]), so the table at
        ``op`` moves the fraction eta of the way to ``y`` while the nodes that
        matter least for ``op`` move least. Nodes stay within
        ``max_deviation_s`` of the original table and >= 0. Returns the new
        table value at ``op``.
        """
        stop_index = _stop_index(stop)
        y = np.asarray(y_converged, float).reshape(2)
        y0, y1 = float(y[0]), float(y[1])
        if not (math.isfinite(y0) and math.isfinite(y1)):      # np.all(np.isfinite), cheaper
            raise ValueError(f"converged pattern {tuple(y)} is not finite")
        if not (math.isfinite(weight) and weight >= 0):
            raise ValueError("weight must be a finite number >= 0")
        u, p, T = (tuple(float(v) for v in op) if isinstance(op, (tuple, list, np.ndarray))
                   else _op_values(op))
        eta = min(max(self.learning_rate * weight, 0.0), 1.0)
        learnt, value = _k.learn_point(
            self._values, self._original, *self._axes, u, p, T, stop_index, y0, y1, eta,
            -1.0 if self.max_deviation_s is None else self.max_deviation_s)
        if learnt:
            self.n_learned += 1
        return value

    def reset(self) -> None:
        """Forget all learning: back to the original (calibrated) table."""
        self._values = self._original.copy()
        self.n_learned = 0

    def learned_deviation(self) -> np.ndarray:
        """Current minus original values [s], same shape as :attr:`values`."""
        return self._values - self._original

    # ---------------------------------------------------------------- files

    def metadata(self) -> dict:
        """Everything but the value arrays, JSON-ready."""
        return {"format": FORMAT_NAME, "version": FORMAT_VERSION,
                "grid": self._grid.as_dict(), "units": dict(_UNITS),
                "layout": "values[i_u][i_p][i_T][stop][field]",
                "stops": [s.value for s in Stop], "fields": ["t_p", "t_b"],
                "source": self.source, "plant_hash": self.plant_hash,
                "learning_rate": self.learning_rate, "max_deviation_s": self.max_deviation_s,
                "n_learned": self.n_learned, "created": self.created}

    def save(self, path: str | Path) -> Path:
        """Write to ``.json`` or ``.npz`` (chosen by the suffix), with
        metadata and both the current and the original values."""
        path = Path(path)
        meta = self.metadata()
        if path.suffix == ".json":
            doc = dict(meta, values=self._values.tolist(), original_values=self._original.tolist())
            tmp = path.with_suffix(path.suffix + ".tmp")
            tmp.write_text(json.dumps(doc, indent=1))
            tmp.replace(path)
        elif path.suffix == ".npz":
            with open(path, "wb") as fh:
                np.savez(fh, values=self._values, original_values=self._original,
                         metadata=np.array(json.dumps(meta)))
        else:
            raise ValueError(f"{path}: unknown table format, use .json or .npz")
        return path

    @classmethod
    def load(cls, path: str | Path) -> "LookupTable":
        """Read a file written by :meth:`save`. Raises ValueError with one
        clear message for a missing, unreadable or inconsistent file."""
        path = Path(path)
        try:
            if path.suffix == ".json":
                meta = json.loads(path.read_text())
                if not isinstance(meta, dict):
                    raise ValueError("not a base-value table (no JSON object)")
                arrays = meta
            elif path.suffix == ".npz":
                with np.load(path, allow_pickle=False) as z:
                    arrays = {k: z[k] for k in z.files}
                if "metadata" not in arrays:
                    raise ValueError("not a base-value table (no metadata)")
                meta = json.loads(str(arrays["metadata"]))
                if not isinstance(meta, dict):
                    raise ValueError("not a base-value table (bad metadata)")
            else:
                raise ValueError("unknown table format, use .json or .npz")
            if meta.get("format") != FORMAT_NAME:
                raise ValueError(f"not a base-value table (format {meta.get('format')!r})")
            if int(meta.get("version", -1)) > FORMAT_VERSION:
                raise ValueError(f"table version {meta.get('version')} is newer than "
                                 f"this program ({FORMAT_VERSION})")
            values = np.asarray(arrays["values"], float)
            original = np.asarray(arrays.get("original_values", arrays["values"]), float)
            grid = LUTGrid(**{n: tuple(meta["grid"][n]) for n in _AXES})
            return cls(grid, values, source=meta.get("source", ""),
                       plant_hash=meta.get("plant_hash", ""),
                       learning_rate=float(meta.get("learning_rate", 0.5)),
                       max_deviation_s=meta.get("max_deviation_s", 200e-6),
                       original_values=original, n_learned=int(meta.get("n_learned", 0)),
                       created=meta.get("created"))
        except FileNotFoundError:
            raise ValueError(f"{path}: no such table file") from None
        except KeyError as exc:
            raise ValueError(f"{path}: cannot read base-value table: missing field {exc}") from None
        except (OSError, TypeError, EOFError, zipfile.BadZipFile, ValueError) as exc:
            msg = str(exc) if isinstance(exc, ValueError) else f"{type(exc).__name__}: {exc}"
            raise ValueError(f"{path}: cannot read base-value table: {msg}") from None
